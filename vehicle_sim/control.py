"""The cascaded multirotor controller (paper Fig. 3, after PX4): its data and its constants.

    position P (+ velocity feed-forward; speed and braking limits)   -> velocity setpoint   [outer]
    velocity PID (conditional anti-windup; + acceleration feed-forward) -> acceleration setpoint
    acceleration -> thrust vector (tilt limit, vertical first) -> attitude + collective thrust
    attitude P (PX4 reduced attitude, yaw de-prioritised)          -> body-rate setpoint   [inner]
    rate PID + gyroscopic compensation omega x I omega              -> body torques
    mixer (allocate): eq. 5 inverted, rotors within [0, f_max], roll/pitch kept first

The laws themselves are written twice, as the project does for every law: the engine
(vehicle_sim.kernels, compiled, one vehicle per call, what the fleet runs) and the oracle the tests
hold it to (vehicle_sim.reference, plain scalar Python). This module holds what both share: the
per-vehicle gains, the controller's memory and the numerical constants below (so they are defined
once; the kernels receive them in their packed parameter vector, see kernels.pack_params).

Setpoints follow PX4's NaN convention, per axis: a NaN position means velocity control on that
axis, a NaN velocity means no velocity feed-forward, a NaN acceleration means no acceleration
feed-forward (so NaN position and velocity on an axis holds zero velocity there; PX4 would fly that
axis on the acceleration setpoint alone). A NaN yaw holds the current yaw.

Hover is exact: the thrust setpoint is m (a_sp - g e3) with the airframe's m and g, so at a reached
position setpoint (zero errors, integrators at zero) the commanded thrust is exactly m g.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from .params import ControlGains, QuadParams

EPS = 1e-12
"""Floor under a norm before dividing by it (thrust vector, horizontal vectors, mixer spreads)."""
BRAKE_FRACTION = 0.5
"""Of the horizontal acceleration limit, for the braking cap on speed: the horizontal P part of the
velocity setpoint is capped at sqrt(2 a d) for the distance d still to go, a = BRAKE_FRACTION of the
horizontal acceleration the limits allow. A linear P alone asks for speed the vehicle cannot shed in
time (a 20 m step overshoots by metres); the cap binds only beyond d = 2 a / MPC_XY_P^2 (1.5 m with
the defaults)."""
YAW_SAT_TOL = 1e-9
"""The mixer reports yaw as saturated when it delivers less than (1 - YAW_SAT_TOL) of the demand.
Exactly "less than all of it" would be decided by rounding whenever the full yaw just fits (as it
does by construction when roll/pitch are scaled to the rotors' range), and the flag gates the yaw
rate integrator, so implementations that differ in the last bit would then fly differently."""
OPPOSITE_TOL = 1e-5
"""Two unit vectors count as opposite when the norm of their cross product is below this (and their
dot product negative): PX4's Quaternion(src, dst) then turns about an axis orthogonal to src."""
FULL_ATTITUDE_TOL = 1e-5
"""Reduced attitude: a thrust-axis turn whose quaternion x or y part exceeds 1 - FULL_ATTITUDE_TOL
(close to 180 deg) uses the full attitude setpoint instead (PX4 AttitudeControl)."""
YAW_WEIGHT_MIN = 1e-4
"""The yaw gain is divided by the yaw weight only above this weight (PX4 AttitudeControl)."""
XY_EXCESS_SQ_MIN = 1e-12
"""Horizontal anti-windup: the acceleration the thrust limits cut off counts as an excess only when
its squared norm (m^2/s^4) exceeds this."""


# --------------------------------------------------------------------------- per-vehicle gains


class GainArrays:
    """Each `ControlGains` field as a float array of shape (N,): one value per vehicle.

    Attribute access (`gains.xy_pos_p_per_s`) and item access by field or PX4 name
    (`gains["MPC_XY_P"]`) return the same array, a view into one (N, fields) matrix, so writing an
    element (`gains["MPC_XY_P"][i] = 1.2`) changes vehicle i only; assigning a whole field writes
    into the matrix too. `set(i, name, value)` validates first.
    """

    _INDEX = {name: j for j, name in enumerate(ControlGains.field_names())}

    def __init__(self, n: int, gains: ControlGains | Sequence[ControlGains] = ControlGains()) -> None:
        per_vehicle = [gains] * n if isinstance(gains, ControlGains) else list(gains)
        if len(per_vehicle) != n:
            raise ValueError(f"need {n} ControlGains (one per vehicle), got {len(per_vehicle)}")
        names = ControlGains.field_names()
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "matrix", np.array([[getattr(g, f) for f in names] for g in per_vehicle],
                                                    dtype=float).reshape(n, len(names)))

    def __getattr__(self, name: str) -> np.ndarray:
        j = GainArrays._INDEX.get(name)
        if j is None:
            raise AttributeError(name)
        return self.matrix[:, j]

    def __setattr__(self, name: str, value) -> None:
        if name not in GainArrays._INDEX:
            raise AttributeError(f"GainArrays has no field {name!r}")
        self.matrix[:, GainArrays._INDEX[name]] = value

    @staticmethod
    def field_name(name: str) -> str:
        """A ControlGains field name, given it or its PX4 parameter name."""
        if name in GainArrays._INDEX:
            return name
        fields = ControlGains.px4_names()
        if name in fields:
            return fields[name]
        raise KeyError(f"unknown controller gain {name!r}: use a ControlGains field or one of "
                       f"{sorted(fields)}")

    def __getitem__(self, name: str) -> np.ndarray:
        return self.matrix[:, GainArrays._INDEX[self.field_name(name)]]

    def vehicle(self, i: int) -> ControlGains:
        """Vehicle i's gains as a ControlGains."""
        return ControlGains(**dict(zip(ControlGains.field_names(), self.matrix[i].tolist())))

    def set(self, i: int, name: str, value: float) -> None:
        """Set one vehicle's gain; validated as ControlGains validates (raises ValueError)."""
        field = self.field_name(name)
        replace(self.vehicle(i), **{field: float(value)})
        self.matrix[i, GainArrays._INDEX[field]] = float(value)


