"""Rigid-body quadrotor dynamics of paper eq. 5-8, vectorised over a fleet.

Frames (as PX4): world NED (x north, y east, z down), body FRD (forward, right, down), ZYX Euler
angles (roll phi, pitch theta, yaw psi) with R_ned_from_body = Rz(psi) Ry(theta) Rx(phi).

Fleet state: one float array of shape (N, 16), one row per vehicle (`STATE_SIZE` columns):

    [0:3]   p_ned              position, m
    [3:6]   v_ned              velocity, m/s
    [6:9]   euler_rad          (phi, theta, psi)
    [9:12]  omega_body_rad_s   body rates (p, q, r), FRD
    [12:16] rotor_thrust_n     thrust of rotors 1..4 (the motor-lag state), N

Equations, each implemented literally (functions below):

    eq. 5  [F_T, tau_phi, tau_theta, tau_psi] = M @ u,  u_i = omega_i^2,  f_i = K_T u_i
    eq. 6  a_ned = g e3 - (F_T / m) R e3  (- c_drag v / m)          NED form, see below
    eq. 7  I_x p' + (I_z - I_y) q r = tau_phi, and cyclic            body frame
    eq. 8  (phi', theta', psi') = W(phi, theta) (p, q, r)           ZYX Euler-rate kinematics
    motor  f_i' = (f_cmd_i - f_i) / T_m   (T_m = 0: f_i = f_cmd_i)

Mapping to the paper's frame. The paper writes eq. 6 with z up (world NWU, body FLU, its
"Z'' = -g + cos(theta) cos(phi) F_T / m"). Both frame pairs differ by a 180 deg turn about x:
X = x_N, Y = -y_E, Z = -z_D; phi' = phi, theta' = -theta, psi' = -psi; (p', q', r') = (p, -q, -r);
(tau_phi', tau_theta', tau_psi') = (tau_phi, -tau_theta, -tau_psi). Eq. 6 mapped this way is exactly
our NED form (tests/test_dynamics.py evaluates the paper's expressions literally and compares); eq. 7
and eq. 8 keep their form under the map (q r, p r, p q and the W entries pick up even numbers of sign
flips), so they are used as printed, in FRD.

Rotor layout implied by eq. 5 read in FRD. Rotor i at body (x_i, y_i) with thrust f_i along -z_b
gives roll torque -y_i f_i and pitch torque x_i f_i; the roll row (+,+,-,-) and pitch row (-,+,+,-)
then place (quad X, l_a off each axis):

    rotor 1  rear-left    (-l_a, -l_a)   spins CCW seen from above (reaction torque +tau_psi)
    rotor 2  front-left   (+l_a, -l_a)   CW                                        (-tau_psi)
    rotor 3  front-right  (+l_a, +l_a)   CCW                                       (+tau_psi)
    rotor 4  rear-right   (-l_a, +l_a)   CW                                        (-tau_psi)

(positive tau_psi is clockwise seen from above in FRD; a rotor's reaction torque opposes its spin.)
This is PX4's quad-X spin pattern with rotors renumbered: ours 1, 2, 3, 4 = PX4 motors 2, 3, 1, 4.
Read in the paper's FLU frame the same matrix would describe the front/back mirror image; the
numbering is a convention, the dynamics are the same.

Eq. 8 is singular at theta = +-90 deg (tan, 1/cos). The controller's tilt limit (MPC_TILTMAX_AIR,
< 90 deg) keeps flight far from it; free tumbling through it is outside this model.

Ground: the plane z_D = 0 of the world frame. A vehicle cannot sink below it; touching it with net
downward force (weight >= vertical thrust component) it rests: vertical and horizontal velocity zero
(a sticky, fully inelastic ground), body rates zero, roll and pitch levelled, `on_ground` true; a
vehicle that was already resting keeps its horizontal position and yaw exactly.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Sequence

import numpy as np

from .params import QuadParams

STATE_SIZE = 16
P, V, EUL, OMG, ROT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 16)
_GYRO_A, _GYRO_B = np.array([1, 0, 0]), np.array([2, 2, 1])  # (q r, p r, p q) of eq. 7


# --------------------------------------------------------------------------- eq. 5: distribution


def mix_matrix(params: QuadParams) -> np.ndarray:
    """Eq. 5 literally: [F_T, tau_phi, tau_theta, tau_psi] = M @ u with u_i = omega_i^2."""
    kt, kq, la = params.k_thrust_n_per_rad2_s2, params.k_torque_nm_per_rad2_s2, params.arm_moment_arm_m
    return np.array([
        [kt, kt, kt, kt],
        [kt * la, kt * la, -kt * la, -kt * la],
        [-kt * la, kt * la, kt * la, -kt * la],
        [kq, -kq, kq, -kq],
    ])


@lru_cache(maxsize=32)
def _thrust_matrices(params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, A^-1) with wrench = A @ f for rotor thrusts f = K_T u, i.e. A = M / K_T (same matrix)."""
    a = mix_matrix(params) / params.k_thrust_n_per_rad2_s2
    a_inv = np.linalg.inv(a)
    a.setflags(write=False)
    a_inv.setflags(write=False)
    return a, a_inv


