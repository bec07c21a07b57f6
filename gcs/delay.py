"""Delay compensation for the formation law (LawParams.delay_compensation = "predict").

The law's loop runs through two links: a neighbour's position is `age` old when the law reads it
(downlink latency plus the telemetry and cycle periods), and the setpoint computed from it acts
`uplink` later, then stays in force for one setpoint period. Both delays sit inside the consensus
loop (Olfati-Saber & Murray's margin). The predictor removes what it can know of them, as a Smith
predictor does: the ground station knows the setpoints it sent and how a vehicle's position loop
answers them (PX4's cascade: v_sp = v_ff + K_p (p_sp - p), a = K_v (v_sp - v), limited), so it flies
a model of every vehicle from its last measured state, under the setpoints that acted on it since,
to one common instant

    t_act = now + U,    U = median over the fleet of the uplink latencies + half a setpoint period,
                        (capped: t_act is at most `max_prediction_s` after the typical sample)

takes r(t) and the biases at t_act, and runs eq. 3-4 on the predicted positions and velocities. A
vehicle whose own uplink differs from the median gets its target moved along its velocity
feed-forward by the difference (the feed-forward is eq. 4's time derivative). The horizons come
from gcs.fleet.Fleet.timing; on an asymmetric link (uplink u, downlink δ) the sample instants and
the uplinks are both off by (u - δ) / 2, in opposite directions, so the interval flown, and which
setpoint acted when, are still right; but r(t) and the biases are then taken (u - δ) / 2 early
(90 ms for 200 ms up, 20 ms down: 3 cm on the paper's circle), which nothing can correct without a
common clock (GPS time on both ends): the split of a round trip is not observable.

Pure functions and a bounded history; no clock is read here.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import numpy as np

from . import formation_kernel

MODEL_STEP_S = 0.01  # the model's integration step (the vehicles' control tick is 10 ms)


@dataclass(frozen=True)
class TrackingModel:
    """How a vehicle's horizontal position loop answers a position + velocity setpoint. The defaults are a
    stock PX4's (used for a gain the vehicle does not tell, gcs/vehicle_model.py)."""

    position_gain_1_s: float = 0.95
    """K_p, (m/s)/m (PX4 MPC_XY_P)."""
    velocity_gain_1_s: float = 1.8
    """K_v, (m/s^2)/(m/s) (PX4 MPC_XY_VEL_P_ACC)."""
    accel_max_m_s2: float = 5.0
    """Horizontal acceleration limit (PX4 MPC_ACC_HOR_MAX)."""


class SetpointHistory:
    """The planar setpoints sent to each vehicle (common frame), newest last, over a bounded span."""

    def __init__(self, n: int, span_s: float, period_s: float) -> None:
        self.size = math.ceil(span_s / period_s) + 4
        self.t_s = np.full(self.size, -np.inf)
        self.p_ne_m = np.full((self.size, n, 2), np.nan)
        self.v_ne_m_s = np.zeros((self.size, n, 2))
        self._next = 0

    def record(self, t_s: float, p_ne_m: np.ndarray, v_ne_m_s: np.ndarray) -> None:
        """What was sent at t_s (NaN rows: nothing to that vehicle)."""
        k = self._next % self.size
        self.t_s[k] = t_s
        self.p_ne_m[k] = p_ne_m
        self.v_ne_m_s[k] = v_ne_m_s
        self._next += 1


def lead_s(uplinks_s: np.ndarray, ages_s: np.ndarray, usable: np.ndarray, setpoint_period_s: float,
           max_horizon_s: float) -> tuple[float, float]:
    """(common uplink, U): the fleet's median uplink, and from now to the common instant the states are
    predicted to, that median plus half a setpoint period (a setpoint holds for one period), within
    what the model may fly from the typical sample (max_horizon_s from it): the reference and the
    states are then taken at one instant."""
    common = common_uplink_s(uplinks_s, usable)
    ages = _known(ages_s, usable)
    typical_age = statistics.median_high(ages) if ages else 0.0
    return common, min(common + 0.5 * setpoint_period_s, max(0.0, max_horizon_s - typical_age))


def common_uplink_s(uplinks_s: np.ndarray, usable: np.ndarray) -> float:
    """The median uplink latency of the usable vehicles whose latency is known (0 if none is)."""
    known = _known(uplinks_s, usable)
    return max(0.0, statistics.median(known)) if known else 0.0


def _known(values: np.ndarray, usable: np.ndarray) -> list[float]:
    """The finite values of the usable vehicles, as Python floats (a handful per cycle: no numpy call)."""
    return [x for x, ok in zip(values.tolist(), usable.tolist()) if ok and math.isfinite(x)]


def fly_model(p_ne_m: np.ndarray, v_ne_m_s: np.ndarray, sample_s: np.ndarray, until_s: float,
              uplinks_s: np.ndarray, history: SetpointHistory, models: list[TrackingModel],
              max_horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Every vehicle's (p, v) flown by its model (models[j]) from its sample instant to `until_s` (our clock),
    under the setpoints that acted on it meanwhile (each sent its uplink earlier), in steps of at
    most MODEL_STEP_S; the horizon is capped at max_horizon_s. Where no setpoint acted, the vehicle
    keeps its velocity. Compiled: gcs.formation_kernel.fly_tracking_model."""
    return formation_kernel.fly_tracking_model(
        np.ascontiguousarray(p_ne_m, float), np.ascontiguousarray(v_ne_m_s, float),
        np.ascontiguousarray(sample_s, float), float(until_s), np.ascontiguousarray(uplinks_s, float),
        history.t_s, history.p_ne_m, history.v_ne_m_s, np.array([m.position_gain_1_s for m in models], float),
        np.array([m.velocity_gain_1_s for m in models], float), np.array([m.accel_max_m_s2 for m in models], float),
        float(max_horizon_s), MODEL_STEP_S)


def own_instant_shift(p_target_ne_m: np.ndarray, v_target_ne_m_s: np.ndarray, uplinks_s: np.ndarray,
                      common_uplink: float, max_horizon_s: float) -> np.ndarray:
    """Targets moved from the common instant to each vehicle's own (its uplink minus the common one)."""
    extra = np.where(np.isfinite(uplinks_s), uplinks_s - common_uplink, 0.0)
    extra = np.clip(extra, -max_horizon_s, max_horizon_s)
    return p_target_ne_m + v_target_ne_m_s * extra[:, None]
