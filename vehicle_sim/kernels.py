"""The vehicles' engine: physics and controller compiled with numba, what `Fleet.step` runs.

Scalar kernels for ONE vehicle (the controller of vehicle_sim.control's cascade, the dynamics of
vehicle_sim.dynamics) and a driver, `fleet_step`, that loops over the vehicles and over the
physics steps; its docstring is where the tick order is written down. The oracle the tests hold
these kernels to is vehicle_sim.reference (plain scalar Python, same model, laws and tick order).

Data: the Fleet's own arrays, packed once into a `FleetArrays` named tuple when the Fleet is made
and written in place (state (N, 16), setpoints, controller memory, the (N, n_fields) gain matrix
with `gain_columns()` naming the columns the kernels use), plus the airframe and the controller's
constants packed by `pack_params` into one float64 vector. Nothing airframe-, constant- or
gain-layout-specific is compiled in, so the on-disk cache (`cache=True`) stays valid when params.py
or control.py change; it is invalidated by edits to this file.

Caching: numba stores the compiled code in $NUMBA_CACHE_DIR if set, else in `__pycache__` beside
this file, else (read-only checkout) in the user cache directory (~/.cache/numba). If no location
is writable the kernels are compiled in every process, uncached (`CACHING` is False and
`CACHE_PROBLEM` says why), decided once at import. A cold cache costs some seconds of compilation at
the first import.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numba import types

from . import control
from .dynamics import thrust_matrices
from .params import ControlGains, QuadParams

# --------------------------------------------------------------------------- decorators


def _cache_probe():  # a function of this file, to ask numba whether it can cache this file's code
    return 0


def _cache_problem() -> str | None:
    """Why numba cannot cache this module's kernels (no writable cache location), or None."""
    try:
        numba.njit(cache=True)(_cache_probe)  # the cache locator is chosen here, not at the first call
    except RuntimeError as exc:  # "cannot cache function ...: no locator available"
        return str(exc)
    return None


CACHE_PROBLEM: str | None = _cache_problem()
CACHING = CACHE_PROBLEM is None


def _jit(*sig, **opts):
    """numba.njit, cached when some cache location is writable (`CACHING`).
    Use bare (`@_jit`) or with a signature and options (`@_jit(SIG)`, `@_jit(inline="always")`)."""
    opts.setdefault("error_model", "numpy")  # x / 0 -> inf / nan as numpy, no exception checks
    if len(sig) == 1 and callable(sig[0]) and not isinstance(sig[0], types.Type):
        return _jit(**opts)(sig[0])
    return numba.njit(*sig, cache=CACHING, **opts)


# --------------------------------------------------------------------------- packed parameters

# Index of each airframe constant in the vector from pack_params.
(P_MASS, P_G, P_IX, P_IY, P_IZ, P_FMAX, P_TAU_M, P_DRAG,  # the airframe
 P_EPS, P_BRAKE, P_YAW_SAT_TOL, P_OPPOSITE_TOL, P_FULL_ATT_TOL, P_YAW_W_MIN, P_XY_EXCESS_SQ) = range(15)
P_A = 15       # 16 entries: A (wrench = A @ rotor thrusts), row-major
P_AINV = 31    # 16 entries: A^-1
N_PARAMS = 47

# The gains the kernels read, in the order of `gain_columns()`; G_* index that vector.
GAIN_FIELDS = (
    "xy_pos_p_per_s", "z_pos_p_per_s", "xy_vel_max_m_s", "z_vel_max_up_m_s", "z_vel_max_dn_m_s",
    "xy_vel_p_per_s", "xy_vel_i_per_s2", "xy_vel_d", "z_vel_p_per_s", "z_vel_i_per_s2", "z_vel_d",
    "acc_hor_max_m_s2", "tilt_max_air_deg", "thr_min", "thr_max", "thr_xy_margin",
    "roll_p_per_s", "pitch_p_per_s", "yaw_p_per_s", "yaw_weight",
    "roll_rate_max_deg_s", "pitch_rate_max_deg_s", "yaw_rate_max_deg_s",
    "roll_rate_p_per_s", "roll_rate_i_per_s2", "roll_rate_d",
    "pitch_rate_p_per_s", "pitch_rate_i_per_s2", "pitch_rate_d",
    "yaw_rate_p_per_s", "yaw_rate_i_per_s2", "yaw_rate_d",
    "roll_rate_int_lim_rad_s2", "pitch_rate_int_lim_rad_s2", "yaw_rate_int_lim_rad_s2",
)
(G_XY_P, G_Z_P, G_XY_VMAX, G_Z_VUP, G_Z_VDN,
 G_XY_VP, G_XY_VI, G_XY_VD, G_Z_VP, G_Z_VI, G_Z_VD,
 G_ACC_HOR, G_TILT, G_THR_MIN, G_THR_MAX, G_THR_XY_MARG,
 G_ROLL_P, G_PITCH_P, G_YAW_P, G_YAW_W,
 G_ROLL_RMAX, G_PITCH_RMAX, G_YAW_RMAX,
 G_ROLL_RP, G_ROLL_RI, G_ROLL_RD,
 G_PITCH_RP, G_PITCH_RI, G_PITCH_RD,
 G_YAW_RP, G_YAW_RI, G_YAW_RD,
 G_ROLL_ILIM, G_PITCH_ILIM, G_YAW_ILIM) = range(len(GAIN_FIELDS))


