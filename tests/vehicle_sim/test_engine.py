"""The compiled engine (vehicle_sim.kernels, what Fleet.step runs) against the scalar oracle
(vehicle_sim.reference): single controller and physics steps from seeded random states, setpoints
and gains, and whole closed-loop flights.

Same model, same laws, same tick order; the two differ only in the last bits of a few expressions
written differently (numba's C-library transcendental functions, a limit written as a min or as an
if). So a step must agree to 1e-12 relative, and a 10 s flight to 1e-10 (absolute on positions,
relative-or-absolute elsewhere) and exactly on every flag. Far tighter than any physical effect: a
wrong sign, a swapped gain or a skipped tick moves a flight by centimetres within a second. The
flight is scripted so that it provably goes through ground contact (take-off, landing, resting, a
disarmed fall), the tilt limit, mixer saturation (roll/pitch and yaw), thrust limits, NaN setpoints,
arm/disarm transitions, angle wrap-around and per-vehicle gains.
"""
from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vehicle_sim import kernels, reference
from vehicle_sim.control import GainArrays
from vehicle_sim.fleet import Fleet
from vehicle_sim.params import ControlGains, QuadParams
from vehicle_sim.reference import ReferenceVehicle

ROOT = Path(__file__).resolve().parents[2]
GAINS = ControlGains()
N = 7
STEP_TOL = 1e-12
FLIGHT_TOL = 1e-10

# Everything the engine reads or writes, as (name, fleet getter, reference getter).
FIELDS = [
    ("p_ned", lambda f: f.p_ned, lambda r: r.state[0:3]), ("state", lambda f: f.state, lambda r: r.state),
    ("accel_ned", lambda f: f.accel_ned, lambda r: r.accel_ned),
    ("max_tilt_deg", lambda f: f.max_tilt_deg, lambda r: r.max_tilt_deg),
    ("rotor_cmd_n", lambda f: f.rotor_cmd_n, lambda r: r.rotor_cmd_n),
    ("vel_int_ned", lambda f: f.ctrl.vel_int_ned, lambda r: r.vel_int),
    ("rate_int_body", lambda f: f.ctrl.rate_int_body, lambda r: r.rate_int),
    ("omega_prev_body_rad_s", lambda f: f.ctrl.omega_prev_body_rad_s, lambda r: r.omega_prev),
    ("thrust_sp_ned", lambda f: f.ctrl.thrust_sp_ned, lambda r: r.thrust_sp_ned),
    ("thrust_sp_n", lambda f: f.ctrl.thrust_sp_n, lambda r: r.thrust_sp_n),
    ("q_sp", lambda f: f.ctrl.q_sp, lambda r: r.q_sp),
    ("rate_sp_body_rad_s", lambda f: f.ctrl.rate_sp_body_rad_s, lambda r: r.rate_sp),
    ("torque_sp_body_nm", lambda f: f.ctrl.torque_sp_body_nm, lambda r: r.torque_sp),
]
FLAGS = [("on_ground", lambda f: f.on_ground, lambda r: r.on_ground),
         ("mixer_saturated", lambda f: f.ctrl.mixer_saturated, lambda r: r.saturated)]


def deviation(name: str, got: np.ndarray, want: np.ndarray) -> float:
    """Positions: absolute difference. Anything else: relative, absolute below magnitude 1."""
    d = np.abs(np.asarray(got, float) - np.asarray(want, float))
    if name == "p_ned":
        return float(d.max())
    return float((d / np.maximum(1.0, np.abs(want))).max())


def of_refs(refs, get) -> np.ndarray:
    return np.array([get(r) for r in refs])


