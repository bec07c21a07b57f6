"""A run that did not fly its formation says so: time each vehicle spent in the formation, the
whole fleet's time, why each left, `ended` and the exit status; and the pre-flight refusal of
vehicles that are already flying."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.membership import FormationMembership
from gcs.outcome import exit_status, outcome_line
from gcs.scenario import from_dict, load
from protocol.codec import FrameParser
from protocol.recording import read_tlog
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]
PERIOD_S = 0.05


def _fly(membership, masks, why=lambda k: f"why {k}"):
    """Formation cycles every PERIOD_S from t = 0, one per mask."""
    for k, mask in enumerate(masks):
        membership.update(k * PERIOD_S, np.array(mask, bool), why)


def test_membership_counts_vehicle_fleet_and_held_time_and_why_each_left():
    m = FormationMembership([1, 2, 3], min_held_share=0.5)
    _fly(m, [[1, 1, 1]] * 100 + [[1, 0, 1]] * 60 + [[1, 1, 1]] * 40, why=lambda k: f"vehicle index {k} out")
    # 200 cycles from t = 0 to 9.95 s: each cycle's mask holds until the next one.
    assert m.phase_s == pytest.approx(9.95) and m.fleet_s == pytest.approx(6.95) and m.held_s == pytest.approx(9.95)
    assert m.in_formation_s.tolist() == pytest.approx([9.95, 6.95, 9.95])
    assert m.left == [[], [(5.0, "vehicle index 1 out")], []] and m.rejoined == [[], [8.0], []]
    assert m.flown(completed=True) and not m.flown(completed=False)
    r = m.report(True, 10.0)
    assert r["flown"] and r["fleet_in_formation_s"] == pytest.approx(6.95) and r["held_share"] == pytest.approx(1.0)
    assert m.vehicle_report(1) == {"in_formation_s": pytest.approx(6.95),
                                   "left_formation": [{"t_s": 5.0, "why": "vehicle index 1 out"}],
                                   "rejoined_t_s": [8.0]}


def test_a_formation_everyone_left_at_once_is_not_flown_and_says_why():
    m = FormationMembership([1, 2, 3, 4], min_held_share=0.5)
    _fly(m, [[1, 1, 1, 1]] * 10 + [[0, 0, 0, 0]] * 190, why=lambda k: "left OFFBOARD (now MODE(0), disarmed)")
    assert not m.flown(completed=True)
    verdict = m.verdict(True, 10.0)
    assert verdict.startswith("formation not flown: held 0.5 s of 10.0 s (5 %), below the 50 % required")
    assert verdict.endswith("; out: vehicles 1, 2, 3, 4 from 0.50 s: left OFFBOARD (now MODE(0), disarmed)")
    never = FormationMembership([1, 2], 0.5)
    _fly(never, [[0, 0]] * 20, why=lambda k: "disarmed")
    assert never.verdict(True, 1.0).startswith("formation not flown: never held")
    assert never.left == [[(0.0, "disarmed")], [(0.0, "disarmed")]]  # out from the first cycle
    assert FormationMembership([1], 0.5).verdict(False, 5.0, "takeoff failed").startswith("no formation phase")


def test_one_vehicle_is_a_formation_of_one_and_share_is_configurable():
    solo = FormationMembership([7], 0.5)
    _fly(solo, [[1]] * 10)
    assert solo.flown(True)
    strict = FormationMembership([1, 2], min_held_share=1.0)
    _fly(strict, [[1, 1]] * 98 + [[0, 1], [1, 1]])  # one interval of 99 with only one vehicle in it
    assert not strict.flown(True) and FormationMembership([1, 2], 0.0).flown(True) is False  # no phase: never


def test_exit_status_and_line_follow_ended():
    cases = {"completed": 0, "not_flown": 1, "aborted": 1, "refused": 2, "log_error": 3, "error": 4,
             "sigint": 130, "sigterm": 143, "sighup": 129}
    for ended, status in cases.items():
        summary = {"ended": ended, "mission": {"abort_reason": "x", "refused": "y"},
                   "formation": {"verdict": "formation not flown: never held"}}
        assert exit_status(summary) == status, ended
        assert (outcome_line(summary) is None) == (ended == "completed")
    assert outcome_line({"ended": "not_flown", "formation": {"verdict": "V"}}) == "V"


def _scenario_everyone_leaves(duration_s=40.0):
    """The paper's circle with the uplink cut 10 s into the formation phase for good and the PX4
    offboard-loss action set to land: every vehicle leaves the formation and lands on its own."""
    raw = {"name": "everyone_leaves", "duration_s": duration_s, "seed": 3,
           "reference": {"type": "circle", "radius_m": 3.0, "rate_rad_s": 0.1},
           "vehicles": [{"spawn_ne_m": s, "bias_ne_m": s, "leader": k == 0}
                        for k, s in enumerate([[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0]])],
           "links": {"default": {"uplink": {"outages": [[20.0, 1000.0]]}}},
           "vehicle_params": {"COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": 0.0}}
    return from_dict(raw)


@pytest.fixture(scope="module")
def everyone_leaves(tmp_path_factory):
    return run_batch(_scenario_everyone_leaves(), tmp_path_factory.mktemp("leaves"))


def test_a_run_whose_vehicles_all_left_is_not_a_success(everyone_leaves):
    s = everyone_leaves.summary
    assert s["mission"]["phase"] == "done"  # the mission itself went through to the end...
    assert s["ended"] == "not_flown" and not s["formation"]["flown"]  # ...but the formation was lost
    assert exit_status(s) == 1
    f = s["formation"]
    assert f["phase_completed"] and f["phase_s"] == pytest.approx(40.0, abs=0.1)
    assert 5.0 < f["held_s"] < 20.0 and f["held_share"] < 0.5
    assert f["verdict"].startswith("formation not flown")
    for v in s["vehicles"]:
        assert 5.0 < v["in_formation_s"] < 20.0
        assert v["left_formation"], v
        why = v["left_formation"][0]["why"]
        assert "AUTO.LAND" in why or "left OFFBOARD" in why, why  # its own offboard-loss failsafe
    on_disk = json.loads((everyone_leaves.run_dir / "summary.json").read_text())
    assert on_disk["ended"] == "not_flown" and on_disk["formation"] == f


def test_formation_batch_exits_1_with_one_line_when_the_formation_was_not_flown(tmp_path):
    path = tmp_path / "leaves.toml"
    path.write_text(
        'name = "leaves"\nduration_s = 30\nseed = 3\n'
        '[reference]\ntype = "circle"\nradius_m = 3.0\nrate_rad_s = 0.1\n'
        + "".join(f'[[vehicles]]\nspawn_ne_m = {s}\nbias_ne_m = {s}\nleader = {"true" if k == 0 else "false"}\n'
                  for k, s in enumerate([[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0]]))
        + '[links.default.uplink]\noutages = [[15.0, 1000.0]]\n'
        + '[vehicle_params]\nCOM_OBL_RC_ACT = 4\nCOM_FAIL_ACT_T = 0.0\n')
    out = subprocess.run([sys.executable, "-m", "tools", "batch", str(path), "--out", str(tmp_path / "run"),
                          "--no-plots"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stdout + out.stderr
    lines = [line for line in out.stderr.splitlines() if line.startswith("formation: formation not flown")]
    assert len(lines) == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["ended"] == "not_flown"


def test_a_full_flight_is_completed_and_exits_0():
    s = run_batch(load("scenarios/paper_4_circle.toml").with_overrides(duration_s=20.0), write=False).summary
    assert s["ended"] == "completed" and exit_status(s) == 0
    assert s["formation"]["flown"] and s["formation"]["fleet_in_formation_s"] == pytest.approx(20.0, abs=0.1)
    assert all(v["in_formation_s"] == pytest.approx(20.0, abs=0.1) for v in s["vehicles"])


def test_telemetry_the_vehicles_do_not_stream_is_requested_until_it_arrives(tmp_path):
    # ArduCopter streams nothing until asked; here the PX4 profile with its position and attitude
    # streams off: the ground station must ask as soon as it hears the heartbeat, and fly.
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=10.0)
    off = {"LOCAL_POSITION_NED": 0, "ATTITUDE": 0, "EXTENDED_SYS_STATE": 0}
    result = run_batch(scenario, tmp_path, host_config={"rates_hz": off})
    assert result.summary["ended"] == "completed", result.summary["mission"]
    parser = FrameParser()
    requested = [m for _, frame in read_tlog(tmp_path / "flight.tlog") for m in parser.feed(frame)
                 if m.get_type() == "COMMAND_LONG" and m.command == 511]
    assert {int(m.param1) for m in requested} == {32, 30, 245}  # LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE
    first = {}
    for vm in result.station.mission.vehicles.values():
        first[vm.sysid] = vm.events[0]
    assert all("requesting telemetry" in text for _, text in first.values())


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lost_acks_do_not_stop_a_takeoff_the_vehicles_show_done(autopilot):
    # A radio that loses the answers, not the commands: from the takeoff on, every
    # COMMAND_ACK is lost. The vehicles take off, arm and switch mode all the same, and show it
    # (HEARTBEAT mode and armed flag, landed state): the mission goes by what it sees.
    from dataclasses import replace as _replace
    base = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=10.0)
    scenario = base.with_overrides(
        links={"default": {"downlink": {"model": "tests.faulty_acks:DropCommandAcks", "after_s": 0.5}},
               "vehicle": {}},
        mission=_replace(base.mission, autopilot=autopilot))
    s = run_batch(scenario, write=False).summary
    assert s["ended"] == "completed", (s["mission"]["abort_reason"], s["mission"]["vehicles"]["1"])
    assert any("timed out, but the vehicle shows it done" in text for _, text in s["mission"]["vehicles"]["1"])


def test_a_stream_request_that_never_arrived_is_asked_again_once_the_stream_shows_it():
    # Every SET_MESSAGE_INTERVAL of the first 6 s is lost (a radio that drops them): PX4 keeps its
    # unasked 10 Hz LOCAL_POSITION_NED. The station sees the 100 ms steps of the vehicle's clock and
    # asks again; the formation flies on 50 Hz positions.
    base = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=15.0)
    scenario = base.with_overrides(links={"default": {"uplink": {"model": "tests.faulty_acks:DropStreamRequests",
                                                                 "until_s": 6.0}}, "vehicle": {}})
    result = run_batch(scenario, write=False)
    assert result.summary["ended"] == "completed"
    assert [ep.streams.interval_s(32) for ep in result.host.endpoints] == [pytest.approx(0.02)] * 4
    for vm in result.station.mission.vehicles.values():
        assert any(text.startswith("LOCAL_POSITION_NED at ") and text.endswith(" Hz, asked 50 Hz: asking again")
                   for _, text in vm.events), vm.events
