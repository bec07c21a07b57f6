"""The benchmark suite's own logic: generated fleets, rates read back from a tlog, pass/fail rules,
tick timing. (The benchmarks' figures themselves are not asserted: speed lives in `formation bench`.)"""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from gcs.scenario import from_dict
from protocol.codec import mavlink, new_mav
from protocol.recording import TlogWriter
from protocol.ticktiming import TickStats
from tools.bench import fleet as bench_fleet, suite as bench_suite
from tools.bench.fleet_scenario import grid_scenario, to_toml


def test_grid_scenario_survives_toml_and_loads_as_a_scenario():
    table = grid_scenario(10, duration_s=12.0, connect=[f"udpin:127.0.0.1:{23000 + i}" for i in range(10)])
    scenario = from_dict(tomllib.loads(to_toml(table)))
    assert scenario.n == 10 and scenario.duration_s == 12.0
    assert scenario.sysids == list(range(1, 11))
    assert scenario.leaders.sum() == 1 and scenario.leaders[0]
    assert scenario.vehicles[3].connect == "udpin:127.0.0.1:23003"
    # the fleet starts in formation: spawn = r(0) + bias, r(0) = (0, 3) on the 3 m circle
    assert np.allclose(scenario.spawns - scenario.biases, [0.0, 3.0])
    assert np.allclose(scenario.biases[0], [-4.5, -4.5])  # 4 x 4 grid, 3 m: centred


def test_to_toml_rejects_what_it_cannot_write():
    with pytest.raises(TypeError, match="set"):
        to_toml({"x": {1, 2}})


def _packet(sysid: int, msg, seq: int = 0) -> bytes:
    mav = new_mav(sysid, 1 if sysid != 255 else 190)
    mav.seq = seq
    return msg.pack(mav)


def test_rates_come_from_the_formation_setpoints_window(tmp_path):
    """Two vehicles: vehicle 1 at 50/10/1 Hz, vehicle 2 drops every other position; setpoints at
    20 Hz to both, formation mask from t = 1 s to 3 s (hold mask before: outside the window)."""
    path = tmp_path / "flight.tlog"
    tlog = TlogWriter(path)
    t0 = 1_700_000_000.0

    def setpoint(target, mask):
        return mavlink.MAVLink_set_position_target_local_ned_message(0, target, 1, 1, mask, 1, 2, -5, 0, 0, 0,
                                                                     0, 0, 0, 0, 0)
    for k in range(0, 80):  # 20 Hz for 4 s
        t = k / 20
        mask = 0x0DF8 if t < 1.0 else 0x0DC0
        if t <= 3.0:
            for target in (1, 2):
                tlog.write(t0 + t, _packet(255, setpoint(target, mask)))
    for k in range(0, 200):  # 50 Hz for 4 s
        t = k / 50
        pos = mavlink.MAVLink_local_position_ned_message(k, 0, 0, -5, 0, 0, 0)
        tlog.write(t0 + t, _packet(1, pos))
        if k % 2 == 0:
            tlog.write(t0 + t, _packet(2, pos))
        if k % 5 == 0:
            for s in (1, 2):
                tlog.write(t0 + t, _packet(s, mavlink.MAVLink_attitude_message(k, 0, 0, 0, 0, 0, 0)))
        if k % 50 == 0:
            for s in (1, 2):
                tlog.write(t0 + t, _packet(s, mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))
    tlog.close()
    rates = bench_fleet._tlog_rates(path, 2)
    assert rates["window_s"] == pytest.approx(2.0)
    lpos = rates["LOCAL_POSITION_NED"]
    # rates from first to last arrival in the window: exact for evenly spaced streams
    assert lpos["min_hz"] == pytest.approx(25.0)  # vehicle 2, half rate
    assert lpos["mean_hz"] == pytest.approx(37.5)
    assert rates["ATTITUDE"]["min_hz"] == pytest.approx(10.0)
    assert rates["HEARTBEAT"]["min_hz"] == pytest.approx(1.0)
    assert rates["SET_POSITION_TARGET_LOCAL_NED"]["min_hz"] == pytest.approx(20.0)


