"""Cascaded controller and fleet, on the compiled engine: step responses, hover, limits, setpoint
semantics, per-vehicle gains, arming, and the fleet against the plain per-vehicle reference."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vehicle_sim import kernels
from vehicle_sim.control import GainArrays
from vehicle_sim.fleet import Fleet
from vehicle_sim.params import ControlGains, QuadParams

PARAMS = QuadParams()
GAINS = ControlGains()
PRM, GAIN_COLS, GAIN_ROW = kernels.pack_params(PARAMS), kernels.gain_columns(), GainArrays(1).matrix[0]


def hovering_fleet(n: int, gains=GAINS, altitude_m: float = 10.0) -> Fleet:
    """n armed vehicles in exact hover at their spawn point, altitude_m above the ground."""
    fleet = Fleet(n, gains=gains, spawn_ned=np.tile([0.0, 0.0, -altitude_m], (n, 1)))
    fleet.set_hover(slice(None))
    fleet.armed[:] = True
    return fleet


def record(fleet: Fleet, seconds: float) -> np.ndarray:
    """Local positions after every physics step, shape (steps, N, 3)."""
    out = np.empty((int(round(seconds * fleet.physics_rate_hz)), fleet.n, 3))
    for k in range(len(out)):
        fleet.step()
        out[k] = fleet.p_local_ned
    return out


def settling_time_s(t: np.ndarray, y: np.ndarray, target: float, band: float) -> float:
    """Time after which y stays within `band` of target (inf if it never does)."""
    outside = np.flatnonzero(np.abs(y - target) > band)
    if len(outside) == 0:
        return 0.0
    return math.inf if outside[-1] + 1 >= len(t) else float(t[outside[-1] + 1])


# --------------------------------------------------------------------------- step responses

STEPS_NED = np.array([[2.0, 0.0, 0.0],    # north
                      [0.0, -2.0, 0.0],   # west
                      [0.0, 0.0, -2.0],   # climb
                      [0.0, 0.0, 2.0]])   # descend


@pytest.fixture(scope="module")
def step_responses():
    fleet = hovering_fleet(len(STEPS_NED))
    fleet.sp_pos_ned[:] = STEPS_NED
    traj = record(fleet, 4.0)
    return np.arange(1, len(traj) + 1) / fleet.physics_rate_hz, traj


@pytest.mark.parametrize("i", range(len(STEPS_NED)), ids=["north", "west", "climb", "descend"])
def test_2m_step_settles_within_3s_with_under_10pct_overshoot(step_responses, i):
    t, traj = step_responses
    axis = int(np.flatnonzero(STEPS_NED[i])[0])
    step = STEPS_NED[i, axis]
    progress = traj[:, i, axis] / step  # 0 -> 1 along the step
    overshoot = max(0.0, progress.max() - 1.0)
    ts = settling_time_s(t, progress, 1.0, 0.05)
    assert ts <= 3.0, f"settling time {ts:.2f} s"
    assert overshoot < 0.10, f"overshoot {overshoot:.1%}"
    assert progress[int(0.5 * len(t) / 4)] > 0.1  # it does move within 0.5 s
    others = [k for k in range(3) if k != axis]
    assert np.abs(traj[:, i, others]).max() < 0.1  # and stays on its axis


def test_hover_at_the_setpoint_is_exact():
    fleet = hovering_fleet(1)
    fleet.sp_pos_ned[:] = 0.0
    fleet.step(2500)
    assert np.abs(fleet.p_local_ned).max() <= 1e-9
    assert np.abs(fleet.v_ned).max() <= 1e-9
    np.testing.assert_array_equal(fleet.ctrl.vel_int_ned, 0.0)
    np.testing.assert_allclose(fleet.rotor_thrust_n, PARAMS.hover_thrust_n / 4, rtol=1e-12)


def test_steady_state_has_zero_error_without_integrators():
    # With every integrator off only the hover feed-forward m g holds altitude: any error in it
    # would leave a steady offset of (error / m) / (MPC_Z_P * MPC_Z_VEL_P_ACC).
    no_i = replace(GAINS, xy_vel_i_per_s2=0.0, z_vel_i_per_s2=0.0, roll_rate_i_per_s2=0.0,
                   pitch_rate_i_per_s2=0.0, yaw_rate_i_per_s2=0.0)
    fleet = hovering_fleet(1, no_i)
    fleet.sp_pos_ned[:] = [1.0, -1.0, -1.0]
    fleet.step(4000)
    assert np.abs(fleet.p_local_ned - [1.0, -1.0, -1.0]).max() < 1e-6


# --------------------------------------------------------------------------- limits


def test_tilt_limit_holds_on_a_20m_step():
    gains = [GAINS,
             replace(GAINS, acc_hor_max_m_s2=50.0),  # the tilt limit, not the acceleration limit, binds
             replace(GAINS, acc_hor_max_m_s2=50.0, tilt_max_air_deg=25.0)]
    fleet = hovering_fleet(3, gains)
    fleet.sp_pos_ned[:] = [20.0, 0.0, 0.0]
    traj = record(fleet, 3.0)
    limits = np.array([g.tilt_max_air_deg for g in gains])
    assert (fleet.max_tilt_deg <= limits + 0.5).all(), fleet.max_tilt_deg
    assert (fleet.max_tilt_deg[1:] >= limits[1:] - 1.0).all(), "the tilt limit was never reached"
    assert np.abs(traj[:, :, 2]).max() < 0.2  # vertical thrust kept first: altitude held
    assert (traj[-1, :, 0] > 10.0).all()


def test_speed_limit_holds():
    fleet = hovering_fleet(1, replace(GAINS, xy_vel_max_m_s=3.0))
    fleet.sp_pos_ned[:] = [30.0, 0.0, 0.0]
    top_speed = 0.0
    for _ in range(2000):
        fleet.step()
        top_speed = max(top_speed, float(np.hypot(*fleet.v_ned[0, :2])))
    assert 2.9 < top_speed <= 3.05


# --------------------------------------------------------------------------- setpoint semantics


def test_nan_position_means_velocity_control():
    fleet = hovering_fleet(2)
    fleet.sp_pos_ned[0] = [np.nan, np.nan, 0.0]      # fly north-west at 2, -1 m/s, hold altitude
    fleet.sp_vel_ned[0] = [2.0, -1.0, np.nan]
    fleet.sp_pos_ned[1] = [0.0, 0.0, np.nan]         # climb at 1 m/s, hold x, y
    fleet.sp_vel_ned[1] = [np.nan, np.nan, -1.0]
    fleet.step(1500)  # 3 s; the velocity PI's slow tail is a few cm/s by then
    np.testing.assert_allclose(fleet.v_ned[0], [2.0, -1.0, 0.0], atol=0.05)
    assert abs(fleet.p_local_ned[0, 2]) < 0.05
    np.testing.assert_allclose(fleet.v_ned[1], [0.0, 0.0, -1.0], atol=0.05)
    assert np.abs(fleet.p_local_ned[1, :2]).max() < 0.01


def test_nan_position_and_velocity_holds_zero_velocity():
    fleet = hovering_fleet(1)
    fleet.v_ned[0] = [3.0, 0.0, 0.0]  # moving when the setpoint says "no position, no velocity" on x
    fleet.sp_pos_ned[0] = [np.nan, 0.0, 0.0]
    fleet.step(1500)
    assert abs(fleet.v_ned[0, 0]) < 0.05
    assert 0.3 < fleet.p_local_ned[0, 0] < 3.0  # it braked where it was, it did not return to x = 0


def test_acceleration_feed_forward_enters_the_thrust_exactly():
    zero, nan = (0.0, 0.0, 0.0), (math.nan,) * 3
    thrust = [kernels.position_control_1(zero, zero, zero, zero, nan, sp_acc, zero, GAIN_ROW, GAIN_COLS, PRM,
                                         0.01, True)[0] for sp_acc in [(0.5, -0.25, 0.75), nan]]
    m, g = PARAMS.mass_kg, PARAMS.gravity_m_s2
    np.testing.assert_allclose(thrust[0], [0.5 * m, -0.25 * m, (0.75 - g) * m], rtol=1e-14)
    np.testing.assert_allclose(thrust[1], [0.0, 0.0, -m * g], rtol=1e-14)


def test_circle_with_velocity_feed_forward_tracks_within_0_1m():
    # The paper's reference r(t) = [3 sin 0.1t, 3 cos 0.1t] at 5 m. Vehicle 1 gets the same
    # positions without the velocity feed-forward: it must lag by more than the bound (the test's
    # control case), vehicle 0 with it must not.
    fleet = Fleet(2, spawn_ned=np.zeros((2, 3)))
    fleet.set_hover(slice(None), [0.0, 3.0, -5.0])
    fleet.v_ned[:] = [0.3, 0.0, 0.0]
    fleet.armed[:] = True
    err = []
    for _ in range(int(15.0 * fleet.physics_rate_hz) // 5):
        t = fleet.time_s
        fleet.sp_pos_ned[:] = [3 * math.sin(0.1 * t), 3 * math.cos(0.1 * t), -5.0]
        fleet.sp_vel_ned[0] = [0.3 * math.cos(0.1 * t), -0.3 * math.sin(0.1 * t), 0.0]
        fleet.step(5)
        if fleet.time_s >= 5.0:
            t = fleet.time_s
            err.append(np.linalg.norm(fleet.p_local_ned - [3 * math.sin(0.1 * t), 3 * math.cos(0.1 * t), -5.0],
                                      axis=1))
    err = np.array(err)
    assert err[:, 0].max() < 0.1
    assert err[:, 1].min() > 0.1


def test_yaw_setpoint_is_reached_and_nan_yaw_holds_yaw():
    fleet = hovering_fleet(2)
    fleet.euler_rad[:, 2] = 0.5
    fleet.sp_yaw_rad[:] = [2.0, np.nan]
    fleet.step(2000)
    assert fleet.euler_rad[0, 2] == pytest.approx(2.0, abs=0.01)
    assert fleet.euler_rad[1, 2] == pytest.approx(0.5, abs=1e-9)


# --------------------------------------------------------------------------- inner loop


def test_rate_control_cancels_the_gyroscopic_coupling_of_eq7():
    rng = np.random.default_rng(11)
    ix, iy, iz = PARAMS.inertia_xx_kg_m2, PARAMS.inertia_yy_kg_m2, PARAMS.inertia_zz_kg_m2
    largest = 0.0
    for omega in rng.uniform(-4.0, 4.0, (20, 3)).tolist():
        torque, _ = kernels.rate_control_1(tuple(omega), tuple(omega), (0.0,) * 3, tuple(omega), GAIN_ROW,
                                           GAIN_COLS, PRM, 0.002, True, (False,) * 3, (0.0,) * 3)
        # On target (no error, no integrator, no angular acceleration) the torque must keep omega
        # constant under eq. 7, whose cross-coupling terms are large at these rates.
        p, q, r = omega
        np.testing.assert_allclose([(torque[0] - (iz - iy) * q * r) / ix, (torque[1] - (ix - iz) * p * r) / iy,
                                    (torque[2] - (iy - ix) * p * q) / iz], 0.0, atol=1e-12)
        largest = max(largest, max(abs(t) for t in torque))
    assert largest > 0.1


def test_attitude_control_commands_rates_towards_the_setpoint():
    q = kernels.quat_from_euler_1(0.0, 0.0, 0.0)
    rate_sp = np.array([kernels.attitude_control_1(q, kernels.quat_from_euler_1(*euler), GAIN_ROW, GAIN_COLS, PRM)
                        for euler in [(0.1, 0.0, 0.0), (0.0, -0.1, 0.0), (0.0, 0.0, 0.1)]])
    # Roll/pitch: 2 sin(err/2) * P. Yaw (PX4 reduced attitude): only yaw_w of the yaw error is
    # taken, and the gain is divided by yaw_w to compensate.
    k, yaw_w = GAINS.roll_p_per_s, GAINS.yaw_weight
    np.testing.assert_allclose(np.diag(rate_sp), [2 * math.sin(0.05) * k, -2 * math.sin(0.05) * k,
                                                  2 * math.sin(yaw_w * 0.05) * GAINS.yaw_p_per_s / yaw_w],
                               rtol=1e-9)
    assert np.abs(rate_sp - np.diag(np.diag(rate_sp))).max() < 1e-12


# --------------------------------------------------------------------------- per vehicle


def test_gain_change_affects_only_that_vehicle():
    fleet = hovering_fleet(3)
    fleet.sp_pos_ned[:] = [2.0, 0.0, 0.0]
    fleet.set_gain(1, "MPC_XY_P", 0.5)
    np.testing.assert_array_equal(fleet.gains["MPC_XY_P"], [GAINS.xy_pos_p_per_s, 0.5, GAINS.xy_pos_p_per_s])
    assert fleet.gains.vehicle(1) == replace(GAINS, xy_pos_p_per_s=0.5)
    traj = record(fleet, 1.5)
    alone = hovering_fleet(1)
    alone.sp_pos_ned[:] = [2.0, 0.0, 0.0]
    traj_alone = record(alone, 1.5)
    np.testing.assert_allclose(traj[:, 0], traj_alone[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[:, 2], traj_alone[:, 0], rtol=0, atol=1e-12)
    assert traj[-1, 1, 0] < traj[-1, 0, 0] - 0.3  # the softer vehicle is visibly slower


def test_gain_names_and_validation():
    names = ControlGains.px4_names()
    assert names["MPC_TILTMAX_AIR"] == "tilt_max_air_deg" and names["MPC_XY_P"] == "xy_pos_p_per_s"
    assert len(set(names.values())) == len(ControlGains.field_names())
    for px4 in ("MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC",
                "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_D_ACC", "MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MC_ROLLRATE_P",
                "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_PITCHRATE_P", "MC_YAWRATE_P", "MPC_XY_VEL_MAX",
                "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_ACC_HOR_MAX"):
        assert px4 in names
    fleet = Fleet(2)
    with pytest.raises(ValueError):
        fleet.set_gain(0, "MPC_TILTMAX_AIR", 95.0)
    with pytest.raises(ValueError):
        fleet.set_gain(0, "xy_pos_p_per_s", -1.0)
    with pytest.raises(KeyError):
        fleet.set_gain(0, "MPC_NO_SUCH", 1.0)
    assert fleet.gains.tilt_max_air_deg[0] == 45.0


# --------------------------------------------------------------------------- arming


def test_disarmed_vehicle_produces_no_thrust():
    fleet = Fleet(2, spawn_ned=[[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    fleet.sp_pos_ned[:] = [0.0, 0.0, -5.0]
    fleet.armed[:] = [True, False]
    fleet.step(1000)
    assert fleet.p_local_ned[0, 2] < -3.0  # the armed one took off
    np.testing.assert_array_equal(fleet.rotor_cmd_n[1], 0.0)
    np.testing.assert_array_equal(fleet.rotor_thrust_n[1], 0.0)
    np.testing.assert_array_equal(fleet.p_ned[1], [5.0, 0.0, 0.0])
    assert fleet.on_ground[1] and not fleet.on_ground[0]
    # Disarmed in flight: rotors commanded to zero at once, integrators reset, and it falls.
    fleet.armed[0] = False
    fleet.step(1)
    np.testing.assert_array_equal(fleet.rotor_cmd_n, 0.0)
    np.testing.assert_array_equal(fleet.ctrl.vel_int_ned, 0.0)
    np.testing.assert_array_equal(fleet.ctrl.rate_int_body, 0.0)
    fleet.step(200)
    assert fleet.v_ned[0, 2] > 2.0


def test_spawn_and_rates_are_validated():
    with pytest.raises(ValueError):
        Fleet(1, spawn_ned=[[0.0, 0.0, 1.0]])  # below the ground
    with pytest.raises(ValueError):
        Fleet(1, position_rate_hz=300.0)  # does not divide 500 Hz
    fleet = Fleet(2, spawn_ned=[[1.0, 2.0, 0.0], [3.0, 4.0, -2.0]])
    assert fleet.on_ground.tolist() == [True, False]
    np.testing.assert_array_equal(fleet.p_local_ned, 0.0)


# --------------------------------------------------------------------------- fleet == reference
