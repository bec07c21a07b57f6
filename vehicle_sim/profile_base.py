"""What the PX4 and ArduPilot profiles share: controller-gain parameters and telemetry defaults."""
from __future__ import annotations

from protocol.codec import mavlink
from protocol.params import REAL32, ParamSpec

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