def wrench_from_rotor_thrusts(rotor_thrust_n: np.ndarray, params: QuadParams) -> np.ndarray:
    """(N, 4) rotor thrusts -> (N, 4) [F_T N, tau_phi, tau_theta, tau_psi N m] (eq. 5)."""
    a, _ = _thrust_matrices(params)
    return rotor_thrust_n @ a.T


def rotor_thrusts_from_wrench(wrench: np.ndarray, params: QuadParams) -> np.ndarray:
    """Exact inverse of eq. 5, (N, 4) wrench -> (N, 4) rotor thrusts, no limits (see control.mix)."""
    _, a_inv = _thrust_matrices(params)
    return wrench @ a_inv.T


# --------------------------------------------------------------------------- rotations


def rotation_ned_from_body(euler_rad: np.ndarray) -> np.ndarray:
    """(N, 3) ZYX Euler -> (N, 3, 3) R = Rz(psi) Ry(theta) Rx(phi), body FRD -> world NED."""
    s, c = np.sin(euler_rad), np.cos(euler_rad)
    sf, st, sp = s[:, 0], s[:, 1], s[:, 2]
    cf, ct, cp = c[:, 0], c[:, 1], c[:, 2]
    r = np.empty(euler_rad.shape[:-1] + (3, 3))
    r[:, 0, 0] = cp * ct
    r[:, 0, 1] = cp * st * sf - sp * cf
    r[:, 0, 2] = cp * st * cf + sp * sf
    r[:, 1, 0] = sp * ct
    r[:, 1, 1] = sp * st * sf + cp * cf
    r[:, 1, 2] = sp * st * cf - cp * sf
    r[:, 2, 0] = -st
    r[:, 2, 1] = ct * sf
    r[:, 2, 2] = ct * cf
    return r


def euler_rate_matrix(euler_rad: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) W of eq. 8: euler_dot = W @ omega_body."""
    sf, cf = np.sin(euler_rad[:, 0]), np.cos(euler_rad[:, 0])
    tt, ct = np.tan(euler_rad[:, 1]), np.cos(euler_rad[:, 1])
    w = np.zeros(euler_rad.shape[:-1] + (3, 3))
    w[:, 0, 0] = 1.0
    w[:, 0, 1] = sf * tt
    w[:, 0, 2] = cf * tt
    w[:, 1, 1] = cf
    w[:, 1, 2] = -sf
    w[:, 2, 1] = sf / ct
    w[:, 2, 2] = cf / ct
    return w


def tilt_rad(euler_rad: np.ndarray) -> np.ndarray:
    """Angle between body z and world z: acos(cos(phi) cos(theta))."""
    return np.arccos(np.clip(np.cos(euler_rad[:, 0]) * np.cos(euler_rad[:, 1]), -1.0, 1.0))


# --------------------------------------------------------------------------- the mapping to the paper


def paper_vector_from_ned(v_ned: np.ndarray) -> np.ndarray:
    """World NED (or body FRD) vector -> the paper's z-up frame (NWU / FLU): (x, -y, -z)."""
    return v_ned * np.array([1.0, -1.0, -1.0])


