"""Distributed mode end to end on the virtual clock: the paper's scenarios flown by the onboard
companions, every onboard setpoint checked against the plain reference law from what the companion
logged, and the ground station's links cut for 30 s mid-formation in both architectures."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gcs import formation_reference as reference_law
from gcs.companion import onboard_law
from gcs.scenario import from_dict, load, locate
from protocol.codec import mavlink
from protocol.netsim import DEFAULT_EPOCH_S
from tools.batch import run_batch

PX4_OFFBOARD = 6 << 16


def distributed(name: str, **changes):
    data = load(locate(name)).as_dict()
    data["architecture"]["mode"] = "distributed"
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            data[section][field] = value
        else:
            data[section] = value
    return from_dict(data)


@pytest.mark.parametrize("name, limit_m", [("paper_4_circle", 0.3), ("paper_4_wide", 0.3),
                                           ("paper_4_bias_change", 0.3), ("paper_6_triangle", 0.5)])
def test_paper_scenarios_fly_distributed_within_the_centralized_thresholds(name, limit_m):
    result = run_batch(distributed(name), write=False, history=False)
    summary = result.summary
    assert summary["architecture"] == "distributed"
    assert summary["ended"] == "completed"
    assert summary["formation_rms_error_m"] <= limit_m
    companions = summary["distributed"]["companions"]
    assert all(c["holds_formation"] and c["start_acked"] for c in companions)
    onboard = summary["distributed"]["companions_onboard"]
    # The companions flew it: their setpoints at the scenario's rate through the formation phase,
    # the ground station's none once they took over.
    rate_hz = result.station.scenario.rates.setpoint_hz
    assert all(c["setpoints_sent"] >= 0.95 * rate_hz * summary["duration_s"] for c in onboard)


def _replay(messages, sysid: int, scenario):
    """Every setpoint companion `sysid` sent, next to what the reference law gives from what the
    companion had heard by then (its own autopilot's telemetry, the mesh), as it logged them."""
    law = onboard_law(scenario)
    sysids = scenario.sysids
    n, k = scenario.n, sysids.index(sysid)
    geo = scenario.geo_origin
    p = np.full((n, 2), np.nan)
    v = np.zeros((n, 2))
    heard = np.full(n, -math.inf)
    flying = np.zeros(n, bool)
    offset = None
    start = None
    previous = None
    reference, biases = scenario.reference(), scenario.bias_schedule()
    pairs = []
    for m in messages:
        src, comp, t = m.get_srcSystem(), m.get_srcComponent(), m._timestamp
        kind = m.get_type()
        if src == sysid and comp == 1:
            if kind == "GPS_GLOBAL_ORIGIN":
                offset = geo.to_ned(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            elif kind == "LOCAL_POSITION_NED" and offset is not None:
                p[k], v[k], heard[k] = (m.x + offset[0], m.y + offset[1]), (m.vx, m.vy), t
        elif comp == 191 and src != sysid and src in sysids:
            j = sysids.index(src)
            if kind == "GLOBAL_POSITION_INT":
                north, east, _ = geo.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                p[j], v[j], heard[j] = (north, east), (m.vx * 0.01, m.vy * 0.01), t
            elif kind == "HEARTBEAT":
                flying[j] = m.system_status == mavlink.MAV_STATE_ACTIVE
        elif kind == "COMMAND_INT" and m.command == mavlink.MAV_CMD_MISSION_START and m.target_system == sysid:
            start = m.x + m.y * 1e-6
        elif (kind == "SET_POSITION_TARGET_LOCAL_NED" and src == sysid and comp == 191 and start is not None):
            ages = np.where(np.isfinite(heard), t - heard, np.inf)
            valid = flying.copy()
            valid[k] = np.isfinite(heard[k])
            r, r_dot = reference.at(t - start)
            d, d_dot = biases.at(t - start)
            cycle = reference_law.formation_step(p, v, d, scenario.leaders, r, r_dot, law, previous_lists=previous,
                                                 ages_s=ages, valid=valid, bias_rates_ne_m_s=d_dot)
            previous = cycle.neighbor_lists
            if cycle.has_target[k]:
                sent = (m.x + offset[0], m.y + offset[1], m.vx, m.vy)
                pairs.append((sent, (*cycle.p_target_ne_m[k], *cycle.v_target_ne_m_s[k]), cycle.n_neighbors[k]))
    return pairs


def test_every_onboard_setpoint_is_eq4_of_what_its_companion_heard(tmp_path, read_with_mavutil):
    """A late mesh losing bursts of seconds (neighbours going stale, extrapolated): each companion's
    tlog, read with pymavlink's mavutil, holds what it heard and what it sent; the plain reference
    law on the heard data gives every setpoint sent (float32 on the wire)."""
    scenario = distributed("paper_4_circle", duration_s=40.0,
                           mesh=dict(load(locate("paper_4_circle")).mesh.as_dict(),
                                     links={"default": {"burst": {"p_good_to_bad": 0.02, "p_bad_to_good": 0.06},
                                                        "delay_ms": 30, "jitter_ms": 20}, "pair": {}}))
    result = run_batch(scenario, tmp_path / "run")
    assert result.summary["ended"] == "completed"
    checked = 0
    for sysid in scenario.sysids:
        messages = read_with_mavutil(result.run_dir / "companions" / f"{sysid}.tlog")
        pairs = _replay(messages, sysid, scenario)
        assert len(pairs) > 0.9 * 40 * scenario.rates.setpoint_hz
        sent = np.array([s for s, _, _ in pairs])
        expected = np.array([e for _, e, _ in pairs])
        np.testing.assert_allclose(sent, expected, atol=2e-5, rtol=0)
        assert {n for _, _, n in pairs} >= {1, 2}  # the graph changed under the losses, and was followed
        checked += len(pairs)
    assert checked > 3000


def _gcs_outage(scenario_name: str, mode: str, start_s: float, length_s: float):
    data = load(locate(scenario_name)).as_dict()
    data["architecture"]["mode"] = mode
    data["duration_s"] = 90.0
    window = [[start_s, start_s + length_s]]
    data["links"] = {"default": {"outages": window}}
    data["mesh"]["ground"] = {"outages": window}
    return from_dict(data)


def test_ground_station_lost_for_30_s_the_distributed_formation_flies_on(tmp_path, read_with_mavutil):
    """Every ground-station link (telemetry, commands, its mesh radio) cut for 30 s in the middle of
    the formation: distributed, every vehicle stays in OFFBOARD under its companion and the run
    completes its formation; centralized, the setpoint stream stops and the vehicles' own failsafes
    (COM_OF_LOSS_T: position hold until setpoints resume) take over."""
    results = {}
    for mode in ("distributed", "centralized"):
        scenario = _gcs_outage("paper_4_circle", mode, 40.0, 30.0)
        results[mode] = run_batch(scenario, tmp_path / mode)
    dist, cent = results["distributed"], results["centralized"]
    assert dist.summary["ended"] == "completed"
    assert dist.summary["failsafes"] == []
    start_unix = None
    for sysid in dist.station.scenario.sysids:
        messages = read_with_mavutil(dist.run_dir / "companions" / f"{sysid}.tlog")
        start_unix = next(m.x + m.y * 1e-6 for m in messages if m.get_type() == "COMMAND_INT"
                          and m.command == mavlink.MAV_CMD_MISSION_START)
        beats = [m for m in messages if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid
                 and m.get_srcComponent() == 1 and start_unix + 1.0 <= m._timestamp <= start_unix + 80.0]
        assert len(beats) > 70
        assert all(m.custom_mode == PX4_OFFBOARD and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED for m in beats)
    assert start_unix - DEFAULT_EPOCH_S < 40.0 - 20.0  # the outage fell well inside the formation phase
    # What each autopilot said (the ground station, deaf through the outage, heard none of it).
    said = {mode: [[text for _, _, text in ap.statustexts if "failsafe" in text.lower()] for ap in r.host.autopilots]
            for mode, r in results.items()}
    assert said["distributed"] == [[]] * 4
    assert all(texts for texts in said["centralized"]), said["centralized"]
    assert cent.summary["formation_rms_error_m"] > 3 * dist.summary["formation_rms_error_m"]


def test_companions_talk_to_their_vehicles_onboard_links_and_hear_only_what_they_asked():
    from protocol import layout
    from tools.batch import HOST
    result = run_batch(distributed("paper_4_circle", duration_s=20.0), write=False, history=False)
    assert result.summary["ended"] == "completed"
    paths, elapsed_s = result.network.paths, result.network.scheduler.time()
    position_hz = result.station.scenario.rates.position_hz
    for i in range(result.station.scenario.n):
        companion, onboard = (HOST, layout.companion_port(i)), (HOST, layout.onboard_port(i))
        main = (HOST, layout.vehicle_port(i))
        assert (companion, main) not in paths and (main, companion) not in paths  # the main link: no companion
        assert paths[(companion, onboard)].stats.sent > 0
        heard = paths[(onboard, companion)].stats.sent
        # Its LOCAL_POSITION_NED (asked for once the formation loaded), HEARTBEAT, a few answers:
        # not the ground station's ATTITUDE, GLOBAL_POSITION_INT, SYS_STATUS, ... as well.
        assert 0.5 * position_hz * elapsed_s < heard < (position_hz + 5) * elapsed_s
        assert paths[(main, (HOST, layout.gcs_port(i)))].stats.sent > heard  # the ground station's streams


def test_the_mesh_link_report_is_what_each_pair_delivers():
    """What companion i reports of j is the share of j's position broadcasts that reached it: an
    ideal pair says 100 % (a report sent to the ground station alone is no loss to the others), a
    pair losing half its frames about 50 %, as the relay's own counters say."""
    mesh = dict(load(locate("paper_4_circle")).mesh.as_dict(), links={"default": {}, "pair": {"1-2": {"loss": 0.5}}})
    result = run_batch(distributed("paper_4_circle", duration_s=30.0, mesh=mesh), write=False, history=False)
    supervisor = result.station.supervisor
    now = result.station.scheduler.time()
    reported = {(link["from"], link["to"]): link["quality"] for link in supervisor.mesh_links(now)}
    assert 0.3 <= reported[(1, 2)] <= 0.7  # over the report's 5 s window: 50 broadcasts, sd 0.07
    assert reported[(2, 1)] >= 0.95 and reported[(1, 4)] >= 0.95 and reported[(3, 2)] >= 0.95
    relay = result.onboard.relay.pair_stats()
    assert 0.4 <= relay[(1, 2)].delivered / relay[(1, 2)].sent <= 0.6