def pack_params(params: QuadParams) -> np.ndarray:
    """The airframe and the controller's constants (vehicle_sim.control) as the kernels' float64 vector."""
    a, a_inv = thrust_matrices(params)
    out = np.empty(N_PARAMS)
    out[:P_A] = (params.mass_kg, params.gravity_m_s2, params.inertia_xx_kg_m2, params.inertia_yy_kg_m2,
                 params.inertia_zz_kg_m2, params.max_rotor_thrust_n, params.motor_time_constant_s,
                 params.linear_drag_n_s_per_m, control.EPS, control.BRAKE_FRACTION, control.YAW_SAT_TOL,
                 control.OPPOSITE_TOL, control.FULL_ATTITUDE_TOL, control.YAW_WEIGHT_MIN,
                 control.XY_EXCESS_SQ_MIN)
    out[P_A:P_AINV] = a.ravel()
    out[P_AINV:] = a_inv.ravel()
    return out


def gain_columns() -> np.ndarray:
    """Column of `GainArrays.matrix` for each of GAIN_FIELDS (int64)."""
    index = {name: j for j, name in enumerate(ControlGains.field_names())}
    return np.array([index[f] for f in GAIN_FIELDS], dtype=np.int64)


# --------------------------------------------------------------------------- numpy-style helpers


@_jit(inline="always")
def _min(a, b):
    """np.minimum (NaN propagates)."""
    return a if (a <= b or a != a) else b


@_jit(inline="always")
def _max(a, b):
    """np.maximum (NaN propagates)."""
    return a if (a >= b or a != a) else b


@_jit(inline="always")
def _clip(a, lo, hi):
    return _min(_max(a, lo), hi)


@_jit(inline="always")
def _fin(a):
    return a if math.isfinite(a) else 0.0


# --------------------------------------------------------------------------- quaternions (w, x, y, z)


@_jit(inline="always")
def qmul_1(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@_jit(inline="always")
def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


@_jit(inline="always")
def _dcm_z(q):
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


@_jit
def quat_from_euler_1(phi, theta, psi):
    sr, cr = math.sin(0.5 * phi), math.cos(0.5 * phi)
    sp, cp = math.sin(0.5 * theta), math.cos(0.5 * theta)
    sy, cy = math.sin(0.5 * psi), math.cos(0.5 * psi)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


@_jit
def _quat_two_vectors(src, dst, opposite_tol):
    """Shortest rotation taking unit vector src onto dst (PX4 Quaternion(src, dst)); opposite vectors
    turn about an axis orthogonal to src (PX4's choice of axis)."""
    c0 = src[1] * dst[2] - src[2] * dst[1]
    c1 = src[2] * dst[0] - src[0] * dst[2]
    c2 = src[0] * dst[1] - src[1] * dst[0]
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) < opposite_tol and dot < 0:
        a0, a1, a2 = abs(src[0]), abs(src[1]), abs(src[2])
        k = (0 if a0 < a2 else 2) if a0 < a1 else (1 if a1 < a2 else 2)
        e0 = 1.0 if k == 0 else 0.0
        e1 = 1.0 if k == 1 else 0.0
        e2 = 1.0 if k == 2 else 0.0
        q0, q1, q2, q3 = (0.0, src[1] * e2 - src[2] * e1, src[2] * e0 - src[0] * e2,
                          src[0] * e1 - src[1] * e0)
    else:
        q0, q1, q2, q3 = dot + 1.0, c0, c1, c2
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    return (q0 / n, q1 / n, q2 / n, q3 / n)


# --------------------------------------------------------------------------- controller, one vehicle


@_jit
def _limit_xy(x, y, limit, eps):
    """(x, y) scaled to norm <= limit."""
    scale = _min(1.0, limit / _max(math.hypot(x, y), eps))
    return x * scale, y * scale