def make_flight(params: QuadParams, position_rate_hz: float, attitude_rate_hz: float, seed: int = 2024):
    """A 7-vehicle fleet in the scenario's initial condition, and one reference copy per vehicle."""
    rng = np.random.default_rng(seed)
    spawn = np.column_stack([rng.uniform(-20, 20, N), rng.uniform(-20, 20, N),
                             [0.0, 0.0, -6.0, -8.0, -5.0, -10.0, -4.0]])
    gains = [replace(GAINS, xy_pos_p_per_s=rng.uniform(1.0, 2.5), z_pos_p_per_s=rng.uniform(1.2, 2.2),
                     xy_vel_p_per_s=rng.uniform(3.0, 6.0), roll_rate_p_per_s=rng.uniform(20, 35),
                     pitch_rate_p_per_s=rng.uniform(20, 35), yaw_weight=rng.uniform(0.3, 1.0),
                     tilt_max_air_deg=rng.uniform(30, 45)) for _ in range(N)]
    gains[2] = replace(gains[2], acc_hor_max_m_s2=50.0, tilt_max_air_deg=25.0)  # tilt limit binds
    gains[5] = replace(gains[5], roll_rate_p_per_s=60.0, pitch_rate_p_per_s=60.0, yaw_rate_p_per_s=40.0,
                       yaw_rate_max_deg_s=400.0, thr_max=0.7)  # saturates the mixer
    gains[6] = replace(gains[6], thr_max=0.6, thr_xy_margin=0.5)  # collective saturates on a climb
    yaw0 = rng.uniform(-3, 3, N)
    yaw0[5] = math.pi - 0.05  # yaws across +-pi (angle wrap)
    f = Fleet(N, params=params, gains=gains, spawn_ned=spawn, spawn_yaw_rad=yaw0,
              position_rate_hz=position_rate_hz, attitude_rate_hz=attitude_rate_hz)
    air = ~f.on_ground
    f.set_hover(air)
    r = np.random.default_rng(seed + 1)
    f.euler_rad[air] += r.uniform(-0.3, 0.3, (int(air.sum()), 3))
    f.omega_body_rad_s[air] = r.uniform(-1, 1, (int(air.sum()), 3))
    f.v_ned[air] = r.uniform(-2, 2, (int(air.sum()), 3))
    f.armed[:] = [True, False, True, True, True, True, True]
    f.sp_pos_ned[:] = [[1.0, 1.0, -3.0],     # 0: takes off from the ground
                       [0.0, 0.0, -4.0],     # 1: disarmed on the ground (armed later)
                       [20.0, -5.0, 0.0],    # 2: large step, tilt limit
                       [0.0, 0.0, 0.0],      # 3: holds, disarmed in flight later
                       [np.nan, np.nan, 0.0],  # 4: velocity control
                       [3.0, 0.0, -1.0],     # 5: aggressive step
                       [0.0, 0.0, -6.0]]     # 6: climb at the thrust limit
    f.sp_vel_ned[4] = [2.0, -1.0, np.nan]
    f.sp_acc_ned[4] = [0.3, np.nan, -0.2]
    f.sp_yaw_rad[:] = [0.5, np.nan, np.nan, 1.0, np.nan, -math.pi + 0.05, 2.0]
    return f, [ReferenceVehicle.from_fleet(f, i) for i in range(N)]


EVENTS = [  # (time s, what, vehicle, value), applied identically to the fleet and the references
    (1.0, "armed", 3, False),                       # disarmed in flight: falls, lands, rests
    (2.0, "armed", 1, True),                        # take-off with a long step
    (2.0, "sp_pos", 1, [15.0, 10.0, -3.0]),
    (2.0, "sp_yaw", 5, 3.0),                        # yaw step back across +-pi
    (4.0, "gain", 6, ("MPC_XY_P", 0.8)),            # gains changed in flight
    (4.0, "gain", 2, ("MC_ROLLRATE_P", 25.0)),
    (5.0, "sp_pos", 0, [np.nan, np.nan, np.nan]),   # lands: NaN position, descent velocity
    (5.0, "sp_vel", 0, [0.0, 0.0, 1.2]),
    (5.0, "armed", 3, True),                        # re-armed on the ground: takes off again
    (5.0, "sp_pos", 3, [0.0, 0.0, -2.0]),
    (9.5, "armed", 0, False),                       # disarmed on the ground
]


