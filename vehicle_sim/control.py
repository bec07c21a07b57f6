"""Cascaded multirotor controller (paper Fig. 3, after PX4), vectorised across the fleet.

    position P (+ velocity feed-forward; speed and braking limits)   -> velocity setpoint   [outer]
    velocity PID (conditional anti-windup; + acceleration feed-forward) -> acceleration setpoint
    acceleration -> thrust vector (tilt limit, vertical first) -> attitude + collective thrust
    attitude P (PX4 reduced attitude, yaw de-prioritised)          -> body-rate setpoint   [inner]
    rate PID + gyroscopic compensation omega x I omega              -> body torques
    mixer (`allocate`): eq. 5 inverted, rotors within [0, f_max], roll/pitch kept first

Every function takes arrays with the vehicle as the first axis and per-vehicle gains (`GainArrays`,
(N,) per field); none loops over vehicles. Setpoints follow PX4's NaN convention, per axis: a NaN
position means velocity control on that axis, a NaN velocity means no velocity feed-forward, a NaN
acceleration means no acceleration feed-forward (so NaN position and velocity on an axis holds zero
velocity there; PX4 would fly that axis on the acceleration setpoint alone). A NaN yaw holds the
current yaw.

Hover is exact: the thrust setpoint is m (a_sp - g e3) with the airframe's m and g, so at a reached
position setpoint (zero errors, integrators at zero) the commanded thrust is exactly m g.

The `reference_*_single` functions at the end are the same laws in plain scalar maths, one vehicle
at a time: the baseline of the benchmark and an oracle for the tests.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np

from .dynamics import _thrust_matrices
from .params import ControlGains, QuadParams

_EPS = 1e-12
BRAKE_FRACTION = 0.5  # of the horizontal acceleration limit, for the braking cap on speed
YAW_SAT_TOL = 1e-9
"""The mixer reports yaw as saturated when it delivers less than (1 - YAW_SAT_TOL) of the demand.
Exactly "less than all of it" would be decided by rounding whenever the full yaw just fits (as it
does by construction when roll/pitch are scaled to the rotors' range), and the flag gates the yaw
rate integrator, so engines that differ in the last bit would then fly differently."""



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

    def cols(self, names: tuple[str, ...] | np.ndarray) -> np.ndarray:
        """The fields `names` (or column indices) side by side, (N, len(names)), a copy."""
        idx = names if isinstance(names, np.ndarray) else GainArrays.index_of(*names)
        return self.matrix[:, idx]

    @staticmethod
    def index_of(*names: str) -> np.ndarray:
        """Column indices of fields `names` in `matrix`."""
        return np.array([GainArrays._INDEX[f] for f in names])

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


# Gain columns used together, per axis (x, y, z) or (roll, pitch, yaw), as column indices into
# GainArrays.matrix (one fancy-indexing operation per use in the loops).
_POS_P = GainArrays.index_of("xy_pos_p_per_s", "xy_pos_p_per_s", "z_pos_p_per_s")
_VEL_P = GainArrays.index_of("xy_vel_p_per_s", "xy_vel_p_per_s", "z_vel_p_per_s")
_VEL_I = GainArrays.index_of("xy_vel_i_per_s2", "xy_vel_i_per_s2", "z_vel_i_per_s2")
_VEL_D = GainArrays.index_of("xy_vel_d", "xy_vel_d", "z_vel_d")
_ATT_P = GainArrays.index_of("roll_p_per_s", "pitch_p_per_s", "yaw_p_per_s")
_RATE_MAX = GainArrays.index_of("roll_rate_max_deg_s", "pitch_rate_max_deg_s", "yaw_rate_max_deg_s")
_RATE_P = GainArrays.index_of("roll_rate_p_per_s", "pitch_rate_p_per_s", "yaw_rate_p_per_s")
_RATE_I = GainArrays.index_of("roll_rate_i_per_s2", "pitch_rate_i_per_s2", "yaw_rate_i_per_s2")
_RATE_D = GainArrays.index_of("roll_rate_d", "pitch_rate_d", "yaw_rate_d")
_RATE_INT_LIM = GainArrays.index_of("roll_rate_int_lim_rad_s2", "pitch_rate_int_lim_rad_s2",
                                    "yaw_rate_int_lim_rad_s2")


# --------------------------------------------------------------------------- controller state


@dataclass
class ControllerState:
    """The controller's memory for N vehicles (integrators start at zero)."""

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

    def reset_integrators(self, mask: np.ndarray, omega_body_rad_s: np.ndarray) -> None:
        """Zero the integrators of the vehicles in `mask` (disarmed); restart their D term."""
        self.vel_int_ned[mask] = 0.0
        self.rate_int_body[mask] = 0.0
        self.omega_prev_body_rad_s[mask] = omega_body_rad_s[mask]
        self.mixer_saturated[mask] = False


# --------------------------------------------------------------------------- quaternions (w, x, y, z)

# (a * b)_k = sum_ij C[i, j, k] a_i b_j (Hamilton product), so a product is one outer product + matmul.
_QMUL = np.zeros((4, 4, 4))
for _i, _j, _k, _s in [(0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
                       (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
                       (0, 2, 2, 1), (1, 3, 2, -1), (2, 0, 2, 1), (3, 1, 2, 1),
                       (0, 3, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1), (3, 0, 3, 1)]:
    _QMUL[_i, _j, _k] = _s
_QMUL = _QMUL.reshape(16, 4)
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (N, 4) quaternions."""
    return (a[:, :, None] * b[:, None, :]).reshape(len(a), 16) @ _QMUL


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * _CONJ


def quat_from_euler(euler_rad: np.ndarray) -> np.ndarray:
    """ZYX Euler (N, 3) -> quaternion of R = Rz(psi) Ry(theta) Rx(phi)."""
    h = 0.5 * euler_rad
    s, c = np.sin(h), np.cos(h)
    sr, sp, sy = s[:, 0], s[:, 1], s[:, 2]
    cr, cp, cy = c[:, 0], c[:, 1], c[:, 2]
    q = np.empty((len(euler_rad), 4))
    q[:, 0] = cr * cp * cy + sr * sp * sy
    q[:, 1] = sr * cp * cy - cr * sp * sy
    q[:, 2] = cr * sp * cy + sr * cp * sy
    q[:, 3] = cr * cp * sy - sr * sp * cy
    return q


def quat_dcm_z(q: np.ndarray) -> np.ndarray:
    """Third column of R(q): the body z axis in the world frame."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((len(q), 3))
    out[:, 0] = 2.0 * (w * y + x * z)
    out[:, 1] = 2.0 * (y * z - w * x)
    out[:, 2] = w * w - x * x - y * y + z * z
    return out


def quat_from_two_vectors(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Shortest rotation taking unit vectors src onto dst (PX4 Quaternion(src, dst)), (N, 3) -> (N, 4)."""
    cr = np.empty_like(src)
    cr[:, 0] = src[:, 1] * dst[:, 2] - src[:, 2] * dst[:, 1]
    cr[:, 1] = src[:, 2] * dst[:, 0] - src[:, 0] * dst[:, 2]
    cr[:, 2] = src[:, 0] * dst[:, 1] - src[:, 1] * dst[:, 0]
    dot = (src * dst).sum(axis=1)
    q = np.empty((len(src), 4))
    q[:, 0] = dot + 1.0
    q[:, 1:] = cr
    opposite = (np.sqrt((cr * cr).sum(axis=1)) < 1e-5) & (dot < 0)
    if opposite.any():  # 180 deg: turn about an axis orthogonal to src (PX4's choice of axis)
        a = np.abs(src[opposite])
        axis = np.zeros_like(a)
        pick = np.where(a[:, 0] < a[:, 1], np.where(a[:, 0] < a[:, 2], 0, 2), np.where(a[:, 1] < a[:, 2], 1, 2))
        axis[np.arange(len(a)), pick] = 1.0
        s = src[opposite]
        q[opposite, 0] = 0.0
        q[opposite, 1:] = np.column_stack([s[:, 1] * axis[:, 2] - s[:, 2] * axis[:, 1],
                                           s[:, 2] * axis[:, 0] - s[:, 0] * axis[:, 2],
                                           s[:, 0] * axis[:, 1] - s[:, 1] * axis[:, 0]])
    return q / np.sqrt((q * q).sum(axis=1))[:, None]


# --------------------------------------------------------------------------- outer loop


def _clip(a, lo, hi):
    """np.clip without its Python-level overhead (this runs at the rate-loop rate)."""
    return np.minimum(np.maximum(a, lo), hi)


def _finite_or_zero(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, 0.0)


def _limit_norm_xy(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Scale the horizontal part of (N, 3) v to at most `limit` (N,), in place; returns the scale."""
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.minimum(1.0, limit / np.maximum(norm, _EPS))
    v[:, 0] *= scale
    v[:, 1] *= scale
    return scale


def velocity_setpoint(p_ned: np.ndarray, sp_pos_ned: np.ndarray, sp_vel_ned: np.ndarray, gains: GainArrays,
                      params: QuadParams) -> np.ndarray:
    """Position P + velocity feed-forward, then the limits: the velocity setpoint (N, 3).

    Besides PX4's speed limits, the horizontal P part is capped at sqrt(2 a d) for the distance d
    still to go, a = BRAKE_FRACTION of the horizontal acceleration the limits allow: a linear P
    alone asks for speed the vehicle cannot shed in time, and a 20 m step overshoots by metres.
    The cap only binds beyond d = 2 a / MPC_XY_P^2 (1.5 m with the defaults), i.e. at the start of
    a large step while the vehicle is still slow, and on the braking ramp of a long one.
    """
    kp = gains.cols(_POS_P)
    err = np.where(np.isfinite(sp_pos_ned), sp_pos_ned - p_ned, 0.0)
    vel_sp = kp * err
    acc_cap = np.minimum(gains.acc_hor_max_m_s2,
                         params.gravity_m_s2 * np.tan(np.radians(gains.tilt_max_air_deg)))
    _limit_norm_xy(vel_sp, np.sqrt(2.0 * BRAKE_FRACTION * acc_cap * np.hypot(err[:, 0], err[:, 1])))
    vel_sp += _finite_or_zero(sp_vel_ned)
    _limit_norm_xy(vel_sp, gains.xy_vel_max_m_s)
    vel_sp[:, 2] = _clip(vel_sp[:, 2], -gains.z_vel_max_up_m_s, gains.z_vel_max_dn_m_s)
    return vel_sp


def thrust_from_acceleration(acc_sp_ned: np.ndarray, gains: GainArrays, params: QuadParams) -> np.ndarray:
    """Acceleration setpoint -> thrust force vector setpoint (N, 3), NED, in newtons.

    m (a - g e3) exactly, then: at least MPC_THR_MIN upward; vertical thrust first, up to the
    maximum less a horizontal reserve (MPC_THR_XY_MARG); horizontal thrust limited by the tilt limit
    and by what the maximum leaves. Vertical acceleration is thus kept when saturated.
    """
    m, g = params.mass_kg, params.gravity_m_s2
    t_full = 4.0 * params.max_rotor_thrust_n
    t_max = gains.thr_max * t_full
    t_min = gains.thr_min * t_full
    f_x = m * acc_sp_ned[:, 0]
    f_y = m * acc_sp_ned[:, 1]
    f_z = np.minimum(m * (acc_sp_ned[:, 2] - g), -t_min)
    f_xy = np.hypot(f_x, f_y)
    reserve_xy = np.minimum(f_xy, gains.thr_xy_margin * t_max)
    f_z = np.maximum(f_z, -np.sqrt(np.maximum(t_max * t_max - reserve_xy * reserve_xy, 0.0)))
    f_xy_max = np.minimum(-f_z * np.tan(np.radians(gains.tilt_max_air_deg)),
                          np.sqrt(np.maximum(t_max * t_max - f_z * f_z, 0.0)))
    scale = np.minimum(1.0, f_xy_max / np.maximum(f_xy, _EPS))
    return np.column_stack((f_x * scale, f_y * scale, f_z))


def position_control(p_ned: np.ndarray, v_ned: np.ndarray, accel_ned: np.ndarray, sp_pos_ned: np.ndarray,
                     sp_vel_ned: np.ndarray, sp_acc_ned: np.ndarray, vel_int_ned: np.ndarray,
                     gains: GainArrays, params: QuadParams, dt: float,
                     integrate: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outer loop for N vehicles: returns (thrust force vector setpoint (N, 3) NED, new integrator).

    `p_ned` and the setpoints are in each vehicle's local frame; `accel_ned` is the measured
    acceleration (D term on the measurement, as PX4); `integrate` (N,) bool freezes the
    integrators where false (on the ground).
    """
    vel_sp = velocity_setpoint(p_ned, sp_pos_ned, sp_vel_ned, gains, params)
    vel_err = vel_sp - v_ned
    kv = gains.cols(_VEL_P)
    ki = gains.cols(_VEL_I)
    kd = gains.cols(_VEL_D)
    acc_sp = kv * vel_err + vel_int_ned - kd * accel_ned + _finite_or_zero(sp_acc_ned)
    acc_limited = acc_sp.copy()
    _limit_norm_xy(acc_limited, gains.acc_hor_max_m_s2)
    thrust_ned = thrust_from_acceleration(acc_limited, gains, params)

    # Anti-windup by conditional integration: an axis whose output is saturated (thrust limits,
    # tilt or horizontal acceleration limit) does not integrate an error that pushes further into
    # the saturation. (PX4's horizontal back-calculation with gain 2/P instead drives the
    # integrator negative for as long as a large step saturates, and the vehicle then creeps for
    # seconds after arriving.)
    m, g = params.mass_kg, params.gravity_m_s2
    f_z_wanted = m * (acc_limited[:, 2] - g)
    stop_z = ((thrust_ned[:, 2] < f_z_wanted) & (vel_err[:, 2] > 0)) | \
        ((thrust_ned[:, 2] > f_z_wanted) & (vel_err[:, 2] < 0))
    excess_x, excess_y = acc_sp[:, 0] - thrust_ned[:, 0] / m, acc_sp[:, 1] - thrust_ned[:, 1] / m
    stop_xy = (excess_x * excess_x + excess_y * excess_y > 1e-12) & \
        (vel_err[:, 0] * excess_x + vel_err[:, 1] * excess_y > 0)
    run = np.column_stack((integrate & ~stop_xy, integrate & ~stop_xy, integrate & ~stop_z))
    vel_int = vel_int_ned + np.where(run, ki * vel_err * dt, 0.0)
    vel_int[:, 2] = _clip(vel_int[:, 2], -g, g)
    return thrust_ned, vel_int


def attitude_setpoint(thrust_ned: np.ndarray, sp_yaw_rad: np.ndarray,
                      yaw_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thrust vector + yaw -> (attitude setpoint quaternion (N, 4), collective thrust (N,)).

    Body z is along -thrust; the ZYX Euler angles with the setpoint yaw that give that body z are
    exactly PX4's bodyzToAttitude (body x in the vertical plane of the heading).
    """
    thrust_n = np.sqrt((thrust_ned * thrust_ned).sum(axis=1))
    b3 = -thrust_ned / np.maximum(thrust_n, _EPS)[:, None]
    b3[thrust_n < _EPS] = (0.0, 0.0, 1.0)
    yaw = np.where(np.isfinite(sp_yaw_rad), sp_yaw_rad, yaw_rad)
    c, s = np.cos(yaw), np.sin(yaw)
    bx = c * b3[:, 0] + s * b3[:, 1]   # body z in the heading frame: (sin th cos ph, -sin ph, cos th cos ph)
    by = c * b3[:, 1] - s * b3[:, 0]
    bz = b3[:, 2]
    roll = np.arctan2(-by, np.hypot(bx, bz))
    pitch = np.arctan2(bx, bz)
    return quat_from_euler(np.column_stack((roll, pitch, yaw))), thrust_n


# --------------------------------------------------------------------------- inner loop


def attitude_control(q: np.ndarray, q_sp: np.ndarray, gains: GainArrays) -> np.ndarray:
    """PX4 AttitudeControl::update for N vehicles: (N, 4) attitude, setpoint -> body-rate setpoint (N, 3)."""
    yaw_w = _clip(gains.yaw_weight, 0.0, 1.0)
    yaw_p = np.where(yaw_w > 1e-4, gains.yaw_p_per_s / np.maximum(yaw_w, 1e-4), gains.yaw_p_per_s)
    # Reduced attitude: first turn the thrust axis, then add yaw weighted by yaw_w.
    e_z, e_z_d = quat_dcm_z(q), quat_dcm_z(q_sp)
    q_red = quat_from_two_vectors(e_z, e_z_d)
    full = (np.abs(q_red[:, 1]) > 1.0 - 1e-5) | (np.abs(q_red[:, 2]) > 1.0 - 1e-5)
    q_red = np.where(full[:, None], q_sp, quat_mul(q_red, q))
    q_mix = quat_mul(quat_conj(q_red), q_sp)
    q_mix *= np.where(q_mix[:, 0] < 0, -1.0, 1.0)[:, None]
    w_mix = _clip(q_mix[:, 0], -1.0, 1.0)
    z_mix = _clip(q_mix[:, 3], -1.0, 1.0)
    q_yaw = np.zeros_like(q)
    q_yaw[:, 0] = np.cos(yaw_w * np.arccos(w_mix))
    q_yaw[:, 3] = np.sin(yaw_w * np.arcsin(z_mix))
    q_d = quat_mul(q_red, q_yaw)
    q_e = quat_mul(quat_conj(q), q_d)
    e = 2.0 * q_e[:, 1:] * np.where(q_e[:, 0] < 0, -1.0, 1.0)[:, None]
    rate_max = np.radians(gains.cols(_RATE_MAX))
    kp = gains.cols(_ATT_P)
    kp[:, 2] = yaw_p
    return np.minimum(np.maximum(e * kp, -rate_max), rate_max)


def rate_control(omega_body_rad_s: np.ndarray, rate_sp_body_rad_s: np.ndarray, rate_int_body: np.ndarray,
                 omega_prev_body_rad_s: np.ndarray, gains: GainArrays, params: QuadParams, dt: float,
                 integrate: np.ndarray, saturated_prev: np.ndarray | None = None,
                 torque_prev_body_nm: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rate PID in angular acceleration, times inertia, plus omega x I omega (cancels eq. 7's
    cross-coupling). Returns (torque setpoint (N, 3) N m, new integrator).

    The D term acts on the measured angular acceleration (finite difference of omega, as PX4).
    Anti-windup as PX4: an axis the mixer saturated at the previous tick (`saturated_prev`, with the
    torque it was asked for) does not integrate further in that direction.
    """
    ix, iy, iz = params.inertia_xx_kg_m2, params.inertia_yy_kg_m2, params.inertia_zz_kg_m2
    kp, ki, kd = gains.cols(_RATE_P), gains.cols(_RATE_I), gains.cols(_RATE_D)
    lim = gains.cols(_RATE_INT_LIM)
    err = rate_sp_body_rad_s - omega_body_rad_s
    omega_dot = (omega_body_rad_s - omega_prev_body_rad_s) / dt
    ang_acc = kp * err + rate_int_body - kd * omega_dot
    p, q, r = omega_body_rad_s[:, 0], omega_body_rad_s[:, 1], omega_body_rad_s[:, 2]
    torque = np.empty_like(ang_acc)
    torque[:, 0] = ix * ang_acc[:, 0] + (iz - iy) * q * r
    torque[:, 1] = iy * ang_acc[:, 1] + (ix - iz) * p * r
    torque[:, 2] = iz * ang_acc[:, 2] + (iy - ix) * p * q
    run = integrate[:, None]
    if saturated_prev is not None:
        run = run & ~(saturated_prev & (err * torque_prev_body_nm > 0))
    rate_int = _clip(rate_int_body + np.where(run, ki * err * dt, 0.0), -lim, lim)
    return torque, rate_int


def _yaw_groups(b: np.ndarray, f_max: float, yaw_up: np.ndarray):
    """Bounds of a common shift for each diagonal rotor pair, given base thrusts b (N, 4).

    Rotors 1, 3 and rotors 2, 4 share their yaw sign. For the pair that yaw pushes up (`yaw_up`)
    return (lo, hi) of u = shift + w, for the other pair of v = shift - w: 0 <= b_i + shift +- w <= f_max.
    """
    lo13, hi13 = np.maximum(-b[:, 0], -b[:, 2]), np.minimum(f_max - b[:, 0], f_max - b[:, 2])
    lo24, hi24 = np.maximum(-b[:, 1], -b[:, 3]), np.minimum(f_max - b[:, 1], f_max - b[:, 3])
    return (np.where(yaw_up, lo13, lo24), np.where(yaw_up, hi13, hi24),
            np.where(yaw_up, lo24, lo13), np.where(yaw_up, hi24, hi13))


def allocate(thrust_n: np.ndarray, torque_body_nm: np.ndarray,
             params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """Invert eq. 5 to rotor thrusts (N, 4) within [0, f_max], keeping roll/pitch first.

    Priorities: roll/pitch torque > collective thrust > yaw torque. Any command the rotors can
    deliver is eq. 5 inverted exactly. Otherwise the yaw torque is reduced first; the collective is
    shifted only when no yaw reduction alone fits roll/pitch, and then by the least amount, with as
    much yaw as that leaves; roll/pitch are scaled down (direction kept) only when their spread
    across the rotors exceeds f_max. Small closed-form LP: with shift s and yaw part w >= 0 the pair
    that yaw pushes up needs u = s + w in [p_lo, p_hi], the other v = s - w in [m_lo, m_hi]; the
    smallest and largest feasible s come from the least and greatest points of that lattice.
    Returns (rotor thrusts, (N, 3) bool: roll, pitch, yaw torque not fully delivered).
    """
    _, a_inv = _thrust_matrices(params)
    f_max = params.max_rotor_thrust_n
    base = thrust_n[:, None] * a_inv[:, 0]
    d_rp = torque_body_nm[:, 0:1] * a_inv[:, 1] + torque_body_nm[:, 1:2] * a_inv[:, 2]
    d_yaw = torque_body_nm[:, 2:3] * a_inv[:, 3]
    yaw_up = d_yaw[:, 0] >= 0  # rotors 1, 3 get +w (else rotors 2, 4)
    w_full = np.abs(d_yaw[:, 0])
    b = base + d_rp
    p_lo, p_hi, m_lo, m_hi = _yaw_groups(b, f_max, yaw_up)
    u_lo = np.maximum(p_lo, m_lo)
    v_lo = np.maximum(m_lo, u_lo - 2.0 * w_full)
    feasible = (u_lo <= p_hi) & (v_lo <= m_hi)
    k_rp = np.ones(len(b))
    if not feasible.all():  # roll/pitch out of reach: scale them until they fit with no yaw
        spread = d_rp.max(axis=1) - d_rp.min(axis=1)
        k_rp = np.where(feasible, 1.0, np.minimum(1.0, f_max / np.maximum(spread, _EPS)))
        b = base + d_rp * k_rp[:, None]
        p_lo, p_hi, m_lo, m_hi = _yaw_groups(b, f_max, yaw_up)
        u_lo = np.maximum(p_lo, m_lo)
        v_lo = np.maximum(m_lo, u_lo - 2.0 * w_full)
    v_hi = np.minimum(m_hi, p_hi)
    u_hi = np.minimum(p_hi, v_hi + 2.0 * w_full)
    shift = _clip(0.0, 0.5 * (u_lo + v_lo), 0.5 * (u_hi + v_hi))
    # Yaw room left at that shift (u = shift + w <= p_hi, v = shift - w >= m_lo), written without a
    # "(shift + w_full) - shift" round trip: a yaw with room to spare gives w == w_full exactly.
    w = _clip(np.minimum(p_hi - shift, shift - m_lo), 0.0, w_full)
    k_yaw = np.where(w_full > 0, w / np.maximum(w_full, _EPS), 1.0)
    saturated = np.empty((len(b), 3), dtype=bool)
    saturated[:, 0] = saturated[:, 1] = k_rp < 1.0
    saturated[:, 2] = w < (1.0 - YAW_SAT_TOL) * w_full
    return _clip(b + shift[:, None] + k_yaw[:, None] * d_yaw, 0.0, f_max), saturated


def mix(thrust_n: np.ndarray, torque_body_nm: np.ndarray, params: QuadParams) -> np.ndarray:
    """`allocate` without the saturation flags: (N,) thrust, (N, 3) torque -> (N, 4) rotor thrusts."""
    return allocate(thrust_n, torque_body_nm, params)[0]


# --------------------------------------------------------------------------- scalar reference


def _qmul1(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qconj1(q):
    return (q[0], -q[1], -q[2], -q[3])


def _dcm_z1(q):
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def reference_quat_from_euler_single(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quat_two_vectors1(src, dst):
    cr = (src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2],
          src[0] * dst[1] - src[1] * dst[0])
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dot < 0:
        a = [abs(c) for c in src]
        k = (0 if a[0] < a[2] else 2) if a[0] < a[1] else (1 if a[1] < a[2] else 2)
        ax = [0.0, 0.0, 0.0]
        ax[k] = 1.0
        q = (0.0, src[1] * ax[2] - src[2] * ax[1], src[2] * ax[0] - src[0] * ax[2],
             src[0] * ax[1] - src[1] * ax[0])
    else:
        q = (dot + 1.0, *cr)
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q)


def _fin(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def reference_position_control_single(p, v, a, sp_pos, sp_vel, sp_acc, vel_int, g: ControlGains,
                                      params: QuadParams, dt: float, integrate: bool):
    """`position_control` for one vehicle, scalar maths: returns (thrust_ned [3], vel_int [3])."""
    m, grav = params.mass_kg, params.gravity_m_s2
    kp = (g.xy_pos_p_per_s, g.xy_pos_p_per_s, g.z_pos_p_per_s)
    e = [sp_pos[k] - p[k] if math.isfinite(sp_pos[k]) else 0.0 for k in range(3)]
    vel_sp = [kp[k] * e[k] for k in range(3)]
    acc_cap = min(g.acc_hor_max_m_s2, grav * math.tan(math.radians(g.tilt_max_air_deg)))
    v_brake = math.sqrt(2.0 * BRAKE_FRACTION * acc_cap * math.hypot(e[0], e[1]))
    n = math.hypot(vel_sp[0], vel_sp[1])
    if n > v_brake:
        s = v_brake / n
        vel_sp[0] *= s
        vel_sp[1] *= s
    vel_sp = [vel_sp[k] + _fin(sp_vel[k]) for k in range(3)]
    n = math.hypot(vel_sp[0], vel_sp[1])
    if n > g.xy_vel_max_m_s:
        s = g.xy_vel_max_m_s / n
        vel_sp[0] *= s
        vel_sp[1] *= s
    vel_sp[2] = min(max(vel_sp[2], -g.z_vel_max_up_m_s), g.z_vel_max_dn_m_s)
    err = [vel_sp[k] - v[k] for k in range(3)]
    kv = (g.xy_vel_p_per_s, g.xy_vel_p_per_s, g.z_vel_p_per_s)
    ki = (g.xy_vel_i_per_s2, g.xy_vel_i_per_s2, g.z_vel_i_per_s2)
    kd = (g.xy_vel_d, g.xy_vel_d, g.z_vel_d)
    acc = [kv[k] * err[k] + vel_int[k] - kd[k] * a[k] + _fin(sp_acc[k]) for k in range(3)]
    acc_l = list(acc)
    n = math.hypot(acc_l[0], acc_l[1])
    if n > g.acc_hor_max_m_s2:
        s = g.acc_hor_max_m_s2 / n
        acc_l[0] *= s
        acc_l[1] *= s
    t_full = 4.0 * params.max_rotor_thrust_n
    t_max, t_min = g.thr_max * t_full, g.thr_min * t_full
    f_x, f_y = m * acc_l[0], m * acc_l[1]
    f_z_wanted = m * (acc_l[2] - grav)
    f_z = min(f_z_wanted, -t_min)
    f_xy = math.hypot(f_x, f_y)
    reserve = min(f_xy, g.thr_xy_margin * t_max)
    f_z = max(f_z, -math.sqrt(max(t_max * t_max - reserve * reserve, 0.0)))
    f_xy_max = min(-f_z * math.tan(math.radians(g.tilt_max_air_deg)),
                   math.sqrt(max(t_max * t_max - f_z * f_z, 0.0)))
    if f_xy > f_xy_max:
        s = f_xy_max / f_xy
        f_x *= s
        f_y *= s
    thrust = [f_x, f_y, f_z]
    stop_z = (f_z < f_z_wanted and err[2] > 0) or (f_z > f_z_wanted and err[2] < 0)
    ex, ey = acc[0] - f_x / m, acc[1] - f_y / m
    stop_xy = ex * ex + ey * ey > 1e-12 and err[0] * ex + err[1] * ey > 0
    run = (integrate and not stop_xy, integrate and not stop_xy, integrate and not stop_z)
    new_int = [vel_int[k] + (ki[k] * err[k] * dt if run[k] else 0.0) for k in range(3)]
    new_int[2] = min(max(new_int[2], -grav), grav)
    return thrust, new_int


def reference_attitude_setpoint_single(thrust_ned, sp_yaw_rad: float, yaw_rad: float):
    """`attitude_setpoint` for one vehicle: returns (q_sp (4,), thrust N)."""
    t = math.sqrt(sum(c * c for c in thrust_ned))
    b3 = [-c / t for c in thrust_ned] if t >= _EPS else [0.0, 0.0, 1.0]
    yaw = sp_yaw_rad if math.isfinite(sp_yaw_rad) else yaw_rad
    c, s = math.cos(yaw), math.sin(yaw)
    bx, by, bz = c * b3[0] + s * b3[1], c * b3[1] - s * b3[0], b3[2]
    return reference_quat_from_euler_single(math.atan2(-by, math.hypot(bx, bz)), math.atan2(bx, bz), yaw), t


def reference_attitude_control_single(q, q_sp, g: ControlGains):
    """`attitude_control` for one vehicle: returns the body-rate setpoint (3,)."""
    yaw_w = min(max(g.yaw_weight, 0.0), 1.0)
    yaw_p = g.yaw_p_per_s / yaw_w if yaw_w > 1e-4 else g.yaw_p_per_s
    q_red = _quat_two_vectors1(_dcm_z1(q), _dcm_z1(q_sp))
    q_red = q_sp if abs(q_red[1]) > 1.0 - 1e-5 or abs(q_red[2]) > 1.0 - 1e-5 else _qmul1(q_red, q)
    q_mix = _qmul1(_qconj1(q_red), q_sp)
    if q_mix[0] < 0:
        q_mix = tuple(-c for c in q_mix)
    w_mix, z_mix = min(max(q_mix[0], -1.0), 1.0), min(max(q_mix[3], -1.0), 1.0)
    q_d = _qmul1(q_red, (math.cos(yaw_w * math.acos(w_mix)), 0.0, 0.0, math.sin(yaw_w * math.asin(z_mix))))
    q_e = _qmul1(_qconj1(q), q_d)
    sign = -1.0 if q_e[0] < 0 else 1.0
    gains = (g.roll_p_per_s, g.pitch_p_per_s, yaw_p)
    limits = (g.roll_rate_max_deg_s, g.pitch_rate_max_deg_s, g.yaw_rate_max_deg_s)
    return [min(max(2.0 * sign * q_e[k + 1] * gains[k], -math.radians(limits[k])), math.radians(limits[k]))
            for k in range(3)]


def reference_rate_control_single(omega, rate_sp, rate_int, omega_prev, g: ControlGains, params: QuadParams,
                                  dt: float, integrate: bool, saturated_prev=(False, False, False),
                                  torque_prev=(0.0, 0.0, 0.0)):
    """`rate_control` for one vehicle: returns (torque (3,), rate_int (3,))."""
    inertia = (params.inertia_xx_kg_m2, params.inertia_yy_kg_m2, params.inertia_zz_kg_m2)
    kp = (g.roll_rate_p_per_s, g.pitch_rate_p_per_s, g.yaw_rate_p_per_s)
    ki = (g.roll_rate_i_per_s2, g.pitch_rate_i_per_s2, g.yaw_rate_i_per_s2)
    kd = (g.roll_rate_d, g.pitch_rate_d, g.yaw_rate_d)
    lim = (g.roll_rate_int_lim_rad_s2, g.pitch_rate_int_lim_rad_s2, g.yaw_rate_int_lim_rad_s2)
    p, q, r = omega
    ix, iy, iz = inertia
    gyro = ((iz - iy) * q * r, (ix - iz) * p * r, (iy - ix) * p * q)
    torque, new_int = [], []
    for k in range(3):
        err = rate_sp[k] - omega[k]
        acc = kp[k] * err + rate_int[k] - kd[k] * ((omega[k] - omega_prev[k]) / dt)
        torque.append(inertia[k] * acc + gyro[k])
        run = integrate and not (saturated_prev[k] and err * torque_prev[k] > 0)
        new_int.append(min(max(rate_int[k] + (ki[k] * err * dt if run else 0.0), -lim[k]), lim[k]))
    return torque, new_int


def reference_allocate_single(thrust_n: float, torque, params: QuadParams):
    """`allocate` for one vehicle: returns (4 rotor thrusts, (roll, pitch, yaw) saturated)."""
    _, a_inv = _thrust_matrices(params)
    a_inv = a_inv.tolist()
    f_max = params.max_rotor_thrust_n
    base = [thrust_n * a_inv[i][0] for i in range(4)]
    d_rp = [torque[0] * a_inv[i][1] + torque[1] * a_inv[i][2] for i in range(4)]
    d_yaw = [torque[2] * a_inv[i][3] for i in range(4)]
    up, down = ((0, 2), (1, 3)) if d_yaw[0] >= 0 else ((1, 3), (0, 2))
    w_full = abs(d_yaw[0])

    def bounds(b):
        p_lo, p_hi = max(-b[up[0]], -b[up[1]]), min(f_max - b[up[0]], f_max - b[up[1]])
        m_lo, m_hi = max(-b[down[0]], -b[down[1]]), min(f_max - b[down[0]], f_max - b[down[1]])
        u_lo = max(p_lo, m_lo)
        return p_lo, p_hi, m_lo, m_hi, u_lo, max(m_lo, u_lo - 2.0 * w_full)

    b = [base[i] + d_rp[i] for i in range(4)]
    p_lo, p_hi, m_lo, m_hi, u_lo, v_lo = bounds(b)
    k_rp = 1.0
    if not (u_lo <= p_hi and v_lo <= m_hi):
        k_rp = min(1.0, f_max / max(max(d_rp) - min(d_rp), _EPS))
        b = [base[i] + d_rp[i] * k_rp for i in range(4)]
        p_lo, p_hi, m_lo, m_hi, u_lo, v_lo = bounds(b)
    v_hi = min(m_hi, p_hi)
    u_hi = min(p_hi, v_hi + 2.0 * w_full)
    shift = min(max(0.0, 0.5 * (u_lo + v_lo)), 0.5 * (u_hi + v_hi))
    w = min(max(min(p_hi - shift, shift - m_lo), 0.0), w_full)
    k_yaw = w / max(w_full, _EPS) if w_full > 0 else 1.0
    rotors = [min(max(b[i] + shift + k_yaw * d_yaw[i], 0.0), f_max) for i in range(4)]
    return rotors, (k_rp < 1.0, k_rp < 1.0, w < (1.0 - YAW_SAT_TOL) * w_full)