def paper_euler_from_ned(euler_rad: np.ndarray) -> np.ndarray:
    """Our ZYX Euler angles -> the paper's: (phi, -theta, -psi)."""
    return euler_rad * np.array([1.0, -1.0, -1.0])


# --------------------------------------------------------------------------- eq. 6-8 and the derivative


def _trig(euler_rad: np.ndarray, trig):
    return (np.sin(euler_rad), np.cos(euler_rad)) if trig is None else trig


def translational_accel_ned(euler_rad: np.ndarray, thrust_n: np.ndarray, v_ned: np.ndarray,
                            params: QuadParams, trig=None) -> np.ndarray:
    """Eq. 6, NED form: a = g e3 - (F_T/m) R e3 - (c/m) v. Shapes (N,3), (N,), (N,3) -> (N,3).

    `trig` = (sin, cos) of euler_rad, if the caller already has them.
    """
    s, c = _trig(euler_rad, trig)
    sf, st, sp = s[:, 0], s[:, 1], s[:, 2]
    cf, ct, cp = c[:, 0], c[:, 1], c[:, 2]
    k = thrust_n / params.mass_kg
    a = np.empty_like(v_ned)
    a[:, 0] = -k * (cp * st * cf + sp * sf)
    a[:, 1] = -k * (sp * st * cf - cp * sf)
    a[:, 2] = params.gravity_m_s2 - k * (ct * cf)
    if params.linear_drag_n_s_per_m:
        a -= (params.linear_drag_n_s_per_m / params.mass_kg) * v_ned
    return a


def angular_accel_body(omega_body_rad_s: np.ndarray, torque_body_nm: np.ndarray,
                       params: QuadParams) -> np.ndarray:
    """Eq. 7 solved for (p', q', r'), cross-coupling included. (N,3), (N,3) -> (N,3)."""
    # Row by row: I_x p' = tau_phi - (I_z - I_y) q r;  I_y q' = tau_theta - (I_x - I_z) p r;
    #             I_z r' = tau_psi - (I_y - I_x) p q.   Done as (N, 3) blocks for speed.
    ix, iy, iz = params.inertia_xx_kg_m2, params.inertia_yy_kg_m2, params.inertia_zz_kg_m2
    w = omega_body_rad_s
    coupling = np.array([iz - iy, ix - iz, iy - ix]) * w[:, _GYRO_A] * w[:, _GYRO_B]
    return (torque_body_nm - coupling) / np.array([ix, iy, iz])


def euler_rates(euler_rad: np.ndarray, omega_body_rad_s: np.ndarray, trig=None) -> np.ndarray:
    """Eq. 8: (phi', theta', psi') from body rates. (N,3), (N,3) -> (N,3)."""
    s, c = _trig(euler_rad, trig)
    sf, cf, st, ct = s[:, 0], c[:, 0], s[:, 1], c[:, 1]
    p, q, r = omega_body_rad_s[:, 0], omega_body_rad_s[:, 1], omega_body_rad_s[:, 2]
    out = np.empty_like(omega_body_rad_s)
    qs_rc = q * sf + r * cf
    out[:, 0] = p + qs_rc * (st / ct)
    out[:, 1] = q * cf - r * sf
    out[:, 2] = qs_rc / ct
    return out


def clip_rotor_cmd(rotor_cmd_n: np.ndarray, params: QuadParams) -> np.ndarray:
    """Rotors cannot push below 0 or beyond K_T omega_max^2."""
    return np.clip(rotor_cmd_n, 0.0, params.max_rotor_thrust_n)