def _result(**over):
    base = {"n": 10, "shards": 1, "mission": "done",
            "rates": {"LOCAL_POSITION_NED": {"min_hz": 49.9}, "ATTITUDE": {"min_hz": 10.0},
                      "HEARTBEAT": {"min_hz": 1.0}, "SET_POSITION_TARGET_LOCAL_NED": {"min_hz": 20.0}},
            "gcs_cycle": {"late_fraction": 0.0, "duration_ms": {"p95": 3.0}},
            "host_ticks": {"late_fraction": 0.001}}
    base.update(over)
    return base


def test_pass_rules():
    assert bench_fleet._passes(_result())
    assert not bench_fleet._passes(_result(mission="aborted"))
    slow = _result()
    slow["rates"]["LOCAL_POSITION_NED"] = {"min_hz": 46.0}  # worst vehicle 8 % short
    assert not bench_fleet._passes(slow)
    assert not bench_fleet._passes(_result(gcs_cycle={"late_fraction": 0.0, "duration_ms": {"p95": 10.5}}))
    assert not bench_fleet._passes(_result(host_ticks={"late_fraction": 0.02}))
    assert not bench_fleet._passes(_result(host_ticks={"late_fraction": None}))
    assert bench_fleet._passes(_result(host_ticks={"late_fraction": 0.0}))  # no late tick at all is a pass


def test_suite_summary_names_the_largest_fleet_held():
    floor = {"late_fraction": 0.0127}
    results = {"fleet": {"empty_timer_baseline": floor, "sizes": [_result(n=50, ok=True), _result(n=100, ok=False)]},
               "batch": [{"n": 4, "ours": {"rtf": 60.0}, "pymavlink_codec": {"rtf": 40.0}, "target_rtf": 100.0}]}
    rows = dict((name, value) for name, value, _ in bench_suite.summarise(results))
    assert rows["real-time fleet: largest N held"] == "50"
    assert rows["empty 100 Hz timer: slots missed (baseline)"] == "1.27%"
    assert rows["batch RTF, N=4 (x pymavlink codec)"] == "60.0x (1.50)"


def test_tick_stats_count_missed_slots_and_percentiles():
    stats = TickStats(period_s=0.01)
    for k in range(1000):
        due = k * 0.01
        late = 0.015 if k % 100 == 0 else 0.0005  # 1 % of ticks miss their slot
        stats.record(due, due + late, due + late + (0.004 if k % 20 == 0 else 0.001))
    d = stats.as_dict()
    assert d["runs"] == 1000 and d["late"] == 10 and d["late_fraction"] == pytest.approx(0.01)
    assert d["duration_ms"]["p50"] == pytest.approx(1.1, abs=0.11)
    assert d["duration_ms"]["p99"] == pytest.approx(4.1, abs=0.11) and d["duration_ms"]["max"] == pytest.approx(4.0)
    assert d["lateness_ms"]["max"] == pytest.approx(15.0)
    assert math.isnan(TickStats(0.01).lateness.percentile_s(95))


def test_tick_stats_keep_when_the_late_runs_were_due():
    stats = TickStats(period_s=0.01)
    for k in range(100):
        due = 0.01 * k
        stats.record(due, due + (0.03 if k in (10, 11, 60) else 0.001), due + 0.002)
    assert stats.late == 3 and stats.late_at_s == pytest.approx([0.10, 0.11, 0.60])
    assert stats.late_between(0.0, 0.5) == 2 and stats.late_between(0.5, 1.0) == 1
    assert stats.as_dict(with_times=True)["late_due_s"] == [0.1, 0.11, 0.6]
    assert "late_due_s" not in stats.as_dict()  # summary.json stays small