@_jit
def position_control_1(p, v, a, sp_pos, sp_vel, sp_acc, vel_int, g, gc, prm, dt, integrate):
    """The outer loop: position P + velocity feed-forward, the speed limits and the braking cap
    (control.BRAKE_FRACTION) -> velocity setpoint; velocity PID (D on the measured acceleration `a`,
    as PX4) + acceleration feed-forward -> acceleration setpoint; -> thrust force vector.

    p and the setpoints are in the vehicle's local frame (tuples of 3); g: its gain row, gc:
    gain_columns(); `integrate` false freezes the integrators (on the ground). Returns (thrust force
    setpoint NED (3,), new velocity integrator (3,)).

    Thrust from acceleration: m (a - g e3) exactly, then at least MPC_THR_MIN upward; vertical
    thrust first, up to the maximum less a horizontal reserve (MPC_THR_XY_MARG); horizontal thrust
    limited by the tilt limit and by what the maximum leaves, so vertical acceleration is kept when
    saturated. Anti-windup by conditional integration: an axis whose output is saturated (thrust
    limits, tilt or horizontal acceleration limit) does not integrate an error that pushes further
    into the saturation. (PX4's horizontal back-calculation with gain 2/P instead drives the
    integrator negative for as long as a large step saturates, and the vehicle then creeps for
    seconds after arriving.)"""
    m, grav, eps = prm[P_MASS], prm[P_G], prm[P_EPS]
    # velocity setpoint
    kp_xy, kp_z = g[gc[G_XY_P]], g[gc[G_Z_P]]
    e0 = sp_pos[0] - p[0] if math.isfinite(sp_pos[0]) else 0.0
    e1 = sp_pos[1] - p[1] if math.isfinite(sp_pos[1]) else 0.0
    e2 = sp_pos[2] - p[2] if math.isfinite(sp_pos[2]) else 0.0
    vs0, vs1, vs2 = kp_xy * e0, kp_xy * e1, kp_z * e2
    tilt_tan = math.tan(math.radians(g[gc[G_TILT]]))
    acc_hor = g[gc[G_ACC_HOR]]
    acc_cap = _min(acc_hor, grav * tilt_tan)
    vs0, vs1 = _limit_xy(vs0, vs1, math.sqrt(2.0 * prm[P_BRAKE] * acc_cap * math.hypot(e0, e1)), eps)
    vs0 += _fin(sp_vel[0])
    vs1 += _fin(sp_vel[1])
    vs2 += _fin(sp_vel[2])
    vs0, vs1 = _limit_xy(vs0, vs1, g[gc[G_XY_VMAX]], eps)
    vs2 = _clip(vs2, -g[gc[G_Z_VUP]], g[gc[G_Z_VDN]])
    # velocity PID -> acceleration setpoint
    ve0, ve1, ve2 = vs0 - v[0], vs1 - v[1], vs2 - v[2]
    kv_xy, kv_z = g[gc[G_XY_VP]], g[gc[G_Z_VP]]
    ki_xy, ki_z = g[gc[G_XY_VI]], g[gc[G_Z_VI]]
    kd_xy, kd_z = g[gc[G_XY_VD]], g[gc[G_Z_VD]]
    acc0 = kv_xy * ve0 + vel_int[0] - kd_xy * a[0] + _fin(sp_acc[0])
    acc1 = kv_xy * ve1 + vel_int[1] - kd_xy * a[1] + _fin(sp_acc[1])
    acc2 = kv_z * ve2 + vel_int[2] - kd_z * a[2] + _fin(sp_acc[2])
    al0, al1 = _limit_xy(acc0, acc1, acc_hor, eps)
    al2 = acc2
    # thrust from acceleration
    t_full = 4.0 * prm[P_FMAX]
    t_max = g[gc[G_THR_MAX]] * t_full
    t_min = g[gc[G_THR_MIN]] * t_full
    f_x = m * al0
    f_y = m * al1
    f_z = _min(m * (al2 - grav), -t_min)
    f_xy = math.hypot(f_x, f_y)
    reserve_xy = _min(f_xy, g[gc[G_THR_XY_MARG]] * t_max)
    f_z = _max(f_z, -math.sqrt(_max(t_max * t_max - reserve_xy * reserve_xy, 0.0)))
    f_xy_max = _min(-f_z * tilt_tan, math.sqrt(_max(t_max * t_max - f_z * f_z, 0.0)))
    scale = _min(1.0, f_xy_max / _max(f_xy, eps))
    th0, th1, th2 = f_x * scale, f_y * scale, f_z
    # conditional integration (anti-windup)
    f_z_wanted = m * (al2 - grav)
    stop_z = (th2 < f_z_wanted and ve2 > 0) or (th2 > f_z_wanted and ve2 < 0)
    ex, ey = acc0 - th0 / m, acc1 - th1 / m
    stop_xy = (ex * ex + ey * ey > prm[P_XY_EXCESS_SQ]) and (ve0 * ex + ve1 * ey > 0)
    run_xy = integrate and not stop_xy
    run_z = integrate and not stop_z
    vi0 = vel_int[0] + (ki_xy * ve0 * dt if run_xy else 0.0)
    vi1 = vel_int[1] + (ki_xy * ve1 * dt if run_xy else 0.0)
    vi2 = _clip(vel_int[2] + (ki_z * ve2 * dt if run_z else 0.0), -grav, grav)
    return (th0, th1, th2), (vi0, vi1, vi2)


