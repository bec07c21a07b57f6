"""The TIMESYNC clock estimator against known offsets, latencies, asymmetry, jitter, loss and drift."""
import math

import numpy as np
import pytest

from protocol.timesync import MAX_RTT_S, ClockEstimator


def exchange(est: ClockEstimator, t1: float, offset_s: float, up_s: float, down_s: float) -> None:
    """A request sent at t1 (ours) to a clock `offset_s` ahead, answered at once."""
    remote = t1 + up_s + offset_s
    est.add_exchange(t1, remote, t1 + up_s + down_s)


def telemetry(est: ClockEstimator, taken_s: float, offset_s: float, down_s: float) -> None:
    est.add_stamp(taken_s + offset_s, taken_s + down_s)


def test_symmetric_link_gives_offset_and_both_latencies():
    est = ClockEstimator()
    assert est.offset_s is None and math.isnan(est.uplink_s) and math.isnan(est.to_local(5.0))
    for k in range(10):
        exchange(est, 100.0 + k, 1234.5, 0.08, 0.08)
        telemetry(est, 100.0 + k + 0.5, 1234.5, 0.08)
    assert est.offset_s == pytest.approx(1234.5, abs=1e-9)
    assert est.uplink_s == pytest.approx(0.08, abs=1e-9) and est.downlink_s == pytest.approx(0.08, abs=1e-9)
    assert est.rtt_min_s == pytest.approx(0.16)
    assert est.to_local(1234.5 + 7.0) == pytest.approx(7.0)


def test_asymmetry_biases_the_split_but_never_the_horizon():
    # uplink 200 ms, downlink 20 ms: only the round trip and offset + uplink are observable.
    offset, up, down = -50.0, 0.200, 0.020
    est = ClockEstimator()
    for k in range(10):
        exchange(est, float(k), offset, up, down)
        telemetry(est, k + 0.3, offset, down)
    assert est.offset_s == pytest.approx(offset + (up - down) / 2, abs=1e-9)  # the unobservable bias
    assert est.uplink_s == pytest.approx((up + down) / 2, abs=1e-9)
    assert est.downlink_s == pytest.approx((up + down) / 2, abs=1e-9)
    # What the predictor needs: from a sample's stamp to when a command sent now acts, age + uplink.
    taken, now = 20.0, 20.05
    assert est.horizon_s(taken + offset, now) == pytest.approx((now - taken) + up, abs=1e-9)


def test_jitter_and_loss_are_filtered_by_the_shortest_round_trip():
    rng = np.random.default_rng(7)
    offset, base = 3.25, 0.05
    est = ClockEstimator()
    for k in range(20):
        if rng.random() < 0.3:
            continue  # the request or its answer was lost: no exchange
        up, down = base + rng.uniform(0, 0.06), base + rng.uniform(0, 0.06)  # 50 ms + up to 60 ms each way
        exchange(est, float(k), offset, up, down)
    # The shortest round trip saw the least queueing: its asymmetry is small.
    assert abs(est.offset_s - offset) < 0.01
    # The uplink is the typical one (the median), not the luckiest: about 50 + 30 ms.
    assert 0.065 < est.uplink_s < 0.095


def test_drift_is_followed():
    ppm, offset0 = 50e-6, 10.0
    est = ClockEstimator()
    for k in range(300):
        t = float(k)
        exchange(est, t, offset0 + ppm * t, 0.03, 0.03)
    # Of equally short round trips the newest counts: no lag behind a drifting clock.
    assert est.offset_s == pytest.approx(offset0 + ppm * 299, abs=1e-9)
    assert est.exchanges <= 21  # old exchanges are forgotten


def test_a_stray_answer_is_not_believed_a_clock_that_really_jumped_is():
    est = ClockEstimator()
    for k in range(5):
        exchange(est, float(k), 100.0, 0.05, 0.05)
    # One forged or stray answer with a short round trip and another clock: not believed.
    assert not est.add_exchange(5.0, 5.0 + 0.01 + 7777.0, 5.02)
    assert est.offset_s == pytest.approx(100.0) and est.rejected == 1
    exchange(est, 6.0, 100.0, 0.05, 0.05)  # the real one goes on
    assert est.offset_s == pytest.approx(100.0)
    # The vehicle rebooted (its clock restarted near zero): three answers in a row agree on it.
    for k in range(3):
        exchange(est, 7.0 + k, -7.0, 0.05, 0.05)
    assert est.offset_s == pytest.approx(-7.0) and est.resets == 1 and est.exchanges == 3
    est.reset()
    assert est.offset_s is None and est.exchanges == 0 and est.resets == 2


def test_answers_that_cannot_be_ours_are_counted_not_used():
    est = ClockEstimator()
    assert not est.add_exchange(10.0, 5.0, 9.0)  # answered before it was asked
    assert not est.add_exchange(10.0, 5.0, 10.0 + MAX_RTT_S + 1)  # a replay from long ago
    assert not est.add_exchange(10.0, math.nan, 10.1)
    assert est.rejected == 3 and est.offset_s is None
    report = est.as_dict()
    assert report["offset_ms"] is None and report["rejected"] == 3 and report["exchanges"] == 0
