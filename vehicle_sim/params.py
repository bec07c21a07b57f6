"""Airframe parameters and controller gains: plain frozen data with units and sources.

`QuadParams` is the rigid-body and rotor model of paper eq. 5-8. Its defaults are the PX4 SITL
Gazebo-classic "iris" (PX4-SITL_gazebo-classic, models/iris/iris.sdf): base_link mass and inertia,
the `gazebo_motor_model` plugin's motorConstant, momentConstant, maxRotVelocity and time constants.

`ControlGains` holds every gain and limit of the cascaded controller (paper Fig. 3, PX4's
mc_pos_control + mc_att_control + mc_rate_control). Each field names its PX4 parameter in its
metadata (`ControlGains.px4_names()`), because the simulated autopilot serves them through the
MAVLink parameter protocol. Limits use PX4's units (deg, deg/s, m/s, m/s^2, normalised thrust). The
rate-loop gains are NOT PX4's normalised-torque numbers: ours act in angular acceleration
(torque = inertia * (P*e + I*int(e) - D*d(omega)/dt)), so they are airframe independent; MC_*RATE_*
values therefore differ from a real PX4's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


@dataclass(frozen=True)
class QuadParams:
    """One quadrotor airframe (every vehicle of a fleet shares one; the paper assumes identical UAVs)."""

    mass_kg: float = 1.5
    """Total mass. iris.sdf base_link 1.5 kg (rotor links' 0.005 kg each neglected, as PX4's hover
    estimate does)."""
    inertia_xx_kg_m2: float = 0.029125
    """I_xb of eq. 7 (iris.sdf base_link ixx)."""
    inertia_yy_kg_m2: float = 0.029125
    """I_yb of eq. 7 (iris.sdf iyy)."""
    inertia_zz_kg_m2: float = 0.055225
    """I_zb of eq. 7 (iris.sdf izz)."""
    k_thrust_n_per_rad2_s2: float = 5.84e-06
    """K_T of eq. 5: rotor thrust f_i = K_T * omega_i^2 (iris motorConstant)."""
    moment_constant_m: float = 0.06
    """Rotor drag torque per unit thrust (iris momentConstant): K_tau = moment_constant_m * K_T."""
    max_rotor_speed_rad_s: float = 1100.0
    """Rotor speed limit (iris maxRotVelocity); sets the per-rotor thrust limit K_T * omega_max^2."""
    arm_moment_arm_m: float = 0.22
    """l_a of eq. 5: the moment arm of every rotor's thrust about the roll and the pitch axis. Eq. 5
    uses one arm for both axes; the iris rotors sit 0.22 m off the roll axis and 0.13 m off the pitch
    axis, so this is the paper's symmetric simplification at the iris roll arm."""
    motor_time_constant_s: float = 0.02
    """First-order lag of each rotor's thrust towards its command; 0 disables the lag (thrust follows
    the command instantly). iris.sdf has timeConstantUp 0.0125 s / Down 0.025 s on rotor speed; one
    symmetric constant on thrust is our simplification."""
    linear_drag_n_s_per_m: float = 0.0
    """Linear aerodynamic drag force per unit velocity, F_drag = -c * v_ned (world frame). The paper's
    eq. 6 has none, so the default is 0 (disabled)."""
    gravity_m_s2: float = 9.80665
    """Standard gravity (the value PX4 uses, CONSTANTS_ONE_G)."""

    def __post_init__(self) -> None:
        positive = ("mass_kg", "inertia_xx_kg_m2", "inertia_yy_kg_m2", "inertia_zz_kg_m2",
                    "k_thrust_n_per_rad2_s2", "max_rotor_speed_rad_s", "arm_moment_arm_m", "gravity_m_s2")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"QuadParams.{name} must be a positive finite number, got {value!r}")
        for name in ("moment_constant_m", "motor_time_constant_s", "linear_drag_n_s_per_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"QuadParams.{name} must be >= 0 and finite, got {value!r}")

    @property
    def k_torque_nm_per_rad2_s2(self) -> float:
        """K_tau of eq. 5: rotor drag torque = K_tau * omega_i^2."""
        return self.moment_constant_m * self.k_thrust_n_per_rad2_s2

    @property
    def max_rotor_thrust_n(self) -> float:
        """Per-rotor thrust limit f_max = K_T * omega_max^2 (7.07 N for the iris)."""
        return self.k_thrust_n_per_rad2_s2 * self.max_rotor_speed_rad_s ** 2

    @property
    def hover_thrust_n(self) -> float:
        """Collective thrust that balances gravity, m * g."""
        return self.mass_kg * self.gravity_m_s2


def _gain(default: float, px4: str) -> float:
    return field(default=default, metadata={"px4": px4})


@dataclass(frozen=True)
class ControlGains:
    """Gains and limits of the cascaded controller, one set per vehicle (the fleet holds arrays).

    Tuned for the iris (see tests/vehicle_sim/test_control.py for the step-response requirements they meet):
    faster position/velocity loops than PX4's defaults (a 2 m step settles in under 3 s), attitude
    and rate loops kept well above them in bandwidth.
    """

    # ---- position loop: P on position error -> velocity setpoint (+ feed-forward)
    xy_pos_p_per_s: float = _gain(1.8, "MPC_XY_P")
    """Horizontal position gain, (m/s)/m. PX4 default 0.95."""
    z_pos_p_per_s: float = _gain(1.8, "MPC_Z_P")
    """Vertical position gain, (m/s)/m. PX4 default 1.0."""
    xy_vel_max_m_s: float = _gain(12.0, "MPC_XY_VEL_MAX")
    """Horizontal speed limit of the velocity setpoint."""
    z_vel_max_up_m_s: float = _gain(3.0, "MPC_Z_VEL_MAX_UP")
    """Climb-rate limit."""
    z_vel_max_dn_m_s: float = _gain(1.5, "MPC_Z_VEL_MAX_DN")
    """Descent-rate limit."""

    # ---- velocity loop: PID -> acceleration setpoint (+ feed-forward)
    xy_vel_p_per_s: float = _gain(5.0, "MPC_XY_VEL_P_ACC")
    """Horizontal velocity P, (m/s^2)/(m/s). PX4 default 1.8."""
    xy_vel_i_per_s2: float = _gain(0.4, "MPC_XY_VEL_I_ACC")
    """Horizontal velocity I, (m/s^2)/m."""
    xy_vel_d: float = _gain(0.2, "MPC_XY_VEL_D_ACC")
    """Horizontal velocity D on the measured acceleration, (m/s^2)/(m/s^2)."""
    z_vel_p_per_s: float = _gain(5.0, "MPC_Z_VEL_P_ACC")
    """Vertical velocity P, (m/s^2)/(m/s). PX4 default 4.0."""
    z_vel_i_per_s2: float = _gain(2.0, "MPC_Z_VEL_I_ACC")
    """Vertical velocity I, (m/s^2)/m."""
    z_vel_d: float = _gain(0.0, "MPC_Z_VEL_D_ACC")
    """Vertical velocity D on the measured acceleration."""
    acc_hor_max_m_s2: float = _gain(5.0, "MPC_ACC_HOR_MAX")
    """Horizontal acceleration limit of the acceleration setpoint."""

    # ---- acceleration -> thrust vector and attitude setpoint
    tilt_max_air_deg: float = _gain(45.0, "MPC_TILTMAX_AIR")
    """Maximum tilt of the thrust vector setpoint from vertical."""
    thr_min: float = _gain(0.12, "MPC_THR_MIN")
    """Minimum collective thrust, as a fraction of the four rotors' maximum (keeps attitude authority
    in fast descents)."""
    thr_max: float = _gain(1.0, "MPC_THR_MAX")
    """Maximum collective thrust, as a fraction of the four rotors' maximum."""
    thr_xy_margin: float = _gain(0.3, "MPC_THR_XY_MARG")
    """Horizontal thrust kept in reserve when vertical thrust saturates (fraction of the maximum)."""

    # ---- attitude loop: P on the attitude error -> body-rate setpoint
    roll_p_per_s: float = _gain(8.0, "MC_ROLL_P")
    """Roll attitude gain, (rad/s)/rad. PX4 default 6.5."""
    pitch_p_per_s: float = _gain(8.0, "MC_PITCH_P")
    """Pitch attitude gain, (rad/s)/rad."""
    yaw_p_per_s: float = _gain(2.8, "MC_YAW_P")
    """Yaw attitude gain, (rad/s)/rad."""
    yaw_weight: float = _gain(0.4, "MC_YAW_WEIGHT")
    """How much of the yaw error is corrected together with the tilt error (PX4 reduced attitude
    control): yaw is de-prioritised against roll/pitch; the yaw gain is divided by it to compensate."""
    roll_rate_max_deg_s: float = _gain(220.0, "MC_ROLLRATE_MAX")
    """Roll-rate setpoint limit."""
    pitch_rate_max_deg_s: float = _gain(220.0, "MC_PITCHRATE_MAX")
    """Pitch-rate setpoint limit."""
    yaw_rate_max_deg_s: float = _gain(200.0, "MC_YAWRATE_MAX")
    """Yaw-rate setpoint limit."""

    # ---- rate loop: PID -> angular acceleration -> torque (+ gyroscopic compensation)
    roll_rate_p_per_s: float = _gain(30.0, "MC_ROLLRATE_P")
    """Roll-rate P, (rad/s^2)/(rad/s)."""
    roll_rate_i_per_s2: float = _gain(5.0, "MC_ROLLRATE_I")
    """Roll-rate I, (rad/s^2)/rad."""
    roll_rate_d: float = _gain(0.15, "MC_ROLLRATE_D")
    """Roll-rate D on the measured angular acceleration, (rad/s^2)/(rad/s^2)."""
    pitch_rate_p_per_s: float = _gain(30.0, "MC_PITCHRATE_P")
    """Pitch-rate P."""
    pitch_rate_i_per_s2: float = _gain(5.0, "MC_PITCHRATE_I")
    """Pitch-rate I."""
    pitch_rate_d: float = _gain(0.15, "MC_PITCHRATE_D")
    """Pitch-rate D."""
    yaw_rate_p_per_s: float = _gain(10.0, "MC_YAWRATE_P")
    """Yaw-rate P."""
    yaw_rate_i_per_s2: float = _gain(1.0, "MC_YAWRATE_I")
    """Yaw-rate I."""
    yaw_rate_d: float = _gain(0.0, "MC_YAWRATE_D")
    """Yaw-rate D."""
    roll_rate_int_lim_rad_s2: float = _gain(10.0, "MC_RR_INT_LIM")
    """Limit of the roll-rate integrator's angular acceleration."""
    pitch_rate_int_lim_rad_s2: float = _gain(10.0, "MC_PR_INT_LIM")
    """Limit of the pitch-rate integrator's angular acceleration."""
    yaw_rate_int_lim_rad_s2: float = _gain(5.0, "MC_YR_INT_LIM")
    """Limit of the yaw-rate integrator's angular acceleration."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"ControlGains.{f.name} ({f.metadata['px4']}) must be >= 0 and finite, "
                                 f"got {value!r}")
        if not 0 < self.tilt_max_air_deg < 90:
            raise ValueError(f"ControlGains.tilt_max_air_deg (MPC_TILTMAX_AIR) must be in (0, 90) deg, "
                             f"got {self.tilt_max_air_deg!r}")

    @classmethod
    def px4_names(cls) -> dict[str, str]:
        """PX4 parameter name -> field name, e.g. {"MPC_XY_P": "xy_pos_p_per_s", ...}."""
        return {f.metadata["px4"]: f.name for f in fields(cls)}

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
