"""The delay predictor (gcs/delay.py) against analytic cases, and the compensated law in closed loop."""
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import expm

from gcs import delay
from gcs.delay import SetpointHistory, TrackingModel
from gcs.formation import LawParams
from gcs.scenario import load, locate
from tools.batch import run_batch

MODEL = TrackingModel(position_gain_1_s=1.8, velocity_gain_1_s=5.0, accel_max_m_s2=50.0)


def history_with(t_sent: float, p_sp, v_sp, n: int = 1) -> SetpointHistory:
    h = SetpointHistory(n, 1.0, 0.05)
    h.record(t_sent, np.array(p_sp, float).reshape(n, 2), np.array(v_sp, float).reshape(n, 2))
    return h


def test_without_setpoints_a_vehicle_keeps_its_velocity():
    h = SetpointHistory(2, 1.0, 0.05)
    p, v = np.array([[1.0, 2.0], [0.0, 0.0]]), np.array([[0.5, -0.25], [1.0, 0.0]])
    pp, vp = delay.fly_model(p, v, np.array([9.8, 9.9]), 10.2, np.zeros(2), h, [MODEL, MODEL], 0.5)
    np.testing.assert_allclose(pp, p + v * np.array([[0.4], [0.3]]), atol=1e-12)
    np.testing.assert_allclose(vp, v, atol=1e-12)


def test_a_constant_setpoint_is_flown_as_the_linear_loop_answers_it():
    h = history_with(0.0, [[1.0, -0.5]], [[0.2, 0.0]])
    p, v = np.array([[0.0, 0.0]]), np.array([[0.0, 0.3]])
    pp, vp = delay.fly_model(p, v, np.array([1.0]), 1.4, np.zeros(1), h, [MODEL], 0.5)
    for axis, (x0, v0, ps, vs) in enumerate([(0.0, 0.0, 1.0, 0.2), (0.0, 0.3, -0.5, 0.0)]):
        want_x, want_v = _held(x0, v0, ps, vs, 0.4)
        # Runge-Kutta at 10 ms against the exact flow
        assert pp[0, axis] == pytest.approx(want_x, abs=1e-6)
        assert vp[0, axis] == pytest.approx(want_v, abs=1e-5)


def _held(x0, v0, p_sp, v_sp, t):
    """The exact answer to a held setpoint: x'' = kv (v_sp + kp (p_sp - x) - x'), by the matrix exponential."""
    kp, kv = MODEL.position_gain_1_s, MODEL.velocity_gain_1_s
    a = np.array([[0.0, 1.0], [-kv * kp, -kv]])
    b = np.array([0.0, kv * (v_sp + kp * p_sp)])
    # x' = A x + b: x(t) = e^{At} x0 + A^-1 (e^{At} - I) b
    eat = expm(a * t)
    state = eat @ np.array([x0, v0]) + np.linalg.solve(a, (eat - np.eye(2)) @ b)
    return float(state[0]), float(state[1])


def test_a_setpoint_acts_only_once_its_uplink_has_passed():
    # Sent at 10.0 over a 100 ms uplink, it acts from 10.1: the vehicle sampled at 10.05 coasts for 50 ms.
    h = history_with(10.0, [[1.0, 0.0]], [[0.0, 0.0]])
    p, v = np.array([[0.0, 0.0]]), np.array([[0.1, 0.0]])
    pp, vp = delay.fly_model(p, v, np.array([10.05]), 10.35, np.array([0.1]), h, [MODEL], 0.5)
    x_coast = 0.1 * 0.05
    want_x, want_v = _held(x_coast, 0.1, 1.0, 0.0, 0.25)
    assert pp[0, 0] == pytest.approx(want_x, abs=1e-6) and vp[0, 0] == pytest.approx(want_v, abs=1e-5)
    # With no uplink it would have acted from the sample on: a different, larger answer.
    early, _ = delay.fly_model(p, v, np.array([10.05]), 10.35, np.zeros(1), h, [MODEL], 0.5)
    assert early[0, 0] > pp[0, 0] + 0.01


def test_the_horizon_is_capped_and_an_unknown_sample_stays_put():
    h = SetpointHistory(2, 1.0, 0.05)
    p, v = np.array([[0.0, 0.0], [np.nan, np.nan]]), np.array([[1.0, 0.0], [0.0, 0.0]])
    pp, _ = delay.fly_model(p, v, np.array([0.0, np.nan]), 5.0, np.zeros(2), h, [MODEL, MODEL], 0.3)
    assert pp[0, 0] == pytest.approx(0.3) and np.isnan(pp[1]).all()


def test_acceleration_limit_binds():
    slow = replace(MODEL, accel_max_m_s2=0.5)
    h = history_with(0.0, [[100.0, 0.0]], [[0.0, 0.0]])
    pp, vp = delay.fly_model(np.zeros((1, 2)), np.zeros((1, 2)), np.array([1.0]), 1.4, np.zeros(1), h, [slow], 0.5)
    assert vp[0, 0] == pytest.approx(0.5 * 0.4, rel=1e-9)
    assert pp[0, 0] == pytest.approx(0.5 * 0.5 * 0.4 ** 2, rel=0.05)