def script(t: float, f: Fleet, refs, rng) -> None:
    """The events at time t, and new random setpoints (NaN patterns included) for vehicles 4 and 6
    every second."""
    for when, what, i, value in EVENTS:
        if abs(t - when) > 1e-9:
            continue
        r = refs[i]
        if what == "armed":
            f.armed[i] = r.armed = value
        elif what == "sp_pos":
            f.sp_pos_ned[i] = value
            r.sp_pos_ned = list(value)
        elif what == "sp_vel":
            f.sp_vel_ned[i] = value
            r.sp_vel_ned = list(value)
        elif what == "sp_yaw":
            f.sp_yaw_rad[i] = r.sp_yaw_rad = value
        elif what == "gain":
            f.set_gain(i, *value)
            r.gains = replace(r.gains, **{GainArrays.field_name(value[0]): value[1]})
    if abs(t - round(t)) < 1e-9 and t >= 1.0:
        for i in (4, 6):
            pos = np.concatenate([rng.uniform(-6, 6, 2), rng.uniform(-8, -1, 1)])
            pos[rng.random(3) < 0.3] = np.nan
            vel = rng.uniform(-1.5, 1.5, 3)
            vel[rng.random(3) < 0.5] = np.nan
            yaw = np.nan if rng.random() < 0.3 else rng.uniform(-3.1, 3.1)
            f.sp_pos_ned[i], f.sp_vel_ned[i], f.sp_yaw_rad[i] = pos, vel, yaw
            refs[i].sp_pos_ned, refs[i].sp_vel_ned, refs[i].sp_yaw_rad = pos.tolist(), vel.tolist(), float(yaw)


