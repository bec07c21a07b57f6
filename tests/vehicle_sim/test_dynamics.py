"""Rigid-body dynamics (paper eq. 5-8), RK4, ground contact and the mixer, on the compiled engine's
kernels (vehicle_sim.kernels; tests/vehicle_sim/test_engine.py holds them to the scalar reference)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_sim import dynamics, kernels
from vehicle_sim.dynamics import EUL, OMG, ROT, V
from vehicle_sim.params import QuadParams

PARAMS = QuadParams()
DT = 1.0 / 500.0
FLIP = np.array([1.0, -1.0, -1.0])  # NED/FRD <-> the paper's NWU/FLU: a 180 deg turn about x


def physics_step(x: np.ndarray, on_ground: np.ndarray, rotor_cmd_n: np.ndarray, params: QuadParams = PARAMS,
                 dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """The engine's physics step for each row of an (N, 16) state: kernels.rk4_1, then
    kernels.ground_contact_1. Returns new (state, on_ground)."""
    prm = kernels.pack_params(params)
    x_new, ground_new, work = np.empty_like(x), np.empty(len(x), dtype=bool), np.empty((6, 16))
    for i in range(len(x)):
        kernels.rk4_1(x[i].copy(), np.ascontiguousarray(rotor_cmd_n[i], dtype=float), prm, dt, x_new[i], work)
        ground_new[i] = kernels.ground_contact_1(x_new[i], x[i], bool(on_ground[i]), prm)
    return x_new, ground_new


def state_derivative(x: np.ndarray, params: QuadParams = PARAMS) -> np.ndarray:
    """kernels.derivative_1 for each row of an (N, 16) state (rotor commands = the rotors' thrusts)."""
    prm = kernels.pack_params(params)
    out = np.empty_like(x)
    for i in range(len(x)):
        kernels.derivative_1(x[i], np.ascontiguousarray(x[i, ROT]), prm, out[i])
    return out


def wrench(rotor_thrust_n: np.ndarray) -> np.ndarray:
    """(N, 4) rotor thrusts -> (N, 4) [F_T, tau_phi, tau_theta, tau_psi] (eq. 5)."""
    return rotor_thrust_n @ dynamics.thrust_matrices(PARAMS)[0].T


def mix(thrust_n: float, torque_body_nm) -> np.ndarray:
    """The engine's mixer (kernels.allocate_1): rotor thrusts (1, 4)."""
    return np.array([kernels.allocate_1(float(thrust_n), tuple(float(t) for t in torque_body_nm),
                                        kernels.pack_params(PARAMS))[0]])


def rotation_ned_from_body(phi: float, theta: float, psi: float) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi), body FRD -> world NED."""
    rx = np.array([[1, 0, 0], [0, math.cos(phi), -math.sin(phi)], [0, math.sin(phi), math.cos(phi)]])
    ry = np.array([[math.cos(theta), 0, math.sin(theta)], [0, 1, 0], [-math.sin(theta), 0, math.cos(theta)]])
    rz = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    return rz @ ry @ rx


def hover_state(n: int, params: QuadParams = PARAMS, z: float = -10.0) -> np.ndarray:
    x = np.zeros((n, dynamics.STATE_SIZE))
    x[:, 2] = z
    x[:, ROT] = params.hover_thrust_n / 4.0
    return x


def paper_eq5(params: QuadParams) -> np.ndarray:
    """Eq. 5 typed in from the paper."""
    kt, ktau, la = params.k_thrust_n_per_rad2_s2, params.k_torque_nm_per_rad2_s2, params.arm_moment_arm_m
    return np.array([[kt, kt, kt, kt],
                     [kt * la, kt * la, -kt * la, -kt * la],
                     [-kt * la, kt * la, kt * la, -kt * la],
                     [ktau, -ktau, ktau, -ktau]])


# --------------------------------------------------------------------------- free flight


def test_hover_at_mg_stays_put_for_10_s():
    x = hover_state(1)
    x[0, 8] = 0.7  # any yaw
    x0 = x.copy()
    on_ground = np.zeros(1, dtype=bool)
    cmd = np.full((1, 4), PARAMS.hover_thrust_n / 4.0)
    for _ in range(5000):
        x, on_ground = physics_step(x, on_ground, cmd)
    assert np.abs(x - x0).max() <= 1e-9
    assert not on_ground[0]


def test_free_fall_is_the_exact_parabola():
    # RK4 integrates a constant acceleration exactly: z(t) = z0 + g t^2 / 2, x(t) = x0 + vx t.
    x = np.zeros((1, dynamics.STATE_SIZE))
    x[0, 0], x[0, 2], x[0, 3] = 1.0, -1000.0, 2.0
    on_ground = np.zeros(1, dtype=bool)
    zero = np.zeros((1, 4))
    worst = 0.0
    for k in range(1, 5001):
        x, on_ground = physics_step(x, on_ground, zero)
        t = k * DT
        worst = max(worst, abs(x[0, 2] - (-1000.0 + 0.5 * PARAMS.gravity_m_s2 * t * t)),
                    abs(x[0, 0] - (1.0 + 2.0 * t)), abs(x[0, 5] - PARAMS.gravity_m_s2 * t))
    assert worst <= 1e-9
    assert x[0, 2] == pytest.approx(-1000.0 + 0.5 * PARAMS.gravity_m_s2 * 100.0, abs=1e-9)


def test_torque_gives_the_eq7_angular_acceleration_with_cross_coupling():
    rng = np.random.default_rng(1)
    n = 50
    x = hover_state(n)
    x[:, EUL] = rng.uniform(-0.6, 0.6, (n, 3))
    x[:, OMG] = rng.uniform(-5.0, 5.0, (n, 3))
    x[:, ROT] = rng.uniform(0.5, 6.5, (n, 4))
    omega_dot = state_derivative(x)[:, OMG]

    ix, iy, iz = PARAMS.inertia_xx_kg_m2, PARAMS.inertia_yy_kg_m2, PARAMS.inertia_zz_kg_m2
    m5 = paper_eq5(PARAMS)
    for i in range(n):
        _, tau_phi, tau_theta, tau_psi = m5 @ (x[i, ROT] / PARAMS.k_thrust_n_per_rad2_s2)
        p, q, r = x[i, OMG]
        expected = [(tau_phi - (iz - iy) * q * r) / ix,  # eq. 7, solved for p', q', r'
                    (tau_theta - (ix - iz) * p * r) / iy,
                    (tau_psi - (iy - ix) * p * q) / iz]
        np.testing.assert_allclose(omega_dot[i], expected, rtol=0, atol=1e-10)
    # The cross-coupling term matters at these rates: leaving it out could not pass.
    coupling = np.abs((iz - iy) * x[:, 10] * x[:, 11] / ix)
    assert coupling.max() > 10.0


def test_euler_rates_follow_eq8():
    rng = np.random.default_rng(2)
    n = 200
    euler = np.column_stack([rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.3, 1.3, n),
                             rng.uniform(-math.pi, math.pi, n)])
    omega = rng.uniform(-4.0, 4.0, (n, 3))
    x = hover_state(n)
    x[:, EUL], x[:, OMG] = euler, omega
    got = state_derivative(x)[:, EUL]
    for i in range(n):
        phi, theta, _ = euler[i]
        w = np.array([[1, math.sin(phi) * math.tan(theta), math.cos(phi) * math.tan(theta)],
                      [0, math.cos(phi), -math.sin(phi)],
                      [0, math.sin(phi) / math.cos(theta), math.cos(phi) / math.cos(theta)]])
        np.testing.assert_allclose(got[i], w @ omega[i], rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- eq. 5 and the mixer


def test_mix_matrix_is_eq5_and_implies_the_documented_rotor_layout():
    np.testing.assert_array_equal(dynamics.mix_matrix(PARAMS), paper_eq5(PARAMS))
    # Rotors 1..4 at rear-left, front-left, front-right, rear-right (FRD), thrust along -z_b:
    # torque r x f must equal eq. 5's roll and pitch rows; CCW (seen from above) rotors 1 and 3
    # react with +tau_psi (clockwise about z_down).
    la = PARAMS.arm_moment_arm_m
    positions = np.array([[-la, -la, 0.0], [la, -la, 0.0], [la, la, 0.0], [-la, la, 0.0]])
    spin_reaction_sign = np.array([1.0, -1.0, 1.0, -1.0])
    f = np.array([1.0, 2.0, 3.0, 4.5])
    torque = sum(np.cross(positions[i], [0.0, 0.0, -f[i]]) for i in range(4))
    torque[2] = PARAMS.moment_constant_m * (spin_reaction_sign @ f)
    np.testing.assert_allclose(wrench(f[None, :])[0], [f.sum(), *torque], rtol=0, atol=1e-12)


def test_mixer_and_eq5_invert_each_other():
    rng = np.random.default_rng(3)
    n = 500
    f_max = PARAMS.max_rotor_thrust_n
    rotor_thrust = rng.uniform(0.05 * f_max, 0.95 * f_max, (n, 4))
    wrench_paper = (rotor_thrust / PARAMS.k_thrust_n_per_rad2_s2) @ paper_eq5(PARAMS).T  # eq. 5 literally
    mixed = np.vstack([mix(w[0], w[1:]) for w in wrench_paper])
    np.testing.assert_allclose(mixed, rotor_thrust, rtol=0, atol=1e-12)
    np.testing.assert_allclose(wrench(mixed), wrench_paper, rtol=0, atol=1e-12)


def test_mixer_sacrifices_yaw_then_collective_to_keep_roll_pitch():
    f_max = PARAMS.max_rotor_thrust_n
    hover = PARAMS.hover_thrust_n
    # An impossible yaw demand: roll, pitch and thrust delivered exactly, yaw reduced, rotors in range.
    out = mix(hover, [0.2, -0.1, 5.0])
    assert out.min() >= 0.0 and out.max() <= f_max
    w = wrench(out)[0]
    np.testing.assert_allclose(w[:3], [hover, 0.2, -0.1], atol=1e-12)
    assert 0.0 < w[3] < 5.0
    # Near full thrust a large roll demand: roll kept, the collective gives way, yaw dropped.
    out = mix(0.97 * 4 * f_max, [1.0, 0.0, 0.3])
    w = wrench(out)[0]
    assert out.max() == pytest.approx(f_max, abs=1e-12)
    assert w[1] == pytest.approx(1.0, abs=1e-12) and w[2] == pytest.approx(0.0, abs=1e-12)
    assert w[0] < 0.97 * 4 * f_max - 1.0
    # Roll and pitch beyond the rotors' reach: scaled down together, direction kept.
    out = mix(hover, [4.0, 2.0, 0.0])
    w = wrench(out)[0]
    assert out.min() >= 0.0 and out.max() <= f_max
    assert w[1] / w[2] == pytest.approx(2.0, rel=1e-12) and w[1] < 4.0


# --------------------------------------------------------------------------- the paper's frame


def test_paper_eq6_in_its_frame_equals_ours_mapped():
    rng = np.random.default_rng(4)
    n = 300
    euler = np.column_stack([rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-3.1, 3.1, n)])
    thrust = rng.uniform(0.0, 28.0, n)
    x = hover_state(n)
    x[:, EUL] = euler
    x[:, ROT] = thrust[:, None] / 4.0  # equal rotors: the collective only, no torque
    ours_in_paper_frame = state_derivative(x)[:, V] * FLIP
    m, g = PARAMS.mass_kg, PARAMS.gravity_m_s2
    for i in range(n):
        phi, theta, psi = euler[i] * FLIP
        f = thrust[i]
        x_dd = (math.sin(psi) * math.sin(phi) + math.cos(psi) * math.cos(phi) * math.sin(theta)) * f / m
        y_dd = (math.cos(phi) * math.sin(psi) * math.sin(theta) - math.cos(psi) * math.sin(phi)) * f / m
        z_dd = -g + (math.cos(theta) * math.cos(phi)) * f / m
        np.testing.assert_allclose(ours_in_paper_frame[i], [x_dd, y_dd, z_dd], rtol=0, atol=1e-12)


def test_eq7_and_eq8_keep_their_form_under_the_frame_map():
    # With (p', q', r') = (p, -q, -r) and the paper's angles, eq. 8 in the paper's frame gives the
    # mapped Euler rates, and eq. 7 the mapped angular accelerations: the equations are used as printed.
    rng = np.random.default_rng(5)
    n = 100
    x = hover_state(n)
    x[:, EUL] = rng.uniform(-1.0, 1.0, (n, 3))
    x[:, OMG] = rng.uniform(-3.0, 3.0, (n, 3))
    x[:, ROT] = rng.uniform(1.0, 6.0, (n, 4))
    d = state_derivative(x)
    # The same vehicle described in the paper's frame: angles, rates and torques mapped, thrust kept.
    paper = x.copy()
    paper[:, EUL], paper[:, OMG] = x[:, EUL] * FLIP, x[:, OMG] * FLIP
    w = wrench(x[:, ROT])
    w[:, 1:] *= FLIP
    paper[:, ROT] = w @ dynamics.thrust_matrices(PARAMS)[1].T
    d_paper = state_derivative(paper)
    np.testing.assert_allclose(d_paper[:, EUL], d[:, EUL] * FLIP, atol=1e-12)
    np.testing.assert_allclose(d_paper[:, OMG], d[:, OMG] * FLIP, atol=1e-12)
    # The rotation matrices are related by the same 180 deg turn about x: R' = T R T.
    t = np.diag(FLIP)
    for e, e_paper in zip(x[:, EUL], paper[:, EUL]):
        np.testing.assert_allclose(rotation_ned_from_body(*e_paper), t @ rotation_ned_from_body(*e) @ t, atol=1e-12)


# --------------------------------------------------------------------------- ground


def test_resting_vehicle_with_zero_thrust_stays_on_the_ground():
    x = np.zeros((2, dynamics.STATE_SIZE))
    x[:, 0], x[:, 1], x[:, 8] = [3.0, -4.0], [1.0, 2.0], [0.4, -2.0]
    on_ground = np.ones(2, dtype=bool)
    x0 = x.copy()
    cmd = np.array([[0.0] * 4, [2.0, 2.5, 2.0, 1.5]])  # the second pushes, but less than its weight
    for _ in range(1000):
        x, on_ground = physics_step(x, on_ground, cmd)
        assert on_ground.all()
    np.testing.assert_array_equal(x[:, :12], x0[:, :12])


def test_vehicle_cannot_sink_into_the_ground():
    x = np.zeros((1, dynamics.STATE_SIZE))
    x[0, 5] = 8.0  # moving down at 8 m/s, at the ground
    x, on_ground = physics_step(x, np.zeros(1, dtype=bool), np.zeros((1, 4)))
    assert x[0, 2] == 0.0 and x[0, 5] == 0.0 and on_ground[0]


def test_dropped_vehicle_lands_and_reports_on_ground():
    x = np.zeros((1, dynamics.STATE_SIZE))
    x[0, 2], x[0, 3] = -2.0, 1.0
    x[0, EUL] = [0.2, -0.1, 1.0]
    x[0, OMG] = [0.5, 0.3, -0.2]
    on_ground = np.zeros(1, dtype=bool)
    z, grounded = [], []
    for _ in range(500):
        x, on_ground = physics_step(x, on_ground, np.zeros((1, 4)))
        z.append(x[0, 2])
        grounded.append(on_ground[0])
    touchdown = grounded.index(True) * DT
    assert touchdown == pytest.approx(math.sqrt(2 * 2.0 / PARAMS.gravity_m_s2), abs=2 * DT)
    assert max(z) == 0.0 and all(grounded[grounded.index(True):])
    assert on_ground[0] and x[0, 2] == 0.0
    np.testing.assert_array_equal(x[0, V], 0.0)
    np.testing.assert_array_equal(x[0, OMG], 0.0)
    np.testing.assert_array_equal(x[0, 6:8], 0.0)


def test_thrust_above_weight_lifts_off():
    x = np.zeros((1, dynamics.STATE_SIZE))
    x[0, ROT] = 1.1 * PARAMS.hover_thrust_n / 4.0
    on_ground = np.ones(1, dtype=bool)
    for _ in range(250):
        x, on_ground = physics_step(x, on_ground, x[:, ROT])
    assert not on_ground[0] and x[0, 2] < -0.05