def test_own_instant_shift_moves_along_the_feedforward():
    p = np.array([[1.0, 1.0], [2.0, 2.0]])
    v = np.array([[1.0, 0.0], [0.0, -2.0]])
    out = delay.own_instant_shift(p, v, np.array([0.15, np.nan]), 0.1, 0.5)
    np.testing.assert_allclose(out, [[1.05, 1.0], [2.0, 2.0]])
    assert delay.common_uplink_s(np.array([0.1, 0.3, np.nan, 0.2]), np.array([True, True, True, False])) == 0.2


def test_lead_is_the_median_uplink_plus_half_a_period_within_reach_of_the_typical_sample():
    usable = np.array([True, True, True, True])
    ages = np.full(4, 0.1)
    # A vehicle whose clock is not known yet (NaN) does not count as an uplink of 0.
    common, lead = delay.lead_s(np.array([0.1, 0.1, np.nan, 0.12]), ages, usable, 0.05, 0.5)
    assert common == pytest.approx(0.1) and lead == pytest.approx(0.125)
    # 300 ms one way: the typical sample is 0.3 s old, the model may fly 0.5 s from it: 0.2 s ahead at most.
    common, lead = delay.lead_s(np.full(4, 0.3), np.full(4, 0.3), usable, 0.05, 0.5)
    assert common == pytest.approx(0.3) and lead == pytest.approx(0.2)
    assert delay.lead_s(np.full(4, np.nan), ages, usable, 0.05, 0.5) == (0.0, 0.025)


def test_a_cycle_that_skipped_a_vehicle_does_not_hide_its_last_setpoint():
    h = SetpointHistory(1, 1.0, 0.05)
    h.record(0.0, np.array([[1.0, 0.0]]), np.zeros((1, 2)))
    h.record(0.05, np.array([[np.nan, np.nan]]), np.zeros((1, 2)))  # nothing sent to it in that cycle
    pp, _ = delay.fly_model(np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.1]), 0.4, np.zeros(1), h, [MODEL], 0.5)
    assert pp[0, 0] == pytest.approx(_held(0.0, 0.0, 1.0, 0.0, 0.3)[0], abs=1e-6)


# ---------------------------------------------------------------------------- closed loop


def _circle(preset: str, delay_ms: float, **links) -> dict:
    scenario = load(locate("paper_4_circle"))
    mission = replace(scenario.mission, clock_spread_s=30.0, clock_drift_ppm=50.0)
    law = LawParams.of_preset(preset, scenario.law.sensing_range_m)
    return run_batch(scenario.with_overrides(duration_s=60.0, law=law, mission=mission,
                                             links={"default": {"delay_ms": delay_ms, **links}}), write=False)


def test_compensated_law_holds_the_circle_where_the_default_law_does_not():
    default = _circle("default", 100.0)
    aware = _circle("delay_aware", 100.0)
    rms_default, rms_aware = default.summary["formation_rms_error_m"], aware.summary["formation_rms_error_m"]
    assert aware.summary["ended"] == "completed"
    assert rms_aware < 0.15 and rms_aware < 0.3 * rms_default, (rms_aware, rms_default)
    # Every vehicle's gains were read from it, and its clock estimated.
    for v in aware.summary["vehicles"]:
        assert sorted(v["tracking_model"]["from_vehicle"]) == ["accel_max_m_s2", "position_gain_1_s",
                                                               "velocity_gain_1_s"]
        assert v["link_timing"]["rtt_min_ms"] == pytest.approx(200.0, abs=1.0)
    assert "tracking_model" not in default.summary["vehicles"][0]


def test_ground_station_estimates_match_the_injected_clocks_and_asymmetric_latencies():
    # uplink 200 ms, downlink 20 ms, vehicle clocks booted up to 30 s apart and drifting 50 ppm.
    result = _circle("delay_aware", 0.0, uplink={"delay_ms": 200.0}, downlink={"delay_ms": 20.0})
    host, station = result.host, result.station
    now = station.scheduler.time()
    ages, horizons = station.fleet.timing(station.sysids, now)
    for k, (ap, sysid) in enumerate(zip(host.autopilots, station.sysids)):
        clock = station.fleet.vehicles[sysid].clock
        true_offset = ap.since_boot_s(now) - now
        # The split of the round trip is not observable: the offset is off by half the asymmetry...
        assert clock.offset_s == pytest.approx(true_offset + (0.200 - 0.020) / 2, abs=2e-3)
        assert clock.rtt_min_s == pytest.approx(0.220, abs=1e-3)
        # ... so is each sample's age (the newest is the downlink plus up to one 20 ms telemetry period
        # old, and looks 90 ms older) ...
        assert 0.020 + 0.090 - 2e-3 <= ages[k] <= 0.020 + 0.090 + 0.021 + 2e-3
        # ... but the horizon the predictor uses (sample to setpoint acting) is right regardless.
        assert 0.200 + 0.020 - 1e-3 <= horizons[k] <= 0.200 + 0.020 + 0.021 + 1e-3
    assert result.summary["formation_rms_error_m"] < 0.35
