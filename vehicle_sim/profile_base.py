"""What the PX4 and ArduPilot profiles share: controller-gain parameters, telemetry defaults, and
the hooks the autopilot core calls (each profile overrides what its autopilot does differently)."""
from __future__ import annotations

from protocol.codec import mavlink
from protocol.params import REAL32, ParamSpec

LANDED_CONFIRM_S = 0.3

# Telemetry streamed without being asked, per message id (Hz).
DEFAULT_RATES_HZ = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 5.0,
}

ACTIONS = ("hold", "land", "rtl", "terminate", "disarm")


class ProfileBase:
    update_period_s = 0.01  # the host's control tick (set by the host)
    landed_confirm_s = LANDED_CONFIRM_S  # ground contact this long before the land detector says landed
    armed_text = "Armed"

    def __init__(self, ap) -> None:
        self.ap = ap

    def p(self, name: str) -> float:
        """The vehicle's current value of parameter `name`."""
        return self.ap.params.values[name]  # the live dict (ParamServer updates it in place): no call chain

    # Controller gains are parameters too, under the names the profile's autopilot uses.
    def gain_param_names(self) -> dict[str, str]:
        """Parameter name -> ControlGains field."""
        from .params import ControlGains
        return ControlGains.px4_names()

    def gain_specs(self) -> list[ParamSpec]:
        fleet, i = self.ap.fleet, self.ap.i
        return [ParamSpec(name, REAL32, float(fleet.gains[field][i]), 0.0, 1e4, f"controller gain {field}")
                for name, field in self.gain_param_names().items()]

    def param_changed(self, name: str, value: float) -> None:
        field = self.gain_param_names().get(name)
        if field is not None:
            self.ap.fleet.set_gain(self.ap.i, field, value)

    def default_rates_hz(self) -> dict[int, float]:
        return dict(DEFAULT_RATES_HZ)

    def base_mode(self, guided: bool) -> int:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if guided:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if self.ap.armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def system_status(self) -> int:
        if self.ap.failsafe:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if self.ap.armed else mavlink.MAV_STATE_STANDBY

    def request_data_stream(self, stream_id: int, rate_hz: int, start: int, now: float) -> None:
        """Legacy REQUEST_DATA_STREAM; PX4 ignores it, ArduPilot overrides this."""

    # ------------------------------------------------------------------ hooks with common defaults
    def register_streams(self, now: float) -> None:
        """Streams of the profile's own (the core registered the common telemetry already)."""

    def disarmed_text(self, reason: str) -> str:
        return "Disarmed"

    def on_disarmed(self, now: float) -> None:
        """After any disarm (command, auto-disarm, failsafe)."""

    def is_gcs_heartbeat(self, m) -> bool:
        return m.type == mavlink.MAV_TYPE_GCS

    def command_target_refusal(self, cmd) -> int | None:
        """The MAV_RESULT for a command not addressed to this autopilot, None if it is."""
        return None

    def stream_command(self, cmd, now: float):
        """SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE: the result (None: not one)."""
        return self.ap.ep.handle_stream_command(cmd, now)

    def takeoff_ramp(self, elapsed_s: float) -> tuple[float, float]:
        """How far the takeoff target has risen `elapsed_s` after the climb started (m), and its
        rate (m/s): the profile's climb speed from the start."""
        speed = self.takeoff_speed_m_s()
        return speed * elapsed_s, speed

    def cmd_capabilities(self, cmd, now: float):
        self.ap._send(self.ap.autopilot_version(now), cmd.get_srcSystem())
        return mavlink.MAV_RESULT_ACCEPTED

    def landed_state(self, now: float) -> int:
        return self.ap.landed_state(now)

    def sends_position_target(self, now: float) -> bool:
        return True