@_jit
def attitude_setpoint_1(thrust, sp_yaw, yaw_now, eps):
    """Thrust vector + yaw -> (attitude setpoint q_sp (4,), collective thrust N).

    Body z is along -thrust; the ZYX Euler angles with the setpoint yaw that give that body z are
    exactly PX4's bodyzToAttitude (body x in the vertical plane of the heading). A NaN sp_yaw holds
    the current yaw."""
    t = math.sqrt(thrust[0] * thrust[0] + thrust[1] * thrust[1] + thrust[2] * thrust[2])
    if t < eps:
        b0, b1, b2 = 0.0, 0.0, 1.0
    else:
        d = _max(t, eps)
        b0, b1, b2 = -thrust[0] / d, -thrust[1] / d, -thrust[2] / d
    yaw = sp_yaw if math.isfinite(sp_yaw) else yaw_now
    c, s = math.cos(yaw), math.sin(yaw)
    bx = c * b0 + s * b1
    by = c * b1 - s * b0
    bz = b2
    roll = math.atan2(-by, math.hypot(bx, bz))
    pitch = math.atan2(bx, bz)
    return quat_from_euler_1(roll, pitch, yaw), t


@_jit
def attitude_control_1(q, q_sp, g, gc, prm):
    """PX4 AttitudeControl::update: attitude q, setpoint q_sp -> body-rate setpoint (3,).

    Reduced attitude: first turn the thrust axis, then add the yaw error weighted by yaw_w (the yaw
    gain divided by yaw_w to compensate)."""
    yaw_w_min = prm[P_YAW_W_MIN]
    yaw_w = _clip(g[gc[G_YAW_W]], 0.0, 1.0)
    yaw_p = g[gc[G_YAW_P]] / _max(yaw_w, yaw_w_min) if yaw_w > yaw_w_min else g[gc[G_YAW_P]]
    q_red = _quat_two_vectors(_dcm_z(q), _dcm_z(q_sp), prm[P_OPPOSITE_TOL])
    full_tol = prm[P_FULL_ATT_TOL]
    if abs(q_red[1]) > 1.0 - full_tol or abs(q_red[2]) > 1.0 - full_tol:
        q_red = q_sp
    else:
        q_red = qmul_1(q_red, q)
    q_mix = qmul_1(_qconj(q_red), q_sp)
    if q_mix[0] < 0:
        q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
    w_mix = _clip(q_mix[0], -1.0, 1.0)
    z_mix = _clip(q_mix[3], -1.0, 1.0)
    q_yaw = (math.cos(yaw_w * math.acos(w_mix)), 0.0, 0.0, math.sin(yaw_w * math.asin(z_mix)))
    q_d = qmul_1(q_red, q_yaw)
    q_e = qmul_1(_qconj(q), q_d)
    sign = -1.0 if q_e[0] < 0 else 1.0
    r0 = math.radians(g[gc[G_ROLL_RMAX]])
    r1 = math.radians(g[gc[G_PITCH_RMAX]])
    r2 = math.radians(g[gc[G_YAW_RMAX]])
    return (_min(_max(2.0 * q_e[1] * sign * g[gc[G_ROLL_P]], -r0), r0),
            _min(_max(2.0 * q_e[2] * sign * g[gc[G_PITCH_P]], -r1), r1),
            _min(_max(2.0 * q_e[3] * sign * yaw_p, -r2), r2))


@_jit
def rate_control_1(omega, rate_sp, rate_int, omega_prev, g, gc, prm, dt, integrate, sat_prev, torque_prev):
    """Rate PID in angular acceleration, times inertia, plus omega x I omega (cancels eq. 7's
    cross-coupling): (torque setpoint (3,) N m, new rate integrator (3,)).

    The D term acts on the measured angular acceleration (finite difference of omega, as PX4).
    Anti-windup as PX4: an axis the mixer saturated at the previous tick (`sat_prev`, with the
    torque it was asked for) does not integrate further in that direction."""
    ix, iy, iz = prm[P_IX], prm[P_IY], prm[P_IZ]
    p, q, r = omega
    e0, e1, e2 = rate_sp[0] - p, rate_sp[1] - q, rate_sp[2] - r
    od0, od1, od2 = (p - omega_prev[0]) / dt, (q - omega_prev[1]) / dt, (r - omega_prev[2]) / dt
    aa0 = g[gc[G_ROLL_RP]] * e0 + rate_int[0] - g[gc[G_ROLL_RD]] * od0
    aa1 = g[gc[G_PITCH_RP]] * e1 + rate_int[1] - g[gc[G_PITCH_RD]] * od1
    aa2 = g[gc[G_YAW_RP]] * e2 + rate_int[2] - g[gc[G_YAW_RD]] * od2
    t0 = ix * aa0 + (iz - iy) * q * r
    t1 = iy * aa1 + (ix - iz) * p * r
    t2 = iz * aa2 + (iy - ix) * p * q
    run0 = integrate and not (sat_prev[0] and e0 * torque_prev[0] > 0)
    run1 = integrate and not (sat_prev[1] and e1 * torque_prev[1] > 0)
    run2 = integrate and not (sat_prev[2] and e2 * torque_prev[2] > 0)
    l0, l1, l2 = g[gc[G_ROLL_ILIM]], g[gc[G_PITCH_ILIM]], g[gc[G_YAW_ILIM]]
    i0 = _clip(rate_int[0] + (g[gc[G_ROLL_RI]] * e0 * dt if run0 else 0.0), -l0, l0)
    i1 = _clip(rate_int[1] + (g[gc[G_PITCH_RI]] * e1 * dt if run1 else 0.0), -l1, l1)
    i2 = _clip(rate_int[2] + (g[gc[G_YAW_RI]] * e2 * dt if run2 else 0.0), -l2, l2)
    return (t0, t1, t2), (i0, i1, i2)


