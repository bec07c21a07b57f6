"""The mission state machines (gcs/mission.py) as flown: full MAVLink between the ground station and
simulated vehicles on the virtual clock. The order of the steps per autopilot, the fleet's phases,
what aborts a run, and which states stream setpoints."""
from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from gcs import mission
from gcs.fleet import ARDUPILOT, PX4
from gcs.scenario import from_dict
from protocol.codec import mavlink
from protocol.netsim import DEFAULT_EPOCH_S
from protocol.recording import read_tlog
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]
PX4_STEPS = ["takeoff_cmd", "arming", "climbing", "mode_cmd", "ready (OFFBOARD)"]
MS = 1e-3  # mission events are rounded to the millisecond
ARDUPILOT_STEPS = ["mode_cmd", "arming", "takeoff_cmd", "climbing", "ready (GUIDED)"]


def _scenario(autopilot: str = "px4", duration_s: float = 5.0, **links):
    data = tomllib.loads((ROOT / "scenarios" / "paper_4_circle.toml").read_text())
    data["duration_s"] = duration_s
    data["mission"] = {"autopilot": autopilot, "wait_timeout_s": 8.0}
    if links:
        data["links"] = links
    return from_dict(data, base_dir=str(ROOT / "scenarios"))


def _states(summary: dict, sysid: int) -> list[str]:
    """The vehicle's state names in order, without the free-text events around them."""
    names = {*PX4_STEPS, *ARDUPILOT_STEPS, "landing", "landed and disarmed"}
    return [text for _, text in summary["mission"]["vehicles"][str(sysid)] if text in names]


def _tlog_messages(run_dir: Path):
    """(scheduler time s, message) of everything in the run's tlog (its stamps are the virtual epoch + t)."""
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    for t_unix_s, frame in read_tlog(run_dir / "flight.tlog"):
        for msg in mav.parse_buffer(frame) or []:
            yield t_unix_s - DEFAULT_EPOCH_S, msg


def _sent_commands(run_dir: Path, sysid: int) -> list[int]:
    """COMMAND_LONG ids the ground station sent to one vehicle, first copy of each retry only."""
    return [m.command for _, m in _tlog_messages(run_dir)
            if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255 and m.target_system == sysid
            and m.confirmation == 0]


@pytest.fixture(scope="module")
def px4_flight(tmp_path_factory):
    return run_batch(_scenario("px4"), tmp_path_factory.mktemp("px4"))


@pytest.fixture(scope="module")
def ardupilot_flight(tmp_path_factory):
    return run_batch(_scenario("ardupilot"), tmp_path_factory.mktemp("ardupilot"))


def test_px4_takes_off_then_arms_then_climbs_then_switches_to_offboard(px4_flight):
    for sysid in (1, 2, 3, 4):
        assert _states(px4_flight.summary, sysid) == [*PX4_STEPS, "landing", "landed and disarmed"]
    commands = [c for c in _sent_commands(px4_flight.run_dir, 1) if c != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert commands[:3] == [mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                            mavlink.MAV_CMD_DO_SET_MODE]
    assert commands[-1] == mavlink.MAV_CMD_NAV_LAND


def test_ardupilot_sets_guided_then_arms_then_takes_off(ardupilot_flight):
    for sysid in (1, 2, 3, 4):
        assert _states(ardupilot_flight.summary, sysid) == [*ARDUPILOT_STEPS, "landing", "landed and disarmed"]
    commands = [c for c in _sent_commands(ardupilot_flight.run_dir, 1)
                if c != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert commands[:3] == [mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                            mavlink.MAV_CMD_NAV_TAKEOFF]


def _first_setpoint_s(run_dir: Path, sysid: int) -> float:
    return next(t for t, m in _tlog_messages(run_dir)
                if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == sysid)


def _event_s(summary: dict, sysid: int, text: str) -> float:
    return next(t for t, what in summary["mission"]["vehicles"][str(sysid)] if what == text)


def test_setpoints_start_before_offboard_on_px4_and_after_the_climb_on_ardupilot(px4_flight, ardupilot_flight):
    # PX4 refuses OFFBOARD without a recent setpoint; ArduCopter in GUIDED takes a setpoint as a new
    # target and would abandon its takeoff (or stay on the ground) if one came early.
    for sysid in (1, 2, 3, 4):
        px4_first = _first_setpoint_s(px4_flight.run_dir, sysid)
        assert _event_s(px4_flight.summary, sysid, "takeoff_cmd") - MS <= px4_first
        assert px4_first < _event_s(px4_flight.summary, sysid, "mode_cmd") - 1.0
        ardu_first = _first_setpoint_s(ardupilot_flight.run_dir, sysid)
        assert ardu_first >= _event_s(ardupilot_flight.summary, sysid, "ready (GUIDED)") - MS


def test_fleet_phases_follow_each_other_and_the_formation_lasts_the_scenario_duration(px4_flight):
    phases = [(t, text.split(":")[0]) for t, text in px4_flight.summary["mission"]["events"]]
    assert [p for _, p in phases] == ["phase takeoff", "phase formation", "phase landing", "phase done"]
    t = dict((p, t) for t, p in phases)
    assert t["phase landing"] - t["phase formation"] == pytest.approx(5.0, abs=0.06)
    # formation starts once the last vehicle is ready, not before
    last_ready = max(_event_s(px4_flight.summary, s, "ready (OFFBOARD)") for s in (1, 2, 3, 4))
    assert last_ready <= t["phase formation"] <= last_ready + 0.1
    assert px4_flight.summary["ended"] == "completed"


def test_a_vehicle_that_is_never_heard_aborts_the_run_and_the_others_land(tmp_path):
    result = run_batch(_scenario("px4", vehicle={"3": {"loss": 1.0}}), tmp_path)
    m = result.summary["mission"]
    assert m["phase"] == "aborted" and "3" in m["abort_reason"]
    assert result.summary["ended"] != "completed"
    for sysid in (1, 2, 4):  # never armed: nothing to land, and no command that moves anything was sent
        commands = _sent_commands(result.run_dir, sysid)
        assert mavlink.MAV_CMD_COMPONENT_ARM_DISARM not in commands


@pytest.mark.parametrize("state", sorted({mission.ABSENT, mission.CONFIGURING, mission.TAKEOFF_CMD, mission.ARMING,
                                          mission.CLIMBING, mission.MODE_CMD, mission.READY, mission.OUT,
                                          mission.LANDING, mission.LANDED, mission.FAILED}))
def test_which_states_stream_setpoints(state):
    px4 = state in (mission.TAKEOFF_CMD, mission.ARMING, mission.CLIMBING, mission.MODE_CMD, mission.READY)
    ardupilot = state == mission.READY
    assert mission.streams_setpoints(state, PX4) is px4
    assert mission.streams_setpoints(state, ARDUPILOT) is ardupilot
