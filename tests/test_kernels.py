"""The compiled engine (vehicle_sim.kernels, Fleet(engine="numba")) against the numpy engine.

The numpy engine is the oracle: same model, same controller, same tick order. The two differ only
in the last bits of a few transcendental functions (numpy's SIMD tan/acos/asin/atan2/hypot vs the C
library's), so over a 10 s closed-loop flight they must agree to 1e-12 (absolute on positions,
relative-or-absolute elsewhere) and exactly on every flag. The flight is scripted so that it
provably goes through ground contact (take-off, landing, resting, a disarmed fall), the tilt limit,
mixer saturation (roll/pitch and yaw), thrust limits, NaN setpoints, arm/disarm transitions, angle
wrap-around and per-vehicle gains.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vehicle_sim import control, dynamics, kernels
from vehicle_sim.control import GainArrays
from vehicle_sim.fleet import Fleet, ReferenceVehicle
from vehicle_sim.params import ControlGains, QuadParams

ROOT = Path(__file__).resolve().parent.parent
GAINS = ControlGains()
N = 7
TOL = 1e-12

# Everything either engine reads or writes, as (name, getter).
FIELDS = [
    ("p_ned", lambda f: f.p_ned), ("v_ned", lambda f: f.v_ned), ("euler_rad", lambda f: f.euler_rad),
    ("omega_body_rad_s", lambda f: f.omega_body_rad_s), ("rotor_thrust_n", lambda f: f.rotor_thrust_n),
    ("accel_ned", lambda f: f.accel_ned), ("max_tilt_deg", lambda f: f.max_tilt_deg),
    ("rotor_cmd_n", lambda f: f.rotor_cmd_n),
    ("vel_int_ned", lambda f: f.ctrl.vel_int_ned), ("rate_int_body", lambda f: f.ctrl.rate_int_body),
    ("omega_prev_body_rad_s", lambda f: f.ctrl.omega_prev_body_rad_s),
    ("thrust_sp_ned", lambda f: f.ctrl.thrust_sp_ned), ("thrust_sp_n", lambda f: f.ctrl.thrust_sp_n),
    ("q_sp", lambda f: f.ctrl.q_sp), ("rate_sp_body_rad_s", lambda f: f.ctrl.rate_sp_body_rad_s),
    ("torque_sp_body_nm", lambda f: f.ctrl.torque_sp_body_nm),
]
FLAGS = [("on_ground", lambda f: f.on_ground), ("mixer_saturated", lambda f: f.ctrl.mixer_saturated)]


def deviation(name: str, a: np.ndarray, b: np.ndarray) -> float:
    """Positions: absolute difference. Anything else: relative, absolute below magnitude 1."""
    d = np.abs(np.asarray(a, float) - np.asarray(b, float))
    if name == "p_ned":
        return float(d.max())
    return float((d / np.maximum(1.0, np.abs(b))).max())


def make_pair(params: QuadParams, position_rate_hz: float, attitude_rate_hz: float, seed: int = 2024):
    """Two identical 7-vehicle fleets, one per engine, in the scenario's initial condition."""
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
    fleets = []
    for engine in ("numba", "numpy"):
        f = Fleet(N, params=params, gains=gains, spawn_ned=spawn, spawn_yaw_rad=yaw0, engine=engine,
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
        fleets.append(f)
    return fleets


EVENTS = [  # (time s, what, vehicle, value), applied identically to both fleets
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


def script(t: float, fleets, rng) -> None:
    """The events at time t, and new random setpoints (NaN patterns included) for vehicles 4 and 6
    every second."""
    rand = []
    if abs(t - round(t)) < 1e-9 and t >= 1.0:
        for i in (4, 6):
            pos = np.concatenate([rng.uniform(-6, 6, 2), rng.uniform(-8, -1, 1)])
            pos[rng.random(3) < 0.3] = np.nan
            vel = rng.uniform(-1.5, 1.5, 3)
            vel[rng.random(3) < 0.5] = np.nan
            yaw = np.nan if rng.random() < 0.3 else rng.uniform(-3.1, 3.1)
            rand.append((i, pos, vel, yaw))
    for f in fleets:
        for when, what, i, value in EVENTS:
            if abs(t - when) > 1e-9:
                continue
            if what == "armed":
                f.armed[i] = value
            elif what == "sp_pos":
                f.sp_pos_ned[i] = value
            elif what == "sp_vel":
                f.sp_vel_ned[i] = value
            elif what == "sp_yaw":
                f.sp_yaw_rad[i] = value
            elif what == "gain":
                f.set_gain(i, *value)
        for i, pos, vel, yaw in rand:
            f.sp_pos_ned[i], f.sp_vel_ned[i], f.sp_yaw_rad[i] = pos, vel, yaw


CASES = {
    "default": (QuadParams(), 100.0, 500.0),
    "no-lag+drag": (QuadParams(motor_time_constant_s=0.0, linear_drag_n_s_per_m=0.3), 100.0, 500.0),
    "decimated-50/250Hz": (QuadParams(), 50.0, 250.0),
}


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def flight(request):
    """Fly both engines 10 s in chunks of 0.1 s; record the worst deviation and what was exercised."""
    params, pos_hz, att_hz = CASES[request.param]
    fleets = make_pair(params, pos_hz, att_hz)
    rng = np.random.default_rng(7)
    worst = {name: 0.0 for name, _ in FIELDS}
    seen = {"saturated_rp": np.zeros(N, bool), "saturated_yaw": np.zeros(N, bool),
            "landed": np.zeros(N, bool), "on_ground_steps": np.zeros(N, int), "wrapped": np.zeros(N, bool),
            "flag_mismatch": []}
    chunk = 50
    was_on_ground = fleets[0].on_ground.copy()
    last_yaw = fleets[0].euler_rad[:, 2].copy()
    for k in range(100):
        script(round(k * 0.1, 9), fleets, rng)
        for s in range(0, chunk, 5):
            for f in fleets:
                f.step(5)
            a, b = fleets
            seen["saturated_rp"] |= a.ctrl.mixer_saturated[:, 0]
            seen["saturated_yaw"] |= a.ctrl.mixer_saturated[:, 2]
            seen["landed"] |= a.on_ground & ~was_on_ground
            seen["on_ground_steps"] += a.on_ground
            was_on_ground = a.on_ground.copy()
            yaw = a.euler_rad[:, 2]
            seen["wrapped"] |= (np.abs(yaw) > 3.0) & (np.sign(yaw) != np.sign(last_yaw))
            last_yaw = yaw.copy()
            for name, get in FLAGS:
                if not np.array_equal(get(a), get(b)):
                    seen["flag_mismatch"].append((a.time_s, name))
            for name, get in FIELDS:
                worst[name] = max(worst[name], deviation(name, get(a), get(b)))
    return fleets, worst, seen


def test_engines_agree_over_a_10s_flight(flight):
    (a, b), worst, seen = flight
    assert a.step_count == b.step_count == 5000
    assert not seen["flag_mismatch"], seen["flag_mismatch"][:5]
    bad = {k: v for k, v in worst.items() if not v <= TOL}
    assert not bad, f"engines differ by more than {TOL}: {bad}"
    for name, get in FIELDS + FLAGS:
        assert np.isfinite(np.asarray(get(a), float)).all(), name
    print("largest deviation:", max(worst.items(), key=lambda kv: kv[1]))


def test_the_flight_exercises_every_regime(flight):
    (a, b), worst, seen = flight
    limit = a.gains.tilt_max_air_deg[2]
    assert limit - 1.0 <= a.max_tilt_deg[2] <= limit + 1.0, "tilt limit not reached (or not held)"
    assert seen["saturated_rp"].any(), "roll/pitch never saturated the mixer"
    assert seen["saturated_yaw"].any(), "yaw never saturated the mixer"
    assert seen["landed"][[0, 3]].all(), "no landing (armed descent, disarmed fall)"
    assert seen["on_ground_steps"][1] > 0 and seen["on_ground_steps"][0] > 50, "no resting on the ground"
    assert a.on_ground[0] and not a.armed[0]                 # landed and disarmed
    assert not a.on_ground[1] and not a.on_ground[3]         # took off after arming
    assert np.isnan(a.sp_yaw_rad).any() or np.isnan(a.sp_pos_ned).any()
    assert seen["wrapped"][5], "yaw never wrapped across +-pi"
    assert (np.abs(a.euler_rad[:, [0, 2]]) <= math.pi).all()


@pytest.mark.parametrize("n", [1, 50])
def test_engines_agree_for_other_fleet_sizes(n):
    rng = np.random.default_rng(n)
    spawn = np.column_stack([rng.uniform(-30, 30, (n, 2)), -rng.uniform(2, 10, n)])
    fleets = []
    for engine in ("numba", "numpy"):
        f = Fleet(n, spawn_ned=spawn, engine=engine)
        f.set_hover(slice(None))
        f.armed[:] = True
        f.sp_pos_ned[:] = np.random.default_rng(n + 1).uniform(-5, 5, (n, 3))
        fleets.append(f)
    for f in fleets:
        f.step(1000)
    np.testing.assert_allclose(fleets[0].p_ned, fleets[1].p_ned, rtol=0, atol=TOL)
    np.testing.assert_allclose(fleets[0].state, fleets[1].state, rtol=TOL, atol=TOL)
    np.testing.assert_array_equal(fleets[0].on_ground, fleets[1].on_ground)


def test_compiled_engine_equals_the_scalar_reference():
    fleet, _ = make_pair(QuadParams(), 100.0, 500.0)
    fleet.sp_pos_ned[4] = [1.0, -2.0, 1.0]
    refs = [ReferenceVehicle.from_fleet(fleet, i) for i in range(N)]
    fleet.step(1000)
    for r in refs:
        r.step(1000)
    np.testing.assert_allclose(fleet.state, np.array([r.state for r in refs]), rtol=0, atol=1e-9)
    assert fleet.on_ground.tolist() == [r.on_ground for r in refs]


@pytest.mark.parametrize("params", [QuadParams(), QuadParams(linear_drag_n_s_per_m=0.2),
                                    QuadParams(motor_time_constant_s=0.0)], ids=["default", "lag+drag", "no-lag"])
def test_physics_kernels_equal_physics_step_with_ground_contact(params):
    """RK4 + ground contact alone, open loop: resting, pushing less than the weight, dropping onto
    the ground, flying, rotors stopped (as tests/test_dynamics.py does for the scalar reference)."""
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
    xk, gk = x.copy(), on_ground.copy()
    prm = kernels.pack_params(params)
    work, x_new = np.empty((6, 16)), np.empty(16)
    level = np.array([0.8, 0.5, 1.0, 1.0, 1.0, 1.0, 0.0])
    for _ in range(steps):
        cmd = params.hover_thrust_n / 4.0 * level[:, None] * (1.0 + 0.05 * rng.standard_normal((n, 4)))
        x, on_ground = dynamics.physics_step(x, on_ground, cmd, params, dt)
        for i in range(n):
            x_old = xk[i].copy()
            kernels.rk4_1(x_old, cmd[i], prm, dt, x_new, work)
            gk[i] = kernels.ground_contact_1(x_new, x_old, bool(gk[i]), prm)
            xk[i] = x_new
    np.testing.assert_allclose(xk[:, 0:3], x[:, 0:3], rtol=0, atol=TOL)
    np.testing.assert_allclose(xk, x, rtol=TOL, atol=TOL)
    np.testing.assert_array_equal(gk, on_ground)
    assert on_ground[[0, 1, 6]].all() and not on_ground[2:6].any()


def test_mixer_kernel_equals_allocate_including_saturation():
    rng = np.random.default_rng(5)
    params = QuadParams()
    prm = kernels.pack_params(params)
    n = 3000
    f_max = params.max_rotor_thrust_n
    thrust = rng.uniform(0.0, 4.2 * f_max, n)
    torque = rng.normal(0.0, [1.0, 1.0, 0.3], (n, 3)) * rng.choice([0.01, 0.3, 3.0], (n, 1))
    want, want_sat = control.allocate(thrust, torque, params)
    got = [kernels.allocate_1(float(t), tuple(q), prm) for t, q in zip(thrust, torque.tolist())]
    np.testing.assert_allclose(np.array([r for r, _ in got]), want, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(np.array([s for _, s in got]), want_sat)
    assert want_sat[:, 0].mean() > 0.05 and want_sat[:, 2].mean() > 0.1  # saturation is exercised


def test_per_vehicle_gain_change_takes_effect_immediately():
    fleets = []
    for engine in ("numba", "numpy"):
        f = Fleet(2, spawn_ned=[[0.0, 0.0, -5.0]] * 2, engine=engine)
        f.set_hover(slice(None))
        f.armed[:] = True
        f.sp_pos_ned[:] = [2.0, 0.0, 0.0]
        fleets.append(f)
    for f in fleets:
        f.step(100)
        f.set_gain(1, "MPC_XY_P", 0.5)
        f.gains["MC_ROLL_P"][0] = 5.0  # direct write into the matrix
        f.step(400)
    np.testing.assert_allclose(fleets[0].state, fleets[1].state, rtol=TOL, atol=TOL)
    assert fleets[0].p_local_ned[1, 0] < fleets[0].p_local_ned[0, 0] - 0.2


def test_rebound_arrays_are_accepted():
    """Assigning lists, scalars or other layouts to the setpoint attributes works as with numpy."""
    a, b = Fleet(3, engine="numba"), Fleet(3, engine="numpy")
    for f in (a, b):
        f.sp_pos_ned = np.asfortranarray(np.tile([1.0, 2.0, -3.0], (3, 1)))
        f.sp_yaw_rad = np.zeros(3)[::-1]
        f.armed = np.array([1, 1, 0], dtype=bool)
        f.step(300)
    a.armed = [True, True, True]  # a plain list
    a.step(1)
    assert isinstance(a.armed, np.ndarray) and a.armed.dtype == bool and a.armed.all()
    np.testing.assert_allclose(a.sp_pos_ned, [[1.0, 2.0, -3.0]] * 3)
    a.sp_pos_ned = np.array([0.0, 0.0, -1.0])  # broadcast to every vehicle, as numpy would
    a.step(1)
    assert a.sp_pos_ned.shape == (3, 3)
    assert len(kernels.fleet_step.signatures) == 1  # nothing recompiled
    a.sp_vel_ned = np.zeros((2, 3))  # does not fit 3 vehicles: an error, not a read past the end
    with pytest.raises(ValueError, match="sp_vel_ned"):
        a.step(1)


def test_engine_selection():
    assert Fleet(1).engine == "numba"
    assert Fleet(1, engine="numpy").engine == "numpy"
    with pytest.raises(ValueError, match="engine"):
        Fleet(1, engine="cuda")
    f = Fleet(2, engine="numpy")
    f.armed[:] = True
    f.sp_pos_ned[:] = [0.0, 0.0, -1.0]
    f.step(50)
    f.engine = "numba"  # switching engines mid-flight keeps the same trajectory
    g = Fleet(2, engine="numpy")
    g.armed[:] = True
    g.sp_pos_ned[:] = [0.0, 0.0, -1.0]
    g.step(50)
    f.step(200)
    g.step(200)
    np.testing.assert_allclose(f.state, g.state, rtol=TOL, atol=TOL)


def test_default_engine_from_environment(monkeypatch):
    monkeypatch.setenv("VEHICLE_SIM_ENGINE", "numpy")
    assert Fleet(1).engine == "numpy"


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


def test_gain_columns_follow_the_gain_matrix():
    gains = GainArrays(1)
    cols = kernels.gain_columns()
    for k, name in enumerate(kernels.GAIN_FIELDS):
        assert gains.matrix[0, cols[k]] == getattr(ControlGains(), name)
    # Every gain the numpy controller reads is one the kernels read too.
    assert set(kernels.GAIN_FIELDS) == set(ControlGains.field_names())


def test_write_setpoint_row_equals_numpy_row_writes():
    """Fleet.write_setpoint_row (memoryview element writes) against plain numpy row assignment,
    also after an array is rebound (the views follow) or replaced by a non-array (numpy fallback)."""
    rng = np.random.default_rng(7)
    fast, slow = Fleet(5), Fleet(5)
    for step in range(60):
        if step == 20:
            fast.sp_vel_ned = np.zeros((5, 3))  # rebound: the old views must not be written
            slow.sp_vel_ned = np.zeros((5, 3))
        if step == 40:
            fast.sp_acc_ned = [[0.0] * 3] * 5  # not an array: the fallback path
            slow.sp_acc_ned = np.zeros((5, 3))
        i = int(rng.integers(5))
        values = [math.nan if rng.random() < 0.3 else float(v) for v in rng.normal(size=9)]
        yaw = float(rng.normal())
        fast.write_setpoint_row(i, values, yaw)
        slow.sp_pos_ned[i], slow.sp_vel_ned[i], slow.sp_acc_ned[i] = values[0:3], values[3:6], values[6:9]
        slow.sp_yaw_rad[i] = yaw
        for name in ("sp_pos_ned", "sp_vel_ned", "sp_acc_ned", "sp_yaw_rad"):
            assert np.array_equal(np.asarray(getattr(fast, name)), getattr(slow, name), equal_nan=True), name
    for bad in (-1, 5):
        with pytest.raises(IndexError):
            fast.write_setpoint_row(bad, [0.0] * 9, 0.0)
