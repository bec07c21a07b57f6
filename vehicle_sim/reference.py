"""The vehicle model and controller in plain scalar Python, one vehicle at a time: the oracle.

The tests hold the compiled engine (vehicle_sim.kernels, run by vehicle_sim.fleet.Fleet) to this
module, and tools/bench/physics.py uses `ReferenceVehicle` as its per-vehicle baseline. It is the
same model (vehicle_sim.dynamics), the same laws (vehicle_sim.control describes the cascade and
holds the constants both use) and the same tick order (written down once, in
vehicle_sim.kernels.fleet_step), written for reading: lists and floats, no numpy in the loop, no
compilation. No product module imports it (tests/test_layers.py checks).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

from .control import (BRAKE_FRACTION, EPS, FULL_ATTITUDE_TOL, OPPOSITE_TOL, XY_EXCESS_SQ_MIN, YAW_SAT_TOL,
                      YAW_WEIGHT_MIN)
from .dynamics import STATE_SIZE, thrust_matrices
from .fleet import decimation
from .params import ControlGains, QuadParams

if TYPE_CHECKING:
    from .fleet import Fleet

# --------------------------------------------------------------------------- controller

def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qconj(q):
    return (q[0], -q[1], -q[2], -q[3])


def _dcm_z(q):
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def quat_from_euler(phi: float, theta: float, psi: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quat_two_vectors(src, dst):
    cr = (src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2],
          src[0] * dst[1] - src[1] * dst[0])
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < OPPOSITE_TOL and dot < 0:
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


def position_control(p, v, a, sp_pos, sp_vel, sp_acc, vel_int, g: ControlGains,
                                      params: QuadParams, dt: float, integrate: bool):
    """Outer loop (kernels.position_control_1): local-frame position, velocity, measured acceleration and
    setpoints (3 each) -> (thrust force setpoint NED [3], new velocity integrator [3])."""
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
    stop_xy = ex * ex + ey * ey > XY_EXCESS_SQ_MIN and err[0] * ex + err[1] * ey > 0
    run = (integrate and not stop_xy, integrate and not stop_xy, integrate and not stop_z)
    new_int = [vel_int[k] + (ki[k] * err[k] * dt if run[k] else 0.0) for k in range(3)]
    new_int[2] = min(max(new_int[2], -grav), grav)
    return thrust, new_int


def attitude_setpoint(thrust_ned, sp_yaw_rad: float, yaw_rad: float):
    """Thrust vector + yaw -> (attitude setpoint q_sp (4,), collective thrust N) (kernels.attitude_setpoint_1)."""
    t = math.sqrt(sum(c * c for c in thrust_ned))
    b3 = [-c / t for c in thrust_ned] if t >= EPS else [0.0, 0.0, 1.0]
    yaw = sp_yaw_rad if math.isfinite(sp_yaw_rad) else yaw_rad
    c, s = math.cos(yaw), math.sin(yaw)
    bx, by, bz = c * b3[0] + s * b3[1], c * b3[1] - s * b3[0], b3[2]
    return quat_from_euler(math.atan2(-by, math.hypot(bx, bz)), math.atan2(bx, bz), yaw), t


def attitude_control(q, q_sp, g: ControlGains):
    """PX4 reduced attitude control (kernels.attitude_control_1): the body-rate setpoint (3,)."""
    yaw_w = min(max(g.yaw_weight, 0.0), 1.0)
    yaw_p = g.yaw_p_per_s / yaw_w if yaw_w > YAW_WEIGHT_MIN else g.yaw_p_per_s
    q_red = _quat_two_vectors(_dcm_z(q), _dcm_z(q_sp))
    full = abs(q_red[1]) > 1.0 - FULL_ATTITUDE_TOL or abs(q_red[2]) > 1.0 - FULL_ATTITUDE_TOL
    q_red = q_sp if full else _qmul(q_red, q)
    q_mix = _qmul(_qconj(q_red), q_sp)
    if q_mix[0] < 0:
        q_mix = tuple(-c for c in q_mix)
    w_mix, z_mix = min(max(q_mix[0], -1.0), 1.0), min(max(q_mix[3], -1.0), 1.0)
    q_d = _qmul(q_red, (math.cos(yaw_w * math.acos(w_mix)), 0.0, 0.0, math.sin(yaw_w * math.asin(z_mix))))
    q_e = _qmul(_qconj(q), q_d)
    sign = -1.0 if q_e[0] < 0 else 1.0
    gains = (g.roll_p_per_s, g.pitch_p_per_s, yaw_p)
    limits = (g.roll_rate_max_deg_s, g.pitch_rate_max_deg_s, g.yaw_rate_max_deg_s)
    return [min(max(2.0 * sign * q_e[k + 1] * gains[k], -math.radians(limits[k])), math.radians(limits[k]))
            for k in range(3)]


def rate_control(omega, rate_sp, rate_int, omega_prev, g: ControlGains, params: QuadParams,
                                  dt: float, integrate: bool, saturated_prev=(False, False, False),
                                  torque_prev=(0.0, 0.0, 0.0)):
    """Rate PID + gyroscopic compensation (kernels.rate_control_1): (torque (3,), rate_int (3,))."""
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


def allocate(thrust_n: float, torque, params: QuadParams):
    """The mixer (kernels.allocate_1): (4 rotor thrusts, (roll, pitch, yaw) saturated)."""
    _, a_inv = thrust_matrices(params)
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
        k_rp = min(1.0, f_max / max(max(d_rp) - min(d_rp), EPS))
        b = [base[i] + d_rp[i] * k_rp for i in range(4)]
        p_lo, p_hi, m_lo, m_hi, u_lo, v_lo = bounds(b)
    v_hi = min(m_hi, p_hi)
    u_hi = min(p_hi, v_hi + 2.0 * w_full)
    shift = min(max(0.0, 0.5 * (u_lo + v_lo)), 0.5 * (u_hi + v_hi))
    w = min(max(min(p_hi - shift, shift - m_lo), 0.0), w_full)
    k_yaw = w / max(w_full, EPS) if w_full > 0 else 1.0
    rotors = [min(max(b[i] + shift + k_yaw * d_yaw[i], 0.0), f_max) for i in range(4)]
    return rotors, (k_rp < 1.0, k_rp < 1.0, w < (1.0 - YAW_SAT_TOL) * w_full)


# --------------------------------------------------------------------------- physics


def physics_step(state: Sequence[float], on_ground: bool, rotor_cmd_n: Sequence[float],
                 params: QuadParams, dt: float) -> tuple[list[float], bool]:
    """One RK4 step of eq. 5-8 (rotor commands clipped and held), then the ground (vehicle_sim.dynamics).

    `state` is the 16 numbers of one row of the fleet state; returns (new state, on_ground).
    """
    m, g = params.mass_kg, params.gravity_m_s2
    ix, iy, iz = params.inertia_xx_kg_m2, params.inertia_yy_kg_m2, params.inertia_zz_kg_m2
    kt, kq, la = params.k_thrust_n_per_rad2_s2, params.k_torque_nm_per_rad2_s2, params.arm_moment_arm_m
    f_max, tau_m, drag = params.max_rotor_thrust_n, params.motor_time_constant_s, params.linear_drag_n_s_per_m
    cmd = [min(max(c, 0.0), f_max) for c in rotor_cmd_n]
    x0 = list(state)
    if tau_m <= 0:
        x0[12:16] = cmd

    def deriv(x):
        vx, vy, vz, phi, theta, psi, p, q, r = x[3:12]
        u = [fi / kt for fi in x[12:16]]
        thrust = kt * (u[0] + u[1] + u[2] + u[3])
        tau_phi = kt * la * (u[0] + u[1] - u[2] - u[3])
        tau_theta = kt * la * (-u[0] + u[1] + u[2] - u[3])
        tau_psi = kq * (u[0] - u[1] + u[2] - u[3])
        sf, cf = math.sin(phi), math.cos(phi)
        st, ct = math.sin(theta), math.cos(theta)
        sp, cp = math.sin(psi), math.cos(psi)
        k = thrust / m
        ax = -k * (cp * st * cf + sp * sf) - drag / m * vx
        ay = -k * (sp * st * cf - cp * sf) - drag / m * vy
        az = g - k * (ct * cf) - drag / m * vz
        dphi = p + (q * sf + r * cf) * (st / ct)
        dtheta = q * cf - r * sf
        dpsi = (q * sf + r * cf) / ct
        dp = (tau_phi - (iz - iy) * q * r) / ix
        dq = (tau_theta - (ix - iz) * p * r) / iy
        dr = (tau_psi - (iy - ix) * p * q) / iz
        df = [(c - fi) / tau_m for c, fi in zip(cmd, x[12:16])] if tau_m > 0 else [0.0] * 4
        return [vx, vy, vz, ax, ay, az, dphi, dtheta, dpsi, dp, dq, dr, *df]

    def add(x, k, h):
        return [xi + h * ki for xi, ki in zip(x, k)]

    k1 = deriv(x0)
    k2 = deriv(add(x0, k1, 0.5 * dt))
    k3 = deriv(add(x0, k2, 0.5 * dt))
    k4 = deriv(add(x0, k3, dt))
    x = [xi + dt / 6.0 * (a + 2.0 * (b + c) + d) for xi, a, b, c, d in zip(x0, k1, k2, k3, k4)]
    for i in (6, 8):
        if abs(x[i]) > math.pi:
            x[i] = (x[i] + math.pi) % (2.0 * math.pi) - math.pi

    if x[2] < 0.0:
        return x, False
    up_n = sum(x[12:16]) * math.cos(x[6]) * math.cos(x[7])
    x[2] = 0.0
    x[5] = min(x[5], 0.0)
    rest = up_n <= m * g
    if rest:
        x[3:6] = [0.0, 0.0, 0.0]
        x[9:12] = [0.0, 0.0, 0.0]
        x[6:8] = [0.0, 0.0]
        if on_ground:
            x[0:2] = list(state[0:2])
            x[8] = state[8]
    return x, rest

# --------------------------------------------------------------------------- one vehicle, closed loop


class ReferenceVehicle:
    """One vehicle of the same model and tick order as `Fleet` (kernels.fleet_step), in plain scalar maths."""

    def __init__(self, params: QuadParams = QuadParams(), gains: ControlGains = ControlGains(),
                 spawn_ned: Sequence[float] = (0.0, 0.0, 0.0), physics_rate_hz: float = 500.0,
                 position_rate_hz: float = 100.0, attitude_rate_hz: float = 500.0) -> None:
        self.params, self.gains = params, gains
        self.dt_s = 1.0 / physics_rate_hz
        self.physics_rate_hz = float(physics_rate_hz)
        self._pos_div = decimation(physics_rate_hz, position_rate_hz, "position_rate_hz")
        self._att_div = decimation(physics_rate_hz, attitude_rate_hz, "attitude_rate_hz")
        self.spawn_ned = [float(v) for v in spawn_ned]
        self.state = [*self.spawn_ned] + [0.0] * (STATE_SIZE - 3)
        self.on_ground = self.spawn_ned[2] >= 0.0
        self.armed = False
        self.sp_pos_ned = [0.0, 0.0, 0.0]
        self.sp_vel_ned = [math.nan] * 3
        self.sp_acc_ned = [math.nan] * 3
        self.sp_yaw_rad = 0.0
        self.accel_ned = [0.0, 0.0, 0.0]
        self.max_tilt_deg = 0.0
        self.rotor_cmd_n = [0.0] * 4
        self.vel_int = [0.0, 0.0, 0.0]
        self.rate_int = [0.0, 0.0, 0.0]
        self.omega_prev = [0.0, 0.0, 0.0]
        self.thrust_sp_ned = [0.0, 0.0, -params.hover_thrust_n]
        self.thrust_sp_n = params.hover_thrust_n
        self.rate_sp = [0.0, 0.0, 0.0]
        self.q_sp = (1.0, 0.0, 0.0, 0.0)
        self.torque_sp = [0.0, 0.0, 0.0]
        self.saturated = (False, False, False)
        self.step_count = 0

    @classmethod
    def from_fleet(cls, fleet: "Fleet", i: int) -> "ReferenceVehicle":
        """A copy of vehicle i of `fleet` (state, setpoints, controller memory), to run beside it."""
        ref = cls(fleet.params, fleet.gains.vehicle(i), fleet.spawn_ned[i], fleet.physics_rate_hz,
                  fleet.position_rate_hz, fleet.attitude_rate_hz)
        c = fleet.ctrl
        ref.state = fleet.state[i].tolist()
        ref.on_ground = bool(fleet.on_ground[i])
        ref.armed = bool(fleet.armed[i])
        ref.sp_pos_ned, ref.sp_vel_ned = fleet.sp_pos_ned[i].tolist(), fleet.sp_vel_ned[i].tolist()
        ref.sp_acc_ned, ref.sp_yaw_rad = fleet.sp_acc_ned[i].tolist(), float(fleet.sp_yaw_rad[i])
        ref.accel_ned = fleet.accel_ned[i].tolist()
        ref.max_tilt_deg = float(fleet.max_tilt_deg[i])
        ref.rotor_cmd_n = fleet.rotor_cmd_n[i].tolist()
        ref.vel_int, ref.rate_int = c.vel_int_ned[i].tolist(), c.rate_int_body[i].tolist()
        ref.omega_prev = c.omega_prev_body_rad_s[i].tolist()
        ref.thrust_sp_ned, ref.rate_sp = c.thrust_sp_ned[i].tolist(), c.rate_sp_body_rad_s[i].tolist()
        ref.thrust_sp_n, ref.q_sp = float(c.thrust_sp_n[i]), tuple(c.q_sp[i].tolist())
        ref.torque_sp, ref.saturated = c.torque_sp_body_nm[i].tolist(), tuple(c.mixer_saturated[i].tolist())
        ref.step_count = fleet.step_count
        return ref

    def step(self, n_steps: int = 1) -> None:
        """Advance n physics steps, in the tick order of kernels.fleet_step."""
        p, g = self.params, self.gains
        for _ in range(n_steps):
            x = self.state
            integrate = self.armed and not self.on_ground
            if self.step_count % self._pos_div == 0:
                p_local = [x[k] - self.spawn_ned[k] for k in range(3)]
                self.thrust_sp_ned, self.vel_int = position_control(
                    p_local, x[3:6], self.accel_ned, self.sp_pos_ned, self.sp_vel_ned, self.sp_acc_ned,
                    self.vel_int, g, p, self._pos_div * self.dt_s, integrate)
                self.q_sp, self.thrust_sp_n = attitude_setpoint(self.thrust_sp_ned, self.sp_yaw_rad, x[8])
                if not self.armed:
                    self.vel_int, self.rate_int, self.omega_prev = [0.0] * 3, [0.0] * 3, x[9:12]
                    self.saturated = (False,) * 3
            if self.step_count % self._att_div == 0:
                q = quat_from_euler(*x[6:9])
                self.rate_sp = attitude_control(q, self.q_sp, g)
                torque, self.rate_int = rate_control(
                    x[9:12], self.rate_sp, self.rate_int, self.omega_prev, g, p, self._att_div * self.dt_s, integrate,
                    self.saturated, self.torque_sp)
                self.omega_prev, self.torque_sp = x[9:12], torque
                self.rotor_cmd_n, self.saturated = allocate(self.thrust_sp_n, torque, p)
                if not self.armed:
                    self.rotor_cmd_n = [0.0] * 4
                    self.vel_int, self.rate_int, self.saturated = [0.0] * 3, [0.0] * 3, (False,) * 3
            new, self.on_ground = physics_step(x, self.on_ground, self.rotor_cmd_n, p, self.dt_s)
            self.accel_ned = [(new[3 + k] - x[3 + k]) * self.physics_rate_hz for k in range(3)]
            tilt = math.degrees(math.acos(min(max(math.cos(new[6]) * math.cos(new[7]), -1.0), 1.0)))
            self.max_tilt_deg = max(self.max_tilt_deg, tilt)
            self.state = new
            self.step_count += 1
