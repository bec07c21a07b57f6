"""End to end on the virtual clock: the simulated fleet and the ground station, full MAVLink in the
loop over the in-memory network, flying the paper's scenarios."""
import csv
import json
import math
from dataclasses import replace

import pytest

from gcs.scenario import load
from protocol.recording import read_tlog
from tools.batch import run_batch


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    # As real vehicles are: each carries a camera and a companion computer with their own heartbeats.
    out = tmp_path_factory.mktemp("circle")
    scenario = load("scenarios/paper_4_circle.toml")
    return run_batch(scenario.with_overrides(mission=replace(scenario.mission, components=("camera", "companion"))),
                     out)


def test_paper_4_circle_converges_with_the_default_law(circle):
    s = circle.summary
    assert s["mission"]["phase"] == "done" and s["mission"]["abort_reason"] is None
    assert s["ended"] == "completed" and s["formation"]["fleet_in_formation_s"] == pytest.approx(180.0, abs=0.1)
    assert all(len(v["components"]) == 2 and not v["left_formation"] for v in s["vehicles"])
    assert s["duration_s"] == pytest.approx(180.0, abs=0.1)
    assert s["steady_window_s"] == 60.0
    assert s["formation_rms_error_m"] <= 0.3
    assert all(v["rms_error_m"] <= 0.3 for v in s["vehicles"])
    assert s["edge_breaks"] == 0 and s["max_components"] == 1
    assert s["min_separation_m"] > 2.0  # nobody collides (neighbours are 2.83 m apart in formation)
    assert s["setpoint_rate_hz"] == pytest.approx(20.0, rel=0.02)
    assert s["law"]["preset"] == "default" and s["law"]["neighbor_mode"] == "hysteresis"
    assert all(v["max_tilt_deg"] < 35 for v in s["vehicles"])


def test_uav1_follows_the_reference_like_the_paper(circle):
    # Paper, section 4: UAV1's x coincides with r_x; its y has amplitude 5 (3 m circle + 2 m bias).
    rows = [r for r in csv.DictReader(open(circle.run_dir / "metrics.csv"))
            if r["phase"] == "formation" and r["sysid"] == "1" and float(r["formation_t_s"]) > 60]
    xs = [float(r["x_m"]) for r in rows]
    ys = [float(r["y_m"]) for r in rows]
    ts = [float(r["formation_t_s"]) for r in rows]
    assert max(abs(x - 3 * math.sin(0.1 * t)) for x, t in zip(xs, ts)) < 0.3
    assert max(ys) == pytest.approx(5.0, abs=0.3) and min(ys) == pytest.approx(-1.0, abs=0.3)


def test_run_directory_contents(circle):
    d = circle.run_dir
    for name in ("flight.tlog", "metrics.csv", "formation.csv", "summary.json", "scenario.json"):
        assert (d / name).stat().st_size > 0, name
    summary = json.loads((d / "summary.json").read_text())
    for field in ("scenario", "law", "duration_s", "n_vehicles", "vehicles", "formation_rms_error_m",
                  "convergence_time_s", "min_separation_m", "edge_breaks", "links", "setpoint_rate_hz",
                  "wall_time_s", "realtime_factor"):
        assert field in summary, field
    for v in summary["vehicles"]:
        assert set(v) >= {"sysid", "role", "rms_error_m", "final_error_m", "max_tilt_deg"}
    assert set(summary["links"]) == {"uplink", "downlink"}
    assert summary["links"]["uplink"]["lost"] == 0 and summary["links"]["uplink"]["sent"] > 10000
    packets = read_tlog(d / "flight.tlog")
    assert len(packets) > 50000
    ids = {int.from_bytes(p[7:10], "little") for _, p in packets}
    assert {0, 32, 30, 84, 76, 77} <= ids  # heartbeat, positions, attitude, setpoints, commands, acks


def test_paper_6_triangle_holds():
    s = run_batch(load("scenarios/paper_6_triangle.toml"), write=False).summary
    assert s["mission"]["phase"] == "done"
    assert s["formation_rms_error_m"] <= 0.5
    assert s["max_components"] == 1


def test_literal_paper_law_outcome_is_reported():
    scenario = load("scenarios/paper_4_circle.toml")
    from gcs.formation import LawParams
    literal = scenario.with_overrides(law=LawParams.paper(3.0))
    s = run_batch(literal, write=False).summary
    assert s["law"]["preset"] == "paper" and s["law"]["neighbor_mode"] == "sensing"
    assert s["mission"]["phase"] == "done"
    # Finding (DESIGN section 5): taken literally the law does not hold the paper's formation with
    # these vehicles; it is reported, not hidden. Pinned so that a change in behaviour is noticed.
    assert s["formation_rms_error_m"] > 1.0 or s["edge_breaks"] > 0


def test_frames_from_gps_origin_instead_of_spawn_offsets():
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=120.0)  # window after the transient
    result = run_batch(scenario, write=False, spawn_offsets=False)
    s = result.summary
    assert s["mission"]["phase"] == "done"
    assert {t.offset_source for t in result.station.fleet.vehicles.values()} <= {"gps_origin", "home"}
    for t in result.station.fleet.vehicles.values():
        spawn = scenario.vehicles[t.system_id - 1].spawn_ne_m
        assert t.offset_ned_m[:2] == pytest.approx(spawn, abs=0.02)
    assert s["formation_rms_error_m"] <= 0.3


