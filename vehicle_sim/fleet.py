"""N simulated quadrotors: the dynamics and the cascaded controller stepped together on fixed ticks.

Tick order, once per physics step k (dt = 1 / physics_rate_hz):

    1. if k is a position-loop tick: position/velocity loop -> thrust vector, attitude setpoint
    2. if k is an attitude-loop tick: attitude + rate loop -> torques -> mixer -> rotor commands
    3. physics: RK4 over dt with those rotor commands held, then ground contact

so the controllers always compute from the current state and the physics then integrates. The loop
rates divide the physics rate (decimation); the position loop runs on steps 0, d, 2d, ...

All state is in arrays with the vehicle as the first axis, in the WORLD frame (NED, metres; the
ground is z = 0). Each vehicle's setpoints are in its own LOCAL frame, whose origin is its spawn
point (as a real autopilot's EKF origin); `p_local_ned = p_ned - spawn_ned`.

Two engines compute the same step (`Fleet(..., engine=...)`):

    "numba"  (default) vehicle_sim.kernels: per-vehicle scalar kernels compiled with numba, one call
             per `step(n)` looping over vehicles and steps; no per-step Python or numpy overhead.
    "numpy"  the vectorised functions of vehicle_sim.dynamics and vehicle_sim.control, one numpy
             call per operation for the whole fleet: the readable oracle of the compiled engine.

They agree to rounding (tests/test_kernels.py). The default can be overridden without code changes
with the environment variable VEHICLE_SIM_ENGINE=numpy|numba.

`ReferenceVehicle` is the same model for one vehicle in plain scalar Python (no numpy in the loop):
the benchmark's per-vehicle baseline and the tests' oracle for the vectorised fleet.
"""
from __future__ import annotations

import math
import os
from typing import Sequence

import numpy as np

from . import control, dynamics
from .control import ControllerState, GainArrays
from .dynamics import EUL, OMG, P, ROT, STATE_SIZE, V
from .params import ControlGains, QuadParams


def _decimation(physics_rate_hz: float, rate_hz: float, name: str) -> int:
    div = physics_rate_hz / rate_hz
    if rate_hz <= 0 or abs(div - round(div)) > 1e-9 or round(div) < 1:
        raise ValueError(f"{name} ({rate_hz} Hz) must divide physics_rate_hz ({physics_rate_hz} Hz) "
                         f"into a whole number of physics steps")
    return int(round(div))


ENGINES = ("numba", "numpy")
DEFAULT_ENGINE_ENV = "VEHICLE_SIM_ENGINE"

# The arrays the compiled engine reads and writes in place: (owner, attribute, dtype, row shape).
# `Fleet._fix_arrays` restores this layout if one was rebound to something else (a list, a view...).
_KERNEL_ARRAYS = (
    ("fleet", "spawn_ned", float, (3,)), ("fleet", "on_ground", bool, ()), ("fleet", "accel_ned", float, (3,)),
    ("fleet", "max_tilt_deg", float, ()), ("fleet", "rotor_cmd_n", float, (4,)), ("fleet", "armed", bool, ()),
    ("fleet", "sp_pos_ned", float, (3,)), ("fleet", "sp_vel_ned", float, (3,)), ("fleet", "sp_acc_ned", float, (3,)),
    ("fleet", "sp_yaw_rad", float, ()),
    ("ctrl", "vel_int_ned", float, (3,)), ("ctrl", "rate_int_body", float, (3,)),
    ("ctrl", "omega_prev_body_rad_s", float, (3,)), ("ctrl", "thrust_sp_ned", float, (3,)),
    ("ctrl", "thrust_sp_n", float, ()), ("ctrl", "q_sp", float, (4,)), ("ctrl", "rate_sp_body_rad_s", float, (3,)),
    ("ctrl", "torque_sp_body_nm", float, (3,)), ("ctrl", "mixer_saturated", bool, (3,)),
)


