"""Rigid-body quadrotor dynamics of paper eq. 5-8: the model, the state layout and eq. 5.

Frames (as PX4): world NED (x north, y east, z down), body FRD (forward, right, down), ZYX Euler
angles (roll phi, pitch theta, yaw psi) with R_ned_from_body = Rz(psi) Ry(theta) Rx(phi).

Fleet state: one float array of shape (N, 16), one row per vehicle (`STATE_SIZE` columns):

    [0:3]   p_ned              position, m
    [3:6]   v_ned              velocity, m/s
    [6:9]   euler_rad          (phi, theta, psi)
    [9:12]  omega_body_rad_s   body rates (p, q, r), FRD
    [12:16] rotor_thrust_n     thrust of rotors 1..4 (the motor-lag state), N

Equations (integrated by RK4, in vehicle_sim.kernels for the fleet and in vehicle_sim.reference
for the tests' oracle):

    eq. 5  [F_T, tau_phi, tau_theta, tau_psi] = M @ u,  u_i = omega_i^2,  f_i = K_T u_i
    eq. 6  a_ned = g e3 - (F_T / m) R e3  (- c_drag v / m)          NED form, see below
    eq. 7  I_x p' + (I_z - I_y) q r = tau_phi, and cyclic            body frame
    eq. 8  (phi', theta', psi') = W(phi, theta) (p, q, r)           ZYX Euler-rate kinematics
    motor  f_i' = (f_cmd_i - f_i) / T_m   (T_m = 0: f_i = f_cmd_i)

Mapping to the paper's frame. The paper writes eq. 6 with z up (world NWU, body FLU, its
"Z'' = -g + cos(theta) cos(phi) F_T / m"). Both frame pairs differ by a 180 deg turn about x:
X = x_N, Y = -y_E, Z = -z_D; phi' = phi, theta' = -theta, psi' = -psi; (p', q', r') = (p, -q, -r);
(tau_phi', tau_theta', tau_psi') = (tau_phi, -tau_theta, -tau_psi). Eq. 6 mapped this way is exactly
our NED form (tests/vehicle_sim/test_dynamics.py evaluates the paper's expressions literally and compares); eq. 7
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

from functools import lru_cache

import numpy as np

from .params import QuadParams

STATE_SIZE = 16
P, V, EUL, OMG, ROT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 16)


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
def thrust_matrices(params: QuadParams) -> tuple[np.ndarray, np.ndarray]:
    """(A, A^-1) with wrench = A @ f for rotor thrusts f = K_T u, i.e. A = M / K_T (same matrix).
    Read-only (cached per airframe)."""
    a = mix_matrix(params) / params.k_thrust_n_per_rad2_s2
    a_inv = np.linalg.inv(a)
    a.setflags(write=False)
    a_inv.setflags(write=False)
    return a, a_inv