CASES = {
    "default": (QuadParams(), 100.0, 500.0),
    "no-lag+drag": (QuadParams(motor_time_constant_s=0.0, linear_drag_n_s_per_m=0.3), 100.0, 500.0),
    "decimated-50/250Hz": (QuadParams(), 50.0, 250.0),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def flight(request):
    """Fly the engine and the references 10 s in chunks of 5 steps (the host's tick); record the
    worst deviation and what was exercised."""
    params, pos_hz, att_hz = CASES[request.param]
    f, refs = make_flight(params, pos_hz, att_hz)
    rng = np.random.default_rng(7)
    worst = {name: 0.0 for name, _, _ in FIELDS}
    seen = {"saturated_rp": np.zeros(N, bool), "saturated_yaw": np.zeros(N, bool),
            "landed": np.zeros(N, bool), "on_ground_steps": np.zeros(N, int), "wrapped": np.zeros(N, bool),
            "flag_mismatch": []}
    was_on_ground = f.on_ground.copy()
    last_yaw = f.euler_rad[:, 2].copy()
    for k in range(100):
        script(round(k * 0.1, 9), f, refs, rng)
        for _ in range(10):
            f.step(5)
            for r in refs:
                r.step(5)
            seen["saturated_rp"] |= f.ctrl.mixer_saturated[:, 0]
            seen["saturated_yaw"] |= f.ctrl.mixer_saturated[:, 2]
            seen["landed"] |= f.on_ground & ~was_on_ground
            seen["on_ground_steps"] += f.on_ground
            was_on_ground = f.on_ground.copy()
            yaw = f.euler_rad[:, 2]
            seen["wrapped"] |= (np.abs(yaw) > 3.0) & (np.sign(yaw) != np.sign(last_yaw))
            last_yaw = yaw.copy()
            for name, get, get_ref in FLAGS:
                if not np.array_equal(get(f), of_refs(refs, get_ref)):
                    seen["flag_mismatch"].append((f.time_s, name))
            for name, get, get_ref in FIELDS:
                worst[name] = max(worst[name], deviation(name, get(f), of_refs(refs, get_ref)))
    return f, refs, worst, seen


def test_engine_equals_the_reference_over_a_10s_flight(flight):
    f, refs, worst, seen = flight
    assert f.step_count == 5000 and all(r.step_count == 5000 for r in refs)
    assert not seen["flag_mismatch"], seen["flag_mismatch"][:5]
    bad = {k: v for k, v in worst.items() if not v <= FLIGHT_TOL}
    assert not bad, f"engine and reference differ by more than {FLIGHT_TOL}: {bad}"
    for name, get, _ in FIELDS + FLAGS:
        assert np.isfinite(np.asarray(get(f), float)).all(), name
    print("largest deviation:", max(worst.items(), key=lambda kv: kv[1]))


def test_the_flight_exercises_every_regime(flight):
    f, refs, worst, seen = flight
    limit = f.gains.tilt_max_air_deg[2]
    assert limit - 1.0 <= f.max_tilt_deg[2] <= limit + 1.0, "tilt limit not reached (or not held)"
    assert seen["saturated_rp"].any(), "roll/pitch never saturated the mixer"
    assert seen["saturated_yaw"].any(), "yaw never saturated the mixer"
    assert seen["landed"][[0, 3]].all(), "no landing (armed descent, disarmed fall)"
    assert seen["on_ground_steps"][1] > 0 and seen["on_ground_steps"][0] > 50, "no resting on the ground"
    assert f.on_ground[0] and not f.armed[0]                 # landed and disarmed
    assert not f.on_ground[1] and not f.on_ground[3]         # took off after arming
    assert np.isnan(f.sp_yaw_rad).any() or np.isnan(f.sp_pos_ned).any()
    assert seen["wrapped"][5], "yaw never wrapped across +-pi"
    assert (np.abs(f.euler_rad[:, [0, 2]]) <= math.pi).all()


@pytest.mark.parametrize("n", [1, 50])
def test_engine_equals_the_reference_for_other_fleet_sizes(n):
    rng = np.random.default_rng(n)
    spawn = np.column_stack([rng.uniform(-30, 30, (n, 2)), -rng.uniform(2, 10, n)])
    f = Fleet(n, spawn_ned=spawn)
    f.set_hover(slice(None))
    f.armed[:] = True
    f.sp_pos_ned[:] = rng.uniform(-5, 5, (n, 3))
    refs = [ReferenceVehicle.from_fleet(f, i) for i in range(n)]
    f.step(1000)
    for r in refs:
        r.step(1000)
    np.testing.assert_allclose(f.p_ned, of_refs(refs, lambda r: r.state[0:3]), rtol=0, atol=FLIGHT_TOL)
    np.testing.assert_allclose(f.state, of_refs(refs, lambda r: r.state), rtol=FLIGHT_TOL, atol=FLIGHT_TOL)
    assert f.on_ground.tolist() == [r.on_ground for r in refs]


@pytest.mark.parametrize("change", ["swapped roll/pitch rate P", "position gain sign"])
def test_the_comparison_catches_a_swapped_gain_or_a_wrong_sign(change):
    """The tolerances are not loose: an oracle with two gains swapped, or one gain's sign flipped,
    on one vehicle leaves it far outside them within 0.2 s."""
    f, refs = make_flight(QuadParams(), 100.0, 500.0)
    g = refs[2].gains
    if change == "swapped roll/pitch rate P":
        g = replace(g, roll_rate_p_per_s=g.pitch_rate_p_per_s, pitch_rate_p_per_s=g.roll_rate_p_per_s)
    else:  # as if the position error were written p - sp: ControlGains would refuse the negative gain
        g = copy.copy(g)
        object.__setattr__(g, "xy_pos_p_per_s", -g.xy_pos_p_per_s)
    refs[2].gains = g
    f.step(100)
    for r in refs:
        r.step(100)
    dev = deviation("state", f.state[2], np.array(refs[2].state))
    assert dev > 1e4 * FLIGHT_TOL, dev
    assert deviation("state", f.state[3], np.array(refs[3].state)) <= FLIGHT_TOL


# --------------------------------------------------------------------------- single steps


def random_gains(rng) -> ControlGains:
    """Gains spread around the defaults (every one different, so a swapped pair shows)."""
    g = ControlGains()
    values = {}
    for name in ControlGains.field_names():
        v = getattr(g, name)
        values[name] = v * rng.uniform(0.6, 1.4) if v > 0 else v
    values["tilt_max_air_deg"] = rng.uniform(20.0, 60.0)
    values["yaw_weight"] = rng.uniform(0.2, 1.0)
    values["thr_min"], values["thr_max"] = rng.uniform(0.05, 0.15), rng.uniform(0.6, 1.0)
    values["thr_xy_margin"] = rng.uniform(0.1, 0.5)
    return ControlGains(**values)


def random_quat(rng):
    q = rng.normal(size=4)
    return tuple((q / np.linalg.norm(q)).tolist())


def gain_row(g: ControlGains) -> np.ndarray:
    return GainArrays(1, g).matrix[0]


def assert_step_close(got, want, what: str) -> None:
    got, want = np.asarray(got, float), np.asarray(want, float)
    dev = np.abs(got - want) / np.maximum(1.0, np.abs(want))
    assert dev.max() <= STEP_TOL, f"{what}: {got} != {want}"


def test_position_control_kernel_equals_the_reference():
    """Seeded random local states, setpoints (NaN patterns included), integrators and gains: the
    thrust vector and the new integrator, with the limits binding in a good share of them."""
    rng = np.random.default_rng(31)
    params = QuadParams()
    prm, gc = kernels.pack_params(params), kernels.gain_columns()
    limited = 0
    for _ in range(2000):
        g = random_gains(rng)
        p = rng.uniform(-5, 5, 3)
        v = rng.uniform(-4, 4, 3)
        a = rng.uniform(-3, 3, 3)
        scale = rng.choice([0.3, 3.0, 30.0])
        sp_pos, sp_vel, sp_acc = (rng.uniform(-1, 1, 3) * scale for _ in range(3))
        for sp in (sp_pos, sp_vel, sp_acc):
            sp[rng.random(3) < 0.25] = np.nan
        vel_int = rng.uniform(-2, 2, 3)
        dt, integrate = 0.01, bool(rng.random() < 0.8)
        args = [tuple(c.tolist()) for c in (p, v, a, sp_pos, sp_vel, sp_acc, vel_int)]
        got = kernels.position_control_1(*args, gain_row(g), gc, prm, dt, integrate)
        want = reference.position_control(*args, g, params, dt, integrate)
        assert_step_close(got[0], want[0], "thrust")
        assert_step_close(got[1], want[1], "velocity integrator")
        f_x, f_y, f_z = want[0]
        limited += abs(math.hypot(f_x, f_y) - math.tan(math.radians(g.tilt_max_air_deg)) * -f_z) < 1e-9
    assert limited > 50, "the tilt limit never bound"


def test_attitude_kernels_equal_the_reference():
    """Attitude setpoint from a thrust vector and yaw; reduced-attitude control from random
    attitudes and setpoints (near-opposite thrust axes included); quaternion from Euler angles."""
    rng = np.random.default_rng(32)
    params = QuadParams()
    prm, gc = kernels.pack_params(params), kernels.gain_columns()
    for k in range(2000):
        g = random_gains(rng)
        thrust = tuple(rng.normal(size=3).tolist()) if k % 50 else (0.0, 0.0, 0.0)
        sp_yaw = float(rng.uniform(-4, 4)) if rng.random() < 0.8 else math.nan
        yaw = float(rng.uniform(-math.pi, math.pi))
        got = kernels.attitude_setpoint_1(thrust, sp_yaw, yaw, prm[kernels.P_EPS])
        want = reference.attitude_setpoint(thrust, sp_yaw, yaw)
        assert_step_close(got[0], want[0], "q_sp")
        assert_step_close(got[1], want[1], "thrust")
        q, q_sp = random_quat(rng), random_quat(rng)
        if k % 10 == 0:  # thrust axes opposite: the 180 deg branch
            q_sp = (q[1], -q[0], q[3], -q[2])
        assert_step_close(kernels.attitude_control_1(q, q_sp, gain_row(g), gc, prm),
                          reference.attitude_control(q, q_sp, g), "rate setpoint")
        euler = rng.uniform(-3, 3, 3).tolist()
        assert_step_close(kernels.quat_from_euler_1(*euler), reference.quat_from_euler(*euler), "quaternion")


def test_rate_control_kernel_equals_the_reference():
    rng = np.random.default_rng(33)
    params = QuadParams()
    prm, gc = kernels.pack_params(params), kernels.gain_columns()
    for _ in range(2000):
        g = random_gains(rng)
        omega, rate_sp, omega_prev = (tuple(rng.uniform(-4, 4, 3).tolist()) for _ in range(3))
        rate_int, torque_prev = tuple(rng.uniform(-1, 1, 3).tolist()), tuple(rng.normal(size=3).tolist())
        sat = tuple(bool(b) for b in rng.random(3) < 0.5)
        integrate = bool(rng.random() < 0.8)
        got = kernels.rate_control_1(omega, rate_sp, rate_int, omega_prev, gain_row(g), gc, prm, 0.002, integrate,
                                     sat, torque_prev)
        want = reference.rate_control(omega, rate_sp, rate_int, omega_prev, g, params, 0.002, integrate, sat,
                                      torque_prev)
        assert_step_close(got[0], want[0], "torque")
        assert_step_close(got[1], want[1], "rate integrator")


def test_mixer_kernel_equals_the_reference_including_saturation():
    rng = np.random.default_rng(5)
    params = QuadParams()
    prm = kernels.pack_params(params)
    n = 3000
    f_max = params.max_rotor_thrust_n
    thrust = rng.uniform(0.0, 4.2 * f_max, n)
    torque = rng.normal(0.0, [1.0, 1.0, 0.3], (n, 3)) * rng.choice([0.01, 0.3, 3.0], (n, 1))
    want = [reference.allocate(float(t), q, params) for t, q in zip(thrust, torque.tolist())]
    got = [kernels.allocate_1(float(t), tuple(q), prm) for t, q in zip(thrust, torque.tolist())]
    np.testing.assert_allclose(np.array([r for r, _ in got]), np.array([r for r, _ in want]), rtol=0, atol=1e-14)
    want_sat = np.array([s for _, s in want])
    np.testing.assert_array_equal(np.array([s for _, s in got]), want_sat)
    assert want_sat[:, 0].mean() > 0.05 and want_sat[:, 2].mean() > 0.1  # saturation is exercised


@pytest.mark.parametrize("params", [QuadParams(), QuadParams(linear_drag_n_s_per_m=0.2),
                                    QuadParams(motor_time_constant_s=0.0)], ids=["default", "lag+drag", "no-lag"])
def test_physics_kernels_equal_the_reference_with_ground_contact(params):
    """RK4 + ground contact alone, open loop: resting, pushing less than the weight, dropping onto
    the ground, flying, rotors stopped."""
    rng = np.random.default_rng(6)
    n, steps, dt = 7, 1000, 1.0 / 500.0
    x = np.zeros((n, 16))
    x[:, 0:2] = rng.uniform(-50, 50, (n, 2))
    x[:, 2] = [0.0, -0.3, -1.0, -5.0, -10.0, -20.0, 0.0]
    x[:, 3:6] = rng.uniform(-2.0, 2.0, (n, 3))
    x[:, 6:9] = rng.uniform(-0.3, 0.3, (n, 3))
    x[:, 9:12] = rng.uniform(-1.0, 1.0, (n, 3))
    x[:, 12:16] = params.hover_thrust_n / 4.0
    on_ground = x[:, 2] >= 0
    x[on_ground, 3:12] = 0.0
    refs = [(x[i].tolist(), bool(on_ground[i])) for i in range(n)]
    prm = kernels.pack_params(params)
    work, x_new = np.empty((6, 16)), np.empty(16)
    level = np.array([0.8, 0.5, 1.0, 1.0, 1.0, 1.0, 0.0])
    for _ in range(steps):
        cmd = params.hover_thrust_n / 4.0 * level[:, None] * (1.0 + 0.05 * rng.standard_normal((n, 4)))
        refs = [reference.physics_step(s, g, c, params, dt) for (s, g), c in zip(refs, cmd.tolist())]
        for i in range(n):
            x_old = x[i].copy()
            kernels.rk4_1(x_old, cmd[i], prm, dt, x_new, work)
            on_ground[i] = kernels.ground_contact_1(x_new, x_old, bool(on_ground[i]), prm)
            x[i] = x_new
    want = np.array([s for s, _ in refs])
    np.testing.assert_allclose(x[:, 0:3], want[:, 0:3], rtol=0, atol=STEP_TOL)
    np.testing.assert_allclose(x, want, rtol=STEP_TOL, atol=STEP_TOL)
    np.testing.assert_array_equal(on_ground, [g for _, g in refs])
    assert on_ground[[0, 1, 6]].all() and not on_ground[2:6].any()  # both regimes are exercised


# --------------------------------------------------------------------------- the Fleet's arrays


def test_per_vehicle_gain_change_takes_effect_immediately():
    f = Fleet(2, spawn_ned=[[0.0, 0.0, -5.0]] * 2)
    f.set_hover(slice(None))
    f.armed[:] = True
    f.sp_pos_ned[:] = [2.0, 0.0, 0.0]
    f.step(100)
    refs = [ReferenceVehicle.from_fleet(f, i) for i in range(2)]
    f.set_gain(1, "MPC_XY_P", 0.5)
    f.gains["MC_ROLL_P"][0] = 5.0  # direct write into the matrix
    refs[1].gains = replace(refs[1].gains, xy_pos_p_per_s=0.5)
    refs[0].gains = replace(refs[0].gains, roll_p_per_s=5.0)
    f.step(400)
    for r in refs:
        r.step(400)
    np.testing.assert_allclose(f.state, of_refs(refs, lambda r: r.state), rtol=FLIGHT_TOL, atol=FLIGHT_TOL)
    assert f.p_local_ned[1, 0] < f.p_local_ned[0, 0] - 0.2


def test_fleet_arrays_are_written_in_place():
    """Assigning to an array attribute copies into the engine's array (numpy broadcasting, lists,
    other layouts); values that do not fit raise at once, naming the attribute; the fixed parts
    (params, gains, ctrl and its fields) cannot be rebound."""
    f, g = Fleet(3), Fleet(3)
    arrays = {name: getattr(f, name) for name in ("armed", "sp_pos_ned", "sp_yaw_rad", "sp_vel_ned")}
    f.sp_pos_ned = np.asfortranarray(np.tile([1.0, 2.0, -3.0], (3, 1)))
    f.sp_yaw_rad = np.zeros(3)[::-1]
    f.armed = [True, True, False]  # a plain list
    g.sp_pos_ned[:] = [1.0, 2.0, -3.0]
    g.sp_yaw_rad[:] = 0.0
    g.armed[:2] = True
    for name, a in arrays.items():
        assert getattr(f, name) is a, name  # still the same array
    assert f.armed.dtype == bool and f.armed.tolist() == [True, True, False]
    f.step(300)
    g.step(300)
    np.testing.assert_array_equal(f.state, g.state)
    assert (f.p_local_ned[:2, 2] < -0.5).all() and f.on_ground[2]  # the armed ones took off, not the third
    f.sp_pos_ned = np.array([0.0, 0.0, -1.0])  # broadcast to every vehicle
    np.testing.assert_array_equal(f.sp_pos_ned, [[0.0, 0.0, -1.0]] * 3)
    with pytest.raises(ValueError, match="sp_vel_ned"):
        f.sp_vel_ned = np.zeros((2, 3))  # does not fit 3 vehicles
    assert np.isnan(f.sp_vel_ned).all()  # untouched
    with pytest.raises(AttributeError):
        f.ctrl = None
    with pytest.raises(AttributeError):
        f.gains = None
    with pytest.raises(AttributeError):
        f.ctrl.q_sp = np.zeros((3, 4))
    with pytest.raises(AttributeError):
        f.params = QuadParams()
    f.step(1)  # the kernel still takes the arrays (its signature is fixed: a wrong dtype would raise)


def test_kernels_run_when_no_cache_location_is_writable(tmp_path):
    """With every numba cache locator refused (read-only checkout, no writable home or
    NUMBA_CACHE_DIR), the kernels compile uncached and still run."""
    code = (
        "import numba.core.caching as c\n"
        "def refuse(self):\n"
        "    raise OSError('read-only')\n"
        "c._CacheLocator.ensure_cache_path = refuse\n"
        "from vehicle_sim import kernels\n"
        "from vehicle_sim.fleet import Fleet\n"
        "f = Fleet(1); f.armed[:] = True; f.sp_pos_ned[:] = [0, 0, -1]; f.step(500)\n"
        "assert not kernels.CACHING and 'no locator' in kernels.CACHE_PROBLEM, kernels.CACHE_PROBLEM\n"
        "assert -1.2 < f.p_local_ned[0, 2] < -0.5, f.p_local_ned\n"
        "print('ok')\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_kernels_cache_is_found_when_writable():
    assert kernels.CACHING and kernels.CACHE_PROBLEM is None


def test_gain_columns_follow_the_gain_matrix():
    gains = GainArrays(1)
    cols = kernels.gain_columns()
    for k, name in enumerate(kernels.GAIN_FIELDS):
        assert gains.matrix[0, cols[k]] == getattr(ControlGains(), name)
    # Every gain there is, the kernels read.
    assert set(kernels.GAIN_FIELDS) == set(ControlGains.field_names())


def test_write_setpoint_row_equals_numpy_row_writes():
    """Fleet.write_setpoint_row (memoryview element writes) against plain numpy row assignment."""
    rng = np.random.default_rng(7)
    fast, slow = Fleet(5), Fleet(5)
    for step in range(60):
        if step == 20:  # assigned whole: the views still write the engine's arrays
            fast.sp_vel_ned = np.zeros((5, 3))
            slow.sp_vel_ned[:] = 0.0
        i = int(rng.integers(5))
        values = [math.nan if rng.random() < 0.3 else float(v) for v in rng.normal(size=9)]
        yaw = float(rng.normal())
        fast.write_setpoint_row(i, values, yaw)
        slow.sp_pos_ned[i], slow.sp_vel_ned[i], slow.sp_acc_ned[i] = values[0:3], values[3:6], values[6:9]
        slow.sp_yaw_rad[i] = yaw
        for name in ("sp_pos_ned", "sp_vel_ned", "sp_acc_ned", "sp_yaw_rad"):
            assert np.array_equal(getattr(fast, name), getattr(slow, name), equal_nan=True), name
    for bad in (-1, 5):
        with pytest.raises(IndexError):
            fast.write_setpoint_row(bad, [0.0] * 9, 0.0)