class Fleet:
    """N quadrotors of one airframe, per-vehicle gains and setpoints.

    State (world frame, views into one (N, 16) array; assign with `fleet.p_ned[i] = ...`):
      p_ned (N,3) m, v_ned (N,3) m/s, euler_rad (N,3) (roll, pitch, yaw), omega_body_rad_s (N,3),
      rotor_thrust_n (N,4); on_ground (N,) bool; accel_ned (N,3) m/s^2 (mean over the last step);
      max_tilt_deg (N,) largest tilt seen (write 0 to restart); rotor_cmd_n (N,4) mixer output.
    Setpoints (local frame, written by the autopilot layer; NaN = unused, see vehicle_sim.control):
      sp_pos_ned (N,3), sp_vel_ned (N,3), sp_acc_ned (N,3), sp_yaw_rad (N,) (NaN: hold yaw),
      armed (N,) bool (disarmed: rotors 0, integrators reset).
    Gains: `gains` holds each ControlGains field as an (N,) array; `set_gain(i, name, value)`.
    Engine: `engine` "numba" (compiled, default; env VEHICLE_SIM_ENGINE overrides) or "numpy".
    """

    def __init__(self, n: int, params: QuadParams = QuadParams(),
                 gains: ControlGains | Sequence[ControlGains] = ControlGains(),
                 spawn_ned: np.ndarray | None = None, physics_rate_hz: float = 500.0,
                 position_rate_hz: float = 100.0, attitude_rate_hz: float = 500.0,
                 spawn_yaw_rad: np.ndarray | float | None = None, engine: str | None = None) -> None:
        if engine is None:
            engine = os.environ.get(DEFAULT_ENGINE_ENV, "") or "numba"
        self.engine = engine  # validated (see the property)
        if n < 1:
            raise ValueError(f"a fleet needs at least one vehicle, got n={n}")
        self.n = n
        self.params = params
        self.gains = GainArrays(n, gains)
        self.physics_rate_hz = float(physics_rate_hz)
        self.dt_s = 1.0 / self.physics_rate_hz
        self._pos_div = _decimation(physics_rate_hz, position_rate_hz, "position_rate_hz")
        self._att_div = _decimation(physics_rate_hz, attitude_rate_hz, "attitude_rate_hz")
        spawn = np.zeros((n, 3)) if spawn_ned is None else np.array(spawn_ned, dtype=float).reshape(n, 3)
        if not np.isfinite(spawn).all():
            raise ValueError("spawn_ned must be finite")
        if (spawn[:, 2] > 0).any():
            raise ValueError(f"spawn below the ground (z_D > 0) for vehicles {np.flatnonzero(spawn[:, 2] > 0)}")
        self.spawn_ned = spawn
        self._x = np.zeros((n, STATE_SIZE))
        self._x[:, P] = spawn
        if spawn_yaw_rad is not None:
            self._x[:, 8] = np.broadcast_to(np.asarray(spawn_yaw_rad, dtype=float), (n,))
        self.on_ground = spawn[:, 2] >= 0.0
        self.accel_ned = np.zeros((n, 3))
        self.max_tilt_deg = np.zeros(n)
        self.rotor_cmd_n = np.zeros((n, 4))
        self.armed = np.zeros(n, dtype=bool)
        self.sp_pos_ned = np.zeros((n, 3))
        self.sp_vel_ned = np.full((n, 3), np.nan)
        self.sp_acc_ned = np.full((n, 3), np.nan)
        self.sp_yaw_rad = self._x[:, 8].copy()
        self.ctrl = ControllerState.zeros(n, params)
        self.ctrl.omega_prev_body_rad_s[:] = self._x[:, OMG]
        self.step_count = 0
        self.tick_rows: list[list[float]] | None = None
        """The state as Python floats (`state.tolist()`), set by a host for the duration of one tick's
        telemetry (one conversion for every provider) and None otherwise: readers fall back to the
        live arrays, so a write to the state between ticks is always seen."""
        self._kernel_params = None  # (params it was packed from, packed vector), see _step_numba
        self._sp_views: tuple = (None,) * 5  # see write_setpoint_row
        if engine == "numba":
            self._load_kernels()

    @property
    def engine(self) -> str:
        """"numba" or "numpy"; may be changed between steps (the state carries over)."""
        return self._engine

    @engine.setter
    def engine(self, value: str) -> None:
        if value not in ENGINES:
            raise ValueError(f"unknown fleet engine {value!r}: use one of {ENGINES}")
        self._engine = value

    def _load_kernels(self) -> None:
        from . import kernels  # compiles on the first import with a cold cache (seconds), else loads

        self._kernels = kernels
        self._gain_cols = kernels.gain_columns()

    # ---- state views (in place, so references stay valid across steps)
    def _view(sl):  # noqa: N805  (descriptor factory)
        def get(self):
            return self._x[:, sl]

        def set_(self, value):
            self._x[:, sl] = value
        return property(get, set_)

    p_ned = _view(P)
    v_ned = _view(V)
    euler_rad = _view(EUL)
    omega_body_rad_s = _view(OMG)
    rotor_thrust_n = _view(ROT)
    del _view

    @property
    def state(self) -> np.ndarray:
        """The packed (N, 16) state (see vehicle_sim.dynamics); a view."""
        return self._x

    @property
    def p_local_ned(self) -> np.ndarray:
        """Position in each vehicle's own local frame (world minus spawn), (N, 3); a fresh array."""
        return self._x[:, P] - self.spawn_ned

    @property
    def time_s(self) -> float:
        return self.step_count * self.dt_s

    def set_gain(self, i: int, name: str, value: float) -> None:
        """Change vehicle i's gain `name` (ControlGains field or PX4 parameter name) only."""
        self.gains.set(i, name, value)

    def set_hover(self, i, p_ned=None) -> None:
        """Put vehicles `i` (index, slice or mask) in exact hover: level, at rest, rotors at m g / 4,
        airborne; optionally at world position `p_ned`."""
        if p_ned is not None:
            self._x[i, P] = p_ned
        self._x[i, V] = 0.0
        self._x[i, 6:8] = 0.0
        self._x[i, OMG] = 0.0
        self._x[i, ROT] = self.params.hover_thrust_n / 4.0
        self.on_ground[i] = False
        self.ctrl.omega_prev_body_rad_s[i] = 0.0

    def write_setpoint_row(self, i: int, values, yaw_rad: float) -> None:
        """sp_pos_ned[i], sp_vel_ned[i], sp_acc_ned[i] = `values` (nine floats, in that order) and
        sp_yaw_rad[i] = yaw_rad, for vehicle i >= 0. The autopilots do this for every setpoint they
        take: element writes through flat memoryviews of the four arrays are ~4x cheaper than four
        numpy row assignments. The views follow the arrays if one is rebound."""
        if not 0 <= i < self.n:  # a negative index would not count from the end in the views
            raise IndexError(f"vehicle {i} is not in this fleet of {self.n}")
        v = self._sp_views
        if (v[0] is not self.sp_pos_ned or v[1] is not self.sp_vel_ned or v[2] is not self.sp_acc_ned
                or v[3] is not self.sp_yaw_rad):
            v = self._sp_views = self._make_sp_views()
        views = v[4]
        if views is None:  # not plain C-contiguous float arrays (until the next step fixes them)
            self.sp_pos_ned[i], self.sp_vel_ned[i], self.sp_acc_ned[i] = values[0:3], values[3:6], values[6:9]
            self.sp_yaw_rad[i] = yaw_rad
            return
        p, vel, acc, yaw = views
        j = 3 * i
        p[j], p[j + 1], p[j + 2], vel[j], vel[j + 1], vel[j + 2], acc[j], acc[j + 1], acc[j + 2] = values
        yaw[i] = yaw_rad

    def _make_sp_views(self) -> tuple:
        arrays = (self.sp_pos_ned, self.sp_vel_ned, self.sp_acc_ned, self.sp_yaw_rad)
        shapes = ((self.n, 3), (self.n, 3), (self.n, 3), (self.n,))
        if all(isinstance(a, np.ndarray) and a.dtype == float and a.shape == shape and a.flags.c_contiguous
               and a.flags.writeable for a, shape in zip(arrays, shapes)):
            return (*arrays, tuple(memoryview(a.reshape(-1)) for a in arrays))
        return (*arrays, None)

    # ---- the tick
    def step(self, n_steps: int = 1) -> None:
        """Advance n fixed physics steps of 1 / physics_rate_hz (controllers first, then physics)."""
        if self._engine == "numba":
            self._step_numba(n_steps)
        else:
            self._step_numpy(n_steps)

    def _step_numba(self, n_steps: int) -> None:
        n_steps = int(n_steps)
        if n_steps <= 0:
            return
        kp = self._kernel_params
        if kp is None or kp[0] is not self.params:
            if not hasattr(self, "_kernels"):  # switched from engine="numpy" after construction
                self._load_kernels()
            kp = self._kernel_params = (self.params, self._kernels.pack_params(self.params))
        try:
            bad = self._call_kernel(n_steps, kp[1])
        except TypeError:  # numba found no matching signature: an array was rebound to another type
            bad = -1
        if bad:  # nothing has run yet: restore the arrays' layout (broadcasting as numpy would), retry
            self._fix_arrays()
            bad = self._call_kernel(n_steps, kp[1])
            if bad:
                raise ValueError(f"Fleet array {self._kernels.ARRAY_ARGUMENTS[bad - 1]} does not fit "
                                 f"{self.n} vehicles")
        self.step_count += n_steps

    def _call_kernel(self, n_steps: int, prm: np.ndarray) -> int:
        c, dt = self.ctrl, self.dt_s
        return self._kernels.fleet_step(
            n_steps, self.step_count, self._pos_div, self._att_div, dt, self.physics_rate_hz,
            self._pos_div * dt, self._att_div * dt, prm, self._gain_cols, self.gains.matrix,
            self.spawn_ned, self._x, self.on_ground, self.accel_ned, self.max_tilt_deg, self.rotor_cmd_n,
            self.armed, self.sp_pos_ned, self.sp_vel_ned, self.sp_acc_ned, self.sp_yaw_rad,
            c.vel_int_ned, c.rate_int_body, c.omega_prev_body_rad_s, c.thrust_sp_ned, c.thrust_sp_n, c.q_sp,
            c.rate_sp_body_rad_s, c.torque_sp_body_nm, c.mixer_saturated)

    def _fix_arrays(self) -> None:
        """Rebind any kernel array that is not a writable C-contiguous array of its dtype and shape."""
        for owner, name, dtype, row in _KERNEL_ARRAYS:
            obj = self if owner == "fleet" else self.ctrl
            a = getattr(obj, name)
            shape = (self.n, *row)
            if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape
                    and a.flags.c_contiguous and a.flags.writeable):
                try:
                    a = np.broadcast_to(np.asarray(a, dtype=dtype), shape)
                except ValueError as exc:
                    raise ValueError(f"Fleet.{name if owner == 'fleet' else 'ctrl.' + name} does not fit "
                                     f"{self.n} vehicles: {exc}") from None
                setattr(obj, name, np.array(a, dtype=dtype, order="C"))
        m = self.gains.matrix
        if not (m.dtype == float and m.flags.c_contiguous and m.flags.writeable):
            object.__setattr__(self.gains, "matrix", np.array(m, dtype=float, order="C"))
        if not (self._x.flags.c_contiguous and self._x.dtype == float):
            self._x = np.array(self._x, dtype=float, order="C")

    def _step_numpy(self, n_steps: int) -> None:
        params, dt = self.params, self.dt_s
        for _ in range(n_steps):
            k = self.step_count
            if k % self._pos_div == 0:
                self._position_loop()
            if k % self._att_div == 0:
                self._attitude_loop()
            x_old = self._x
            x_new, on_ground = dynamics.physics_step(x_old, self.on_ground, self.rotor_cmd_n, params, dt)
            self.accel_ned[:] = (x_new[:, V] - x_old[:, V]) * self.physics_rate_hz
            np.maximum(self.max_tilt_deg, np.degrees(dynamics.tilt_rad(x_new[:, EUL])), out=self.max_tilt_deg)
            self._x[:] = x_new
            self.on_ground[:] = on_ground
            self.step_count = k + 1

    def _position_loop(self) -> None:
        c, x = self.ctrl, self._x
        integrate = self.armed & ~self.on_ground
        thrust_ned, c.vel_int_ned = control.position_control(
            self.p_local_ned, x[:, V], self.accel_ned, self.sp_pos_ned, self.sp_vel_ned, self.sp_acc_ned,
            c.vel_int_ned, self.gains, self.params, self._pos_div * self.dt_s, integrate)
        c.thrust_sp_ned = thrust_ned
        c.q_sp, c.thrust_sp_n = control.attitude_setpoint(thrust_ned, self.sp_yaw_rad, x[:, 8])
        c.reset_integrators(~self.armed, x[:, OMG])

    def _attitude_loop(self) -> None:
        c, x = self.ctrl, self._x
        omega = x[:, OMG].copy()
        integrate = self.armed & ~self.on_ground
        c.rate_sp_body_rad_s = control.attitude_control(control.quat_from_euler(x[:, EUL]), c.q_sp, self.gains)
        c.torque_sp_body_nm, c.rate_int_body = control.rate_control(
            omega, c.rate_sp_body_rad_s, c.rate_int_body, c.omega_prev_body_rad_s, self.gains, self.params,
            self._att_div * self.dt_s, integrate, c.mixer_saturated, c.torque_sp_body_nm)
        c.omega_prev_body_rad_s = omega
        cmd, c.mixer_saturated = control.allocate(c.thrust_sp_n, c.torque_sp_body_nm, self.params)
        cmd[~self.armed] = 0.0
        self.rotor_cmd_n[:] = cmd
        c.reset_integrators(~self.armed, omega)