@_jit
def _yaw_groups(b0, b1, b2, b3, f_max, yaw_up):
    lo13, hi13 = _max(-b0, -b2), _min(f_max - b0, f_max - b2)
    lo24, hi24 = _max(-b1, -b3), _min(f_max - b1, f_max - b3)
    if yaw_up:
        return lo13, hi13, lo24, hi24
    return lo24, hi24, lo13, hi13


@_jit
def allocate_1(thrust_n, torque, prm):
    """The mixer: invert eq. 5 to rotor thrusts (4,) within [0, f_max], keeping roll/pitch first.

    Priorities: roll/pitch torque > collective thrust > yaw torque. Any command the rotors can
    deliver is eq. 5 inverted exactly. Otherwise the yaw torque is reduced first; the collective is
    shifted only when no yaw reduction alone fits roll/pitch, and then by the least amount, with as
    much yaw as that leaves; roll/pitch are scaled down (direction kept) only when their spread
    across the rotors exceeds f_max. Small closed-form LP: with shift s and yaw part w >= 0 the pair
    that yaw pushes up needs u = s + w in [p_lo, p_hi], the other v = s - w in [m_lo, m_hi]; the
    smallest and largest feasible s come from the least and greatest points of that lattice.
    Returns (rotor thrusts, (roll, pitch, yaw) torque not fully delivered)."""
    f_max, eps = prm[P_FMAX], prm[P_EPS]
    ai = P_AINV
    t0, t1, t2 = torque
    base0, base1, base2, base3 = (thrust_n * prm[ai + 0], thrust_n * prm[ai + 4],
                                  thrust_n * prm[ai + 8], thrust_n * prm[ai + 12])
    d0 = t0 * prm[ai + 1] + t1 * prm[ai + 2]
    d1 = t0 * prm[ai + 5] + t1 * prm[ai + 6]
    d2 = t0 * prm[ai + 9] + t1 * prm[ai + 10]
    d3 = t0 * prm[ai + 13] + t1 * prm[ai + 14]
    y0, y1, y2, y3 = t2 * prm[ai + 3], t2 * prm[ai + 7], t2 * prm[ai + 11], t2 * prm[ai + 15]
    yaw_up = y0 >= 0
    w_full = abs(y0)
    b0, b1, b2, b3 = base0 + d0, base1 + d1, base2 + d2, base3 + d3
    p_lo, p_hi, m_lo, m_hi = _yaw_groups(b0, b1, b2, b3, f_max, yaw_up)
    u_lo = _max(p_lo, m_lo)
    v_lo = _max(m_lo, u_lo - 2.0 * w_full)
    k_rp = 1.0
    if not (u_lo <= p_hi and v_lo <= m_hi):  # roll/pitch out of reach: scale them down
        spread = max(max(d0, d1), max(d2, d3)) - min(min(d0, d1), min(d2, d3))
        k_rp = _min(1.0, f_max / _max(spread, eps))
        b0, b1, b2, b3 = base0 + d0 * k_rp, base1 + d1 * k_rp, base2 + d2 * k_rp, base3 + d3 * k_rp
        p_lo, p_hi, m_lo, m_hi = _yaw_groups(b0, b1, b2, b3, f_max, yaw_up)
        u_lo = _max(p_lo, m_lo)
        v_lo = _max(m_lo, u_lo - 2.0 * w_full)
    v_hi = _min(m_hi, p_hi)
    u_hi = _min(p_hi, v_hi + 2.0 * w_full)
    shift = _clip(0.0, 0.5 * (u_lo + v_lo), 0.5 * (u_hi + v_hi))
    w = _clip(_min(p_hi - shift, shift - m_lo), 0.0, w_full)
    k_yaw = w / _max(w_full, eps) if w_full > 0 else 1.0
    rotors = (_clip(b0 + shift + k_yaw * y0, 0.0, f_max), _clip(b1 + shift + k_yaw * y1, 0.0, f_max),
              _clip(b2 + shift + k_yaw * y2, 0.0, f_max), _clip(b3 + shift + k_yaw * y3, 0.0, f_max))
    return rotors, (k_rp < 1.0, k_rp < 1.0, w < (1.0 - prm[P_YAW_SAT_TOL]) * w_full)


