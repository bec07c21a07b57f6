"""Flight-mode encodings of the two autopilots we speak to (HEARTBEAT.custom_mode, mode commands).

PX4: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h); the mode is set with
MAV_CMD_DO_SET_MODE (param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main, param3 = sub).
ArduPilot Copter: custom_mode is the mode number; MAV_CMD_DO_SET_MODE param2 = that number.
"""
from __future__ import annotations

from .codec import mavlink

# PX4 main modes
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD, PX4_STABILIZED = 1, 2, 3, 4, 5, 6, 7
# PX4 AUTO sub modes
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6

PX4_MODE_NAMES = {
    (PX4_MANUAL, 0): "MANUAL", (PX4_ALTCTL, 0): "ALTCTL", (PX4_POSCTL, 0): "POSCTL", (PX4_ACRO, 0): "ACRO",
    (PX4_OFFBOARD, 0): "OFFBOARD", (PX4_STABILIZED, 0): "STABILIZED",
    (PX4_AUTO, PX4_AUTO_READY): "AUTO.READY", (PX4_AUTO, PX4_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (PX4_AUTO, PX4_AUTO_LOITER): "AUTO.LOITER", (PX4_AUTO, PX4_AUTO_MISSION): "AUTO.MISSION",
    (PX4_AUTO, PX4_AUTO_RTL): "AUTO.RTL", (PX4_AUTO, PX4_AUTO_LAND): "AUTO.LAND",
}
PX4_MODE_BY_NAME = {name: key for key, name in PX4_MODE_NAMES.items()}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    return (main_mode << 16) | (sub_mode << 24)


def px4_decode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(custom_mode: int) -> str:
    return PX4_MODE_NAMES.get(px4_decode(custom_mode), f"PX4({custom_mode:#x})")


# ArduPilot Copter mode numbers (the subset a ground station uses)
ARDUCOPTER_MODES = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
    9: "LAND", 16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
}
ARDUCOPTER_MODE_BY_NAME = {name: number for number, name in ARDUCOPTER_MODES.items()}


def mode_name(autopilot: int, custom_mode: int) -> str:
    """Human-readable mode from a HEARTBEAT's autopilot and custom_mode fields."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return px4_mode_name(custom_mode)
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUCOPTER_MODES.get(custom_mode, f"MODE({custom_mode})")
    return f"MODE({custom_mode})"
