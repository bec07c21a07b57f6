"""N simulated quadrotors: the dynamics and the cascaded controller stepped together on fixed ticks.

`Fleet.step(n)` advances n physics steps of 1 / physics_rate_hz with the compiled engine
(vehicle_sim.kernels); the tick order (controllers first, then physics; loop rates by decimation)
is written down once, in `kernels.fleet_step`. The tests hold the engine to the plain scalar
oracle, vehicle_sim.reference.

All state is in arrays with the vehicle as the first axis, in the WORLD frame (NED, metres; the
ground is z = 0). Each vehicle's setpoints are in its own LOCAL frame, whose origin is its spawn
point (as a real autopilot's EKF origin); `p_local_ned = p_ned - spawn_ned`.

The Fleet owns its arrays and the engine holds them (packed once into a `kernels.FleetArrays`), so
they are only ever written in place: `fleet.armed[i] = True`, `fleet.sp_pos_ned[:] = ...`; assigning
to an attribute (`fleet.sp_pos_ned = values`) copies into the existing array too, with numpy's
broadcasting, and raises ValueError when the values do not fit.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .control import ControllerState, GainArrays
from .dynamics import EUL, OMG, P, ROT, STATE_SIZE, V
from .params import ControlGains, QuadParams


def decimation(physics_rate_hz: float, rate_hz: float, name: str) -> int:
    """Physics steps per tick of a loop running at rate_hz (which must divide the physics rate)."""
    div = physics_rate_hz / rate_hz if rate_hz > 0 else 0.0  # 0 Hz or less: refused below, not a ZeroDivisionError
    if abs(div - round(div)) > 1e-9 or round(div) < 1:
        raise ValueError(f"{name} ({rate_hz} Hz) must divide physics_rate_hz ({physics_rate_hz} Hz) "
                         f"into a whole number of physics steps")
    return int(round(div))


def _in_place(name: str, doc: str) -> property:
    """A Fleet array attribute: reading gives the array itself; assigning copies into it."""
    attr = "_" + name

    def get(self) -> np.ndarray:
        return getattr(self, attr)

    def set_(self, value) -> None:
        target = getattr(self, attr)
        try:
            target[...] = value
        except (ValueError, TypeError) as exc:
            raise ValueError(f"Fleet.{name} is written in place (shape {target.shape}, {target.dtype}): "
                             f"{exc}") from None
    return property(get, set_, doc=doc)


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
    Controller memory: `ctrl` (control.ControllerState).
    """

    def __init__(self, n: int, params: QuadParams = QuadParams(),
                 gains: ControlGains | Sequence[ControlGains] = ControlGains(),
                 spawn_ned: np.ndarray | None = None, physics_rate_hz: float = 500.0,
                 position_rate_hz: float = 100.0, attitude_rate_hz: float = 500.0,
                 spawn_yaw_rad: np.ndarray | float | None = None) -> None:
        from . import kernels  # compiles on the first import with a cold cache (seconds), else loads

        if n < 1:
            raise ValueError(f"a fleet needs at least one vehicle, got n={n}")
        self.n = n
        self._params = params
        self._gains = GainArrays(n, gains)
        self.physics_rate_hz = float(physics_rate_hz)
        self.position_rate_hz = float(position_rate_hz)
        self.attitude_rate_hz = float(attitude_rate_hz)
        self.dt_s = 1.0 / self.physics_rate_hz
        pos_div = decimation(physics_rate_hz, position_rate_hz, "position_rate_hz")
        att_div = decimation(physics_rate_hz, attitude_rate_hz, "attitude_rate_hz")
        spawn = np.zeros((n, 3)) if spawn_ned is None else np.array(spawn_ned, dtype=float).reshape(n, 3)
        if not np.isfinite(spawn).all():
            raise ValueError("spawn_ned must be finite")
        if (spawn[:, 2] > 0).any():
            raise ValueError(f"spawn below the ground (z_D > 0) for vehicles {np.flatnonzero(spawn[:, 2] > 0)}")
        self._spawn_ned = np.ascontiguousarray(spawn)
        self._x = np.zeros((n, STATE_SIZE))
        self._x[:, P] = spawn
        if spawn_yaw_rad is not None:
            self._x[:, 8] = np.broadcast_to(np.asarray(spawn_yaw_rad, dtype=float), (n,))
        self._on_ground = spawn[:, 2] >= 0.0
        self._accel_ned = np.zeros((n, 3))
        self._max_tilt_deg = np.zeros(n)
        self._rotor_cmd_n = np.zeros((n, 4))
        self._armed = np.zeros(n, dtype=bool)
        self._sp_pos_ned = np.zeros((n, 3))
        self._sp_vel_ned = np.full((n, 3), np.nan)
        self._sp_acc_ned = np.full((n, 3), np.nan)
        self._sp_yaw_rad = self._x[:, 8].copy()
        c = self._ctrl = ControllerState.zeros(n, params)
        c.omega_prev_body_rad_s[:] = self._x[:, OMG]
        self.step_count = 0
        self._arrays = kernels.FleetArrays(
            kernels.pack_params(params), kernels.gain_columns(), self._gains.matrix, self._spawn_ned, self._x,
            self._on_ground, self._accel_ned, self._max_tilt_deg, self._rotor_cmd_n, self._armed,
            self._sp_pos_ned, self._sp_vel_ned, self._sp_acc_ned, self._sp_yaw_rad,
            c.vel_int_ned, c.rate_int_body, c.omega_prev_body_rad_s, c.thrust_sp_ned, c.thrust_sp_n, c.q_sp,
            c.rate_sp_body_rad_s, c.torque_sp_body_nm, c.mixer_saturated,
            pos_div, att_div, self.dt_s, self.physics_rate_hz, pos_div * self.dt_s, att_div * self.dt_s)
        self._packed = tuple(self._arrays)  # what fleet_step takes (see kernels.FleetArrays)
        self._fleet_step = kernels.fleet_step
        # Flat views of the setpoint arrays for write_setpoint_row (the arrays are never rebound).
        self._sp_views = tuple(memoryview(a.reshape(-1)) for a in
                               (self._sp_pos_ned, self._sp_vel_ned, self._sp_acc_ned, self._sp_yaw_rad))

    # ---- what the Fleet is made of (fixed for its lifetime)
    @property
    def params(self) -> QuadParams:
        """The airframe (packed into the engine's parameters when the Fleet was made)."""
        return self._params

    @property
    def gains(self) -> GainArrays:
        """Per-vehicle gains; write elements (`gains["MPC_XY_P"][i] = ...`) or use `set_gain`."""
        return self._gains

    @property
    def ctrl(self) -> ControllerState:
        """The controller's memory (arrays written in place by the engine)."""
        return self._ctrl

    spawn_ned = _in_place("spawn_ned", "(N, 3) world NED spawn points: each vehicle's local frame origin.")
    on_ground = _in_place("on_ground", "(N,) bool: resting on the ground.")
    accel_ned = _in_place("accel_ned", "(N, 3) m/s^2, mean acceleration over the last physics step.")
    max_tilt_deg = _in_place("max_tilt_deg", "(N,) largest tilt seen (write 0 to restart).")
    rotor_cmd_n = _in_place("rotor_cmd_n", "(N, 4) mixer output, N.")
    armed = _in_place("armed", "(N,) bool (disarmed: rotors 0, integrators reset).")
    sp_pos_ned = _in_place("sp_pos_ned", "(N, 3) position setpoint, local NED, NaN = unused.")
    sp_vel_ned = _in_place("sp_vel_ned", "(N, 3) velocity setpoint / feed-forward, NaN = unused.")
    sp_acc_ned = _in_place("sp_acc_ned", "(N, 3) acceleration feed-forward, NaN = unused.")
    sp_yaw_rad = _in_place("sp_yaw_rad", "(N,) yaw setpoint, NaN = hold yaw.")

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
        """The packed (N, 16) state (see vehicle_sim.dynamics), the engine's own array."""
        return self._x

    @property
    def p_local_ned(self) -> np.ndarray:
        """Position in each vehicle's own local frame (world minus spawn), (N, 3); a fresh array."""
        return self._x[:, P] - self._spawn_ned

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
        self._on_ground[i] = False
        self._ctrl.omega_prev_body_rad_s[i] = 0.0

    def write_setpoint_row(self, i: int, values, yaw_rad: float) -> None:
        """sp_pos_ned[i], sp_vel_ned[i], sp_acc_ned[i] = `values` (nine floats, in that order) and
        sp_yaw_rad[i] = yaw_rad, for vehicle i >= 0. The autopilots do this for every setpoint they
        take: element writes through flat memoryviews of the four arrays are ~4x cheaper than four
        numpy row assignments."""
        if not 0 <= i < self.n:  # a negative index would not count from the end in the views
            raise IndexError(f"vehicle {i} is not in this fleet of {self.n}")
        p, vel, acc, yaw = self._sp_views
        j = 3 * i
        p[j], p[j + 1], p[j + 2], vel[j], vel[j + 1], vel[j + 2], acc[j], acc[j + 1], acc[j + 2] = values
        yaw[i] = yaw_rad

    # ---- the tick
    def step(self, n_steps: int = 1) -> None:
        """Advance n fixed physics steps of 1 / physics_rate_hz (the tick order of kernels.fleet_step)."""
        n_steps = int(n_steps)
        if n_steps > 0:
            self._fleet_step(self._packed, n_steps, self.step_count)
            self.step_count += n_steps