# --------------------------------------------------------------------------- dynamics, one vehicle


@_jit
def derivative_1(x, cmd, prm, out):
    """d/dt of one 16-vector state x (eq. 5-8, motor lag, drag) under clipped rotor commands cmd (4,) -> out."""
    m, grav = prm[P_MASS], prm[P_G]
    ix, iy, iz = prm[P_IX], prm[P_IY], prm[P_IZ]
    tau_m, drag = prm[P_TAU_M], prm[P_DRAG]
    f0, f1, f2, f3 = x[12], x[13], x[14], x[15]
    a = P_A
    thrust = f0 * prm[a + 0] + f1 * prm[a + 1] + f2 * prm[a + 2] + f3 * prm[a + 3]
    tau0 = f0 * prm[a + 4] + f1 * prm[a + 5] + f2 * prm[a + 6] + f3 * prm[a + 7]
    tau1 = f0 * prm[a + 8] + f1 * prm[a + 9] + f2 * prm[a + 10] + f3 * prm[a + 11]
    tau2 = f0 * prm[a + 12] + f1 * prm[a + 13] + f2 * prm[a + 14] + f3 * prm[a + 15]
    out[0], out[1], out[2] = x[3], x[4], x[5]
    sf, st, sp = math.sin(x[6]), math.sin(x[7]), math.sin(x[8])
    cf, ct, cp = math.cos(x[6]), math.cos(x[7]), math.cos(x[8])
    k = thrust / m
    ax = -k * (cp * st * cf + sp * sf)
    ay = -k * (sp * st * cf - cp * sf)
    az = grav - k * (ct * cf)
    if drag != 0.0:
        c = drag / m
        ax -= c * x[3]
        ay -= c * x[4]
        az -= c * x[5]
    out[3], out[4], out[5] = ax, ay, az
    p, q, r = x[9], x[10], x[11]
    qs_rc = q * sf + r * cf
    out[6] = p + qs_rc * (st / ct)
    out[7] = q * cf - r * sf
    out[8] = qs_rc / ct
    out[9] = (tau0 - (iz - iy) * q * r) / ix
    out[10] = (tau1 - (ix - iz) * p * r) / iy
    out[11] = (tau2 - (iy - ix) * p * q) / iz
    if tau_m > 0:
        for j in range(4):
            out[12 + j] = (cmd[j] - x[12 + j]) / tau_m
    else:
        for j in range(4):
            out[12 + j] = 0.0


@_jit
def rk4_1(x_old, rotor_cmd, prm, dt, x_new, work):
    """One classical RK4 step of the free-flight dynamics (no ground), the rotor commands (4,) clipped
    and held over dt: x_old (16,) -> x_new (16,); roll and yaw wrapped into [-pi, pi). `work` is
    scratch of shape (6, 16)."""
    _rk4(x_old, rotor_cmd, prm, dt, x_new, work[0], work[1], work[2], work[3], work[4], work[5])


@_jit(inline="always")
def _rk4(x_old, rotor_cmd, prm, dt, x_new, x0, xs, k1, k2, k3, cmd):
    """rk4_1 on scratch rows given one by one (16,) each: the driver makes them once per call,
    not once per step (each view is a reference count taken and dropped)."""
    f_max = prm[P_FMAX]
    for j in range(4):
        cmd[j] = _clip(rotor_cmd[j], 0.0, f_max)
    for j in range(16):
        x0[j] = x_old[j]
    if prm[P_TAU_M] <= 0:
        for j in range(4):
            x0[12 + j] = cmd[j]
    h = 0.5 * dt
    derivative_1(x0, cmd, prm, k1)
    for j in range(16):
        xs[j] = x0[j] + h * k1[j]
    derivative_1(xs, cmd, prm, k2)
    for j in range(16):
        xs[j] = x0[j] + h * k2[j]
    derivative_1(xs, cmd, prm, k3)
    for j in range(16):
        xs[j] = x0[j] + dt * k3[j]
    derivative_1(xs, cmd, prm, x_new)  # k4, then the update in place
    h6 = dt / 6.0
    for j in range(16):
        x_new[j] = x0[j] + h6 * (k1[j] + 2.0 * (k2[j] + k3[j]) + x_new[j])
    for j in (6, 8):  # roll and yaw into [-pi, pi); in-range angles untouched
        if abs(x_new[j]) > math.pi:
            x_new[j] = (x_new[j] + math.pi) % (2.0 * math.pi) - math.pi