class ReferenceVehicle:
    """One vehicle of the same model and tick order as `Fleet`, in plain scalar maths."""

    def __init__(self, params: QuadParams = QuadParams(), gains: ControlGains = ControlGains(),
                 spawn_ned: Sequence[float] = (0.0, 0.0, 0.0), physics_rate_hz: float = 500.0,
                 position_rate_hz: float = 100.0, attitude_rate_hz: float = 500.0) -> None:
        self.params, self.gains = params, gains
        self.dt_s = 1.0 / physics_rate_hz
        self.physics_rate_hz = float(physics_rate_hz)
        self._pos_div = _decimation(physics_rate_hz, position_rate_hz, "position_rate_hz")
        self._att_div = _decimation(physics_rate_hz, attitude_rate_hz, "attitude_rate_hz")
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
        self.thrust_sp_n = params.hover_thrust_n
        self.q_sp = (1.0, 0.0, 0.0, 0.0)
        self.torque_sp = [0.0, 0.0, 0.0]
        self.saturated = (False, False, False)
        self.step_count = 0

    @classmethod
    def from_fleet(cls, fleet: Fleet, i: int) -> "ReferenceVehicle":
        """A copy of vehicle i of `fleet` (state, setpoints, controller memory), to run beside it."""
        ref = cls(fleet.params, fleet.gains.vehicle(i), fleet.spawn_ned[i], fleet.physics_rate_hz,
                  fleet.physics_rate_hz / fleet._pos_div, fleet.physics_rate_hz / fleet._att_div)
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
        ref.thrust_sp_n, ref.q_sp = float(c.thrust_sp_n[i]), tuple(c.q_sp[i].tolist())
        ref.torque_sp, ref.saturated = c.torque_sp_body_nm[i].tolist(), tuple(c.mixer_saturated[i].tolist())
        ref.step_count = fleet.step_count
        return ref

    def step(self, n_steps: int = 1) -> None:
        p, g = self.params, self.gains
        for _ in range(n_steps):
            x = self.state
            integrate = self.armed and not self.on_ground
            if self.step_count % self._pos_div == 0:
                p_local = [x[k] - self.spawn_ned[k] for k in range(3)]
                thrust_ned, self.vel_int = control.reference_position_control_single(
                    p_local, x[3:6], self.accel_ned, self.sp_pos_ned, self.sp_vel_ned, self.sp_acc_ned,
                    self.vel_int, g, p, self._pos_div * self.dt_s, integrate)
                self.q_sp, self.thrust_sp_n = control.reference_attitude_setpoint_single(
                    thrust_ned, self.sp_yaw_rad, x[8])
                if not self.armed:
                    self.vel_int, self.rate_int, self.omega_prev = [0.0] * 3, [0.0] * 3, x[9:12]
                    self.saturated = (False,) * 3
            if self.step_count % self._att_div == 0:
                q = control.reference_quat_from_euler_single(*x[6:9])
                rate_sp = control.reference_attitude_control_single(q, self.q_sp, g)
                torque, self.rate_int = control.reference_rate_control_single(
                    x[9:12], rate_sp, self.rate_int, self.omega_prev, g, p, self._att_div * self.dt_s, integrate,
                    self.saturated, self.torque_sp)
                self.omega_prev, self.torque_sp = x[9:12], torque
                self.rotor_cmd_n, self.saturated = control.reference_allocate_single(self.thrust_sp_n, torque, p)
                if not self.armed:
                    self.rotor_cmd_n = [0.0] * 4
                    self.vel_int, self.rate_int, self.saturated = [0.0] * 3, [0.0] * 3, (False,) * 3
            new, self.on_ground = dynamics.reference_step_single(x, self.on_ground, self.rotor_cmd_n, p, self.dt_s)
            self.accel_ned = [(new[3 + k] - x[3 + k]) * self.physics_rate_hz for k in range(3)]
            tilt = math.degrees(math.acos(min(max(math.cos(new[6]) * math.cos(new[7]), -1.0), 1.0)))
            self.max_tilt_deg = max(self.max_tilt_deg, tilt)
            self.state = new
            self.step_count += 1