# --------------------------------------------------------------------------- controller state


@dataclass(frozen=True)
class ControllerState:
    """The controller's memory for N vehicles (integrators start at zero). Frozen: the kernels
    write these arrays in place, so a field is changed by writing into it (`ctrl.q_sp[i] = ...`),
    never by rebinding it."""

    vel_int_ned: np.ndarray
    """Velocity-loop integrator, as an acceleration, m/s^2 (N, 3)."""
    rate_int_body: np.ndarray
    """Rate-loop integrator, as an angular acceleration, rad/s^2 (N, 3)."""
    omega_prev_body_rad_s: np.ndarray
    """Body rates at the previous rate-loop tick, for the D term (N, 3)."""
    thrust_sp_ned: np.ndarray
    """Thrust force vector setpoint from the position loop, N (N, 3)."""
    thrust_sp_n: np.ndarray
    """Collective thrust setpoint, N (N,)."""
    q_sp: np.ndarray
    """Attitude setpoint quaternion (w, x, y, z), body FRD -> NED (N, 4)."""
    rate_sp_body_rad_s: np.ndarray
    """Body-rate setpoint (N, 3)."""
    torque_sp_body_nm: np.ndarray
    """Torque setpoint to the mixer (N, 3)."""
    mixer_saturated: np.ndarray
    """Roll, pitch, yaw torque the mixer could not deliver at the last tick (N, 3) bool."""

    @classmethod
    def zeros(cls, n: int, params: QuadParams) -> "ControllerState":
        q = np.zeros((n, 4))
        q[:, 0] = 1.0
        thrust_vec = np.zeros((n, 3))
        thrust_vec[:, 2] = -params.hover_thrust_n
        return cls(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), thrust_vec,
                   np.full(n, params.hover_thrust_n), q, np.zeros((n, 3)), np.zeros((n, 3)),
                   np.zeros((n, 3), dtype=bool))