@_jit
def ground_contact_1(x_new, x_old, on_ground_old, prm):
    """The ground plane z_D = 0 (vehicle_sim.dynamics) applied to a step's result, in place; returns on_ground."""
    if not x_new[2] >= 0.0:
        return False
    thrust_n = x_new[12] + x_new[13] + x_new[14] + x_new[15]
    up_n = thrust_n * math.cos(x_new[6]) * math.cos(x_new[7])
    rest = up_n <= prm[P_MASS] * prm[P_G]
    x_new[2] = 0.0
    x_new[5] = _min(x_new[5], 0.0)
    if rest:
        for j in (3, 4, 5, 9, 10, 11, 6, 7):
            x_new[j] = 0.0
        if on_ground_old:
            x_new[0], x_new[1], x_new[8] = x_old[0], x_old[1], x_old[8]
    return rest


# --------------------------------------------------------------------------- the driver


class FleetArrays(NamedTuple):
    """Everything `fleet_step` reads and writes: the Fleet's own arrays (written in place) and its
    fixed rates. Built once by the Fleet (vehicle_sim.fleet), which guarantees the shapes: the
    kernels index these arrays unchecked. `fleet_step` takes it as a plain tuple,
    `tuple(fleet_arrays)`: numba's dispatcher types a plain tuple in C but a named one in Python,
    ~2.5 us more per call."""

    prm: np.ndarray            # (N_PARAMS,) pack_params(airframe)
    gain_cols: np.ndarray      # (len(GAIN_FIELDS),) int64, gain_columns()
    gains: np.ndarray          # (N, fields) GainArrays.matrix
    spawn_ned: np.ndarray      # (N, 3) local frame origins
    x: np.ndarray              # (N, 16) state (vehicle_sim.dynamics)
    on_ground: np.ndarray      # (N,) bool
    accel_ned: np.ndarray      # (N, 3) measured acceleration over the last step
    max_tilt_deg: np.ndarray   # (N,)
    rotor_cmd_n: np.ndarray    # (N, 4) mixer output
    armed: np.ndarray          # (N,) bool
    sp_pos_ned: np.ndarray     # (N, 3) setpoints, local frame, NaN = unused
    sp_vel_ned: np.ndarray     # (N, 3)
    sp_acc_ned: np.ndarray     # (N, 3)
    sp_yaw_rad: np.ndarray     # (N,)
    vel_int: np.ndarray        # (N, 3) controller memory (control.ControllerState)
    rate_int: np.ndarray       # (N, 3)
    omega_prev: np.ndarray     # (N, 3)
    thrust_sp_ned: np.ndarray  # (N, 3)
    thrust_sp_n: np.ndarray    # (N,)
    q_sp: np.ndarray           # (N, 4)
    rate_sp: np.ndarray        # (N, 3)
    torque_sp: np.ndarray      # (N, 3)
    saturated: np.ndarray      # (N, 3) bool
    pos_div: int               # physics steps per position-loop tick
    att_div: int               # physics steps per attitude-loop tick
    dt: float                  # physics step, s
    rate_hz: float             # physics rate, 1 / dt
    pos_dt: float              # position-loop period, s
    att_dt: float              # attitude-loop period, s


_F1, _F2 = types.float64[::1], types.float64[:, ::1]
_B1, _B2 = types.boolean[::1], types.boolean[:, ::1]
PACKED_TYPE = types.Tuple((
    _F1, types.int64[::1], _F2,                               # prm, gain columns, gain matrix
    _F2, _F2, _B1, _F2, _F1, _F2,                              # spawn, x, on_ground, accel, max tilt, rotor cmd
    _B1, _F2, _F2, _F2, _F1,                                   # armed, sp pos, vel, acc, yaw
    _F2, _F2, _F2, _F2, _F1, _F2, _F2, _F2, _B2,               # controller memory
    types.int64, types.int64, types.float64, types.float64, types.float64, types.float64,  # rates
))  # the types of FleetArrays' fields, in their order