def state_derivative(x: np.ndarray, rotor_cmd_n: np.ndarray, params: QuadParams) -> np.ndarray:
    """d/dt of the (N, 16) fleet state under (already clipped) rotor thrust commands (N, 4)."""
    f = x[:, ROT]
    wrench = wrench_from_rotor_thrusts(f, params)
    dx = np.empty_like(x)
    dx[:, P] = x[:, V]
    trig = np.sin(x[:, EUL]), np.cos(x[:, EUL])
    dx[:, V] = translational_accel_ned(x[:, EUL], wrench[:, 0], x[:, V], params, trig)
    dx[:, EUL] = euler_rates(x[:, EUL], x[:, OMG], trig)
    dx[:, OMG] = angular_accel_body(x[:, OMG], wrench[:, 1:], params)
    if params.motor_time_constant_s > 0:
        dx[:, ROT] = (rotor_cmd_n - f) / params.motor_time_constant_s
    else:
        dx[:, ROT] = 0.0
    return dx


def rk4_step(x: np.ndarray, rotor_cmd_n: np.ndarray, params: QuadParams, dt: float) -> np.ndarray:
    """One classical RK4 step of the free-flight dynamics (no ground), the command held over dt."""
    cmd = clip_rotor_cmd(rotor_cmd_n, params)
    if params.motor_time_constant_s <= 0:
        x = x.copy()
        x[:, ROT] = cmd  # no lag: thrust is the command for the whole step
    k1 = state_derivative(x, cmd, params)
    k2 = state_derivative(x + (0.5 * dt) * k1, cmd, params)
    k3 = state_derivative(x + (0.5 * dt) * k2, cmd, params)
    k4 = state_derivative(x + dt * k3, cmd, params)
    x_new = x + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    _wrap_angles(x_new)
    return x_new


def _wrap_angles(x: np.ndarray) -> None:
    """Keep roll and yaw in [-pi, pi); only values outside are touched, so in-range angles stay exact."""
    for col in (6, 8):
        a = x[:, col]
        out = np.abs(a) > math.pi
        if out.any():
            a[out] = np.mod(a[out] + math.pi, 2.0 * math.pi) - math.pi


def ground_contact(x_new: np.ndarray, x_old: np.ndarray, on_ground_old: np.ndarray,
                   params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """Apply the ground plane z_D = 0 to a step's result (modifies x_new); returns (x, on_ground)."""
    touching = x_new[:, 2] >= 0.0
    if not touching.any():
        return x_new, np.zeros(len(x_new), dtype=bool)
    thrust_n = x_new[:, ROT].sum(axis=1)
    up_n = thrust_n * np.cos(x_new[:, 6]) * np.cos(x_new[:, 7])
    rest = touching & (up_n <= params.mass_kg * params.gravity_m_s2)
    x_new[touching, 2] = 0.0
    x_new[touching, 5] = np.minimum(x_new[touching, 5], 0.0)  # no velocity into the ground
    if rest.any():
        x_new[rest, 3:6] = 0.0
        x_new[rest, 9:12] = 0.0
        x_new[rest, 6:8] = 0.0
        still = rest & on_ground_old
        x_new[still, 0:2] = x_old[still, 0:2]
        x_new[still, 8] = x_old[still, 8]
    return x_new, rest


def physics_step(x: np.ndarray, on_ground: np.ndarray, rotor_cmd_n: np.ndarray, params: QuadParams,
                 dt: float) -> tuple[np.ndarray, np.ndarray]:
    """RK4 step then ground contact: (N,16), (N,) bool, (N,4) -> new (state, on_ground)."""
    return ground_contact(rk4_step(x, rotor_cmd_n, params, dt), x, on_ground, params)


def pack_state(p_ned, v_ned, euler_rad, omega_body_rad_s, rotor_thrust_n) -> np.ndarray:
    """Build an (N, 16) state from its parts (each (N, 3) or (N, 4))."""
    return np.hstack([np.asarray(a, dtype=float).reshape(-1, k) for a, k in
                      ((p_ned, 3), (v_ned, 3), (euler_rad, 3), (omega_body_rad_s, 3), (rotor_thrust_n, 4))])


# --------------------------------------------------------------------------- scalar reference


def reference_step_single(state: Sequence[float], on_ground: bool, rotor_cmd_n: Sequence[float],
                          params: QuadParams, dt: float) -> tuple[list[float], bool]:
    """The same model for one vehicle with plain scalar maths: tests and the benchmark baseline.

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
