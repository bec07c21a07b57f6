"""A short soak on the virtual clock (the hour-long one is `python -m tools soak`): a fleet under
burst loss, loss and jitter for a few simulated minutes must show no errors, no table that keeps
growing, no drift in telemetry or setpoint rates, and no growth of Python's own allocations after
the warm-up (tracemalloc, not RSS: the allocator's and the JIT's pages make RSS noisy)."""
import pytest

from gcs.scenario import load
from tools.batch import run_batch
from tools.soak import fault_links, rss_bytes, run_soak, verdict

# Tables whose size is fixed by the fleet, whatever the run's length.
FIXED = {"gcs_peers": 4, "gcs_parsers": 4, "vehicle_peers": 4, "vehicle_parsers": 4, "fleet_tracks": 4,
         "network_paths": 8}  # one per direction


@pytest.fixture(scope="module")
def soak():
    # 4 vehicles, light rates (10 Hz), 150 s of formation; the first 90 s are warm-up: a fresh process
    # fills numpy's and scipy's own caches over its first ~750 formation cycles (then flat).
    return run_soak(4, 150.0, sample_s=10.0, warmup_s=90.0, light=True, top=0, seed=3, judge_min_messages=300)


def test_short_soak_has_no_errors_and_flies_the_whole_time(soak):
    assert soak["mission_phase"] == "done" and soak["errors"] == {
        "malformed": 0, "refused": 0, "failed_vehicles": 0, "setpoints_refused": 0}
    assert soak["drops"]["link_lost"] > 500  # the faults were on
    assert soak["to_t_s"] - soak["from_t_s"] >= 50.0


def test_short_soak_tables_stay_bounded(soak):
    tables = soak["tables"]
    for name, size in FIXED.items():
        assert tables[name] == [size] * 3, (name, tables[name])
    # Bounded by design: a sliding window, a heap of armed timers and in-flight datagrams.
    assert tables["recorder_window"][1] <= 10.0 * 45 + 1  # the steady window (warm-up / 2) at 10 Hz
    assert tables["recorder_history"] == [0, 0, 0]
    assert tables["scheduler_heap"][1] < 200
    assert tables["gcs_pending_commands"][1] <= 8 and tables["vehicle_pending_commands"][1] == 0
    assert tables["mission_events"][2] == tables["mission_events"][0]  # nothing happening: nothing logged


def test_short_soak_rates_do_not_drift(soak):
    assert {"LOCAL_POSITION_NED", "SETPOINTS_SENT"} <= set(soak["drift_judged_on"])
    assert soak["max_abs_drift_pct"] < 5.0, soak["rate_drift_pct"]
    assert soak["rate_hz_per_vehicle"]["SETPOINTS_SENT"] == pytest.approx(10.0, rel=0.01)
    # ~9 % burst loss + 2 % loss on the downlink: ~89 % of the 10 Hz position stream arrives.
    assert soak["rate_hz_per_vehicle"]["LOCAL_POSITION_NED"] == pytest.approx(8.9, abs=0.4)


def test_short_soak_python_memory_does_not_grow(soak):
    # 50 s of flight after the warm-up pass ~20,000 messages through the codec, endpoints, fleet and
    # recorder: a leak of one byte per message would be 20 kB. (Traced bytes less the soak's own
    # samples; relative growth depends on what was imported before, so the bound is in bytes.)
    assert soak["memory_grown_bytes"]["traced"] < 16_000, soak["memory_bytes"]
    assert [p for p in verdict(soak, 10.0, 5.0) if not p.startswith(("rss", "traced"))] == []


def test_the_recorder_without_history_gives_the_same_summary():
    scenario = load("scenarios/faults/bursts.toml").with_overrides(duration_s=15.0)
    full, bounded = (run_batch(scenario, write=False, history=h) for h in (True, False))
    assert len(full.station.recorder.t_formation) > 250 and bounded.station.recorder.t_formation == []
    for s in (full.summary, bounded.summary):
        s.pop("wall_time_s"), s.pop("realtime_factor")
    assert full.summary == bounded.summary
    assert full.summary["formation_rms_error_m"] > 0 and full.summary["min_separation_m"] > 0


def test_fault_mix_is_the_preset_plus_the_extra_shorthand():
    links = fault_links("scenarios/faults/bursts.toml", "loss=0.02,jitter_ms=10")
    assert links["default"]["downlink"] == load("scenarios/faults/bursts.toml").links["default"]["downlink"]
    assert links["default"]["loss"] == 0.02 and links["default"]["jitter_ms"] == 10
    assert rss_bytes() > 10_000_000