@_jit(types.void(PACKED_TYPE, types.int64, types.int64))
def fleet_step(packed, n_steps, step_count):
    """Advance every vehicle of `packed` (tuple(FleetArrays)) by n_steps physics steps, in place.

    The tick order, written down once (Fleet.step, reference.ReferenceVehicle.step and the host
    refer here). At physics step k (counted from the Fleet's creation, dt = 1 / physics rate):

        1. k % pos_div == 0, the position loop: position_control_1 -> attitude_setpoint_1 (thrust
           vector and attitude setpoint from the current state); disarmed: integrators reset
        2. k % att_div == 0, the attitude loop: quat_from_euler_1 -> attitude_control_1 ->
           rate_control_1 -> allocate_1 -> rotor commands (0 when disarmed; integrators reset)
        3. always, the physics: rk4_1 over dt with those rotor commands held (eq. 5-8, motor lag,
           drag; angles wrapped) -> ground_contact_1 -> measured acceleration, largest tilt

    so the controllers always compute from the current state and the physics then integrates. The
    loop rates divide the physics rate (decimation): the position loop runs on steps 0, d, 2d, ...
    Vehicles are independent, so looping vehicles outermost gives the same numbers as stepping the
    whole fleet one step at a time."""
    a = FleetArrays(*packed)
    prm, gc, gains, spawn, x = a.prm, a.gain_cols, a.gains, a.spawn_ned, a.x
    on_ground, accel, max_tilt, rotor_cmd, armed = a.on_ground, a.accel_ned, a.max_tilt_deg, a.rotor_cmd_n, a.armed
    sp_pos, sp_vel, sp_acc, sp_yaw = a.sp_pos_ned, a.sp_vel_ned, a.sp_acc_ned, a.sp_yaw_rad
    vel_int, rate_int, omega_prev, thrust_sp_ned = a.vel_int, a.rate_int, a.omega_prev, a.thrust_sp_ned
    thrust_sp_n, q_sp, rate_sp, torque_sp, saturated = a.thrust_sp_n, a.q_sp, a.rate_sp, a.torque_sp, a.saturated
    pos_div, att_div, dt, rate_hz, pos_dt, att_dt = a.pos_div, a.att_div, a.dt, a.rate_hz, a.pos_dt, a.att_dt
    x_old = np.empty(16)
    x_new = np.empty(16)
    x0, xs, k1, k2, k3, cmd = np.empty(16), np.empty(16), np.empty(16), np.empty(16), np.empty(16), np.empty(4)
    for i in range(x.shape[0]):
        g = gains[i]
        xi = x[i]
        cmd_i = rotor_cmd[i]
        is_armed = armed[i]
        for s in range(n_steps):
            k = step_count + s
            integrate = is_armed and not on_ground[i]
            if k % pos_div == 0:
                thrust, vi = position_control_1(
                    (xi[0] - spawn[i, 0], xi[1] - spawn[i, 1], xi[2] - spawn[i, 2]), (xi[3], xi[4], xi[5]),
                    (accel[i, 0], accel[i, 1], accel[i, 2]), (sp_pos[i, 0], sp_pos[i, 1], sp_pos[i, 2]),
                    (sp_vel[i, 0], sp_vel[i, 1], sp_vel[i, 2]), (sp_acc[i, 0], sp_acc[i, 1], sp_acc[i, 2]),
                    (vel_int[i, 0], vel_int[i, 1], vel_int[i, 2]), g, gc, prm, pos_dt, integrate)
                qs, t_n = attitude_setpoint_1(thrust, sp_yaw[i], xi[8], prm[P_EPS])
                for j in range(3):
                    thrust_sp_ned[i, j] = thrust[j]
                    vel_int[i, j] = vi[j]
                for j in range(4):
                    q_sp[i, j] = qs[j]
                thrust_sp_n[i] = t_n
                if not is_armed:
                    for j in range(3):
                        vel_int[i, j] = 0.0
                        rate_int[i, j] = 0.0
                        omega_prev[i, j] = xi[9 + j]
                        saturated[i, j] = False
            if k % att_div == 0:
                omega = (xi[9], xi[10], xi[11])
                q = quat_from_euler_1(xi[6], xi[7], xi[8])
                rs = attitude_control_1(q, (q_sp[i, 0], q_sp[i, 1], q_sp[i, 2], q_sp[i, 3]), g, gc, prm)
                torque, ri = rate_control_1(
                    omega, rs, (rate_int[i, 0], rate_int[i, 1], rate_int[i, 2]),
                    (omega_prev[i, 0], omega_prev[i, 1], omega_prev[i, 2]), g, gc, prm, att_dt, integrate,
                    (saturated[i, 0], saturated[i, 1], saturated[i, 2]),
                    (torque_sp[i, 0], torque_sp[i, 1], torque_sp[i, 2]))
                rotors, sat = allocate_1(thrust_sp_n[i], torque, prm)
                for j in range(3):
                    rate_sp[i, j] = rs[j]
                    torque_sp[i, j] = torque[j]
                    rate_int[i, j] = ri[j]
                    omega_prev[i, j] = omega[j]
                    saturated[i, j] = sat[j]
                for j in range(4):
                    cmd_i[j] = rotors[j] if is_armed else 0.0
                if not is_armed:
                    for j in range(3):
                        vel_int[i, j] = 0.0
                        rate_int[i, j] = 0.0
                        omega_prev[i, j] = omega[j]
                        saturated[i, j] = False
            for j in range(16):
                x_old[j] = xi[j]
            _rk4(x_old, cmd_i, prm, dt, x_new, x0, xs, k1, k2, k3, cmd)
            on_ground[i] = ground_contact_1(x_new, x_old, on_ground[i], prm)
            for j in range(3):
                accel[i, j] = (x_new[3 + j] - x_old[3 + j]) * rate_hz
            tilt = math.degrees(math.acos(_clip(math.cos(x_new[6]) * math.cos(x_new[7]), -1.0, 1.0)))
            max_tilt[i] = _max(max_tilt[i], tilt)
            for j in range(16):
                xi[j] = x_new[j]