def test_a_vehicle_that_drops_out_is_left_out_and_rejoins():
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(
        duration_s=120.0, links={"default": {}, "vehicle": {"3": {"outages": [[25.0, 29.0]]}}})
    result = run_batch(scenario, write=False)
    s = result.summary
    assert s["mission"]["phase"] == "done"
    v3 = next(v for v in s["vehicles"] if v["sysid"] == 3)
    # Its offboard failsafe fired (Position); PX4 returns to OFFBOARD by itself once setpoints arrive
    # again, unless the ground station noticed first and asked it back.
    assert result.host.autopilots[2].counters["failsafe_position"] == 1
    assert v3["rejoins"] >= 1 or result.host.autopilots[2].counters["offboard_regained"] >= 1
    assert s["edge_breaks"] >= 1  # it was dropped from its neighbours' sets while silent
    assert s["formation_rms_error_m"] <= 0.3  # and the formation re-formed (last 60 s, after the outage)


def _paths(run_dir, after_s):
    import numpy as np
    rows = [r for r in csv.DictReader(open(run_dir / "metrics.csv"))
            if r["phase"] == "formation" and float(r["formation_t_s"]) > after_s]
    by = {}
    for r in rows:
        by.setdefault(int(r["sysid"]), []).append((float(r["formation_t_s"]), float(r["x_m"]), float(r["y_m"])))
    return {k: np.array(v) for k, v in by.items()}


def test_paper_4_wide_paths_do_not_overlap(tmp_path):
    from scipy.spatial import cKDTree

    s = run_batch(load("scenarios/paper_4_wide.toml"), tmp_path).summary
    assert s["mission"]["phase"] == "done" and s["formation_rms_error_m"] <= 0.3
    paths = _paths(tmp_path, 60.0)
    for a in paths:
        for b in paths:
            if a < b:  # the closest any point of one path comes to any point of the other
                gap, _ = cKDTree(paths[b][:, 1:]).query(paths[a][:, 1:])
                assert gap.min() > 0.5, (a, b, gap.min())


def test_paper_4_bias_change_is_followed(tmp_path):
    import numpy as np

    scenario = load("scenarios/paper_4_bias_change.toml")
    s = run_batch(scenario, tmp_path).summary
    assert s["mission"]["phase"] == "done"
    assert s["formation_rms_error_m"] <= 0.3  # last 60 s: against the new biases
    paths = _paths(tmp_path, 0.0)
    at = {k: v[np.argmin(abs(v[:, 0] - 85.0))] for k, v in paths.items()}  # just before the change
    end = {k: v[-1] for k, v in paths.items()}
    before = np.linalg.norm(at[1][1:] - at[2][1:])
    after = np.linalg.norm(end[1][1:] - end[2][1:])
    assert before == pytest.approx(2 * math.sqrt(2), abs=0.3)  # UAV1-UAV2 distance, 2 m biases
    assert after == pytest.approx(4 * math.sqrt(2), abs=0.3)  # after: 4 m biases
    assert s["max_components"] == 1


def test_one_timesync_request_per_shared_link_not_per_vehicle():
    # TIMESYNC names no target: on a shared link every vehicle answers every request, so a request
    # per sysid would draw N^2 replies a second (62,500 for 250 vehicles; it once saturated a host).
    import numpy as np

    from gcs.fleet import Fleet
    from gcs.station import GroundStation
    from protocol.clock import VirtualScheduler
    from protocol.codec import mavlink
    from protocol.endpoint import Endpoint, EndpointConfig
    from protocol.netsim import VirtualNetwork
    from vehicle_sim.host import HostConfig, VehicleHost

    scenario = load("scenarios/paper_6_triangle.toml")
    sched = VirtualScheduler()
    net = VirtualNetwork(sched)
    spawns = np.column_stack([scenario.spawns, np.zeros(scenario.n)])
    host = VehicleHost(HostConfig(count=scenario.n, spawn_ned=spawns, geo_origin=scenario.geo_origin), sched)
    gcs_address = ("127.0.0.1", 14550)
    host.attach_virtual_shared(net, ("127.0.0.1", 14555), gcs_address)
    gcs = Endpoint(EndpointConfig(255, 190))
    runner = net.attach(gcs, gcs_address)
    fleet = Fleet(sched, scenario.geo_origin, {v.sysid: spawns[k] for k, v in enumerate(scenario.vehicles)})
    runner.on_messages = fleet.runner_handler(runner)
    station = GroundStation(scenario, sched, fleet, lambda track: track.runner if track else None)
    host.start()
    station.start()
    sched.run_until(10.0)
    replies = sum(p.by_type[mavlink.MAVLINK_MSG_ID_TIMESYNC] for p in gcs.peers.values())
    assert len(fleet.vehicles) == scenario.n == 6
    assert scenario.n * 8 <= replies <= scenario.n * 11  # about one per vehicle per second
    # Each vehicle's answer to the one request is matched to it: every clock is estimated.
    for track in fleet.vehicles.values():
        assert math.isfinite(track.rtt_s) and track.clock.exchanges >= 8 and track.clock.offset_s is not None
        assert track.clock.rejected == 0 and track.clock.not_ours == 0
