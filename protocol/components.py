"""Who speaks for a system: its autopilot, or one of its other components.

A MAVLink system is more than its autopilot. Cameras (compid 100), gimbals (154) and companion
computers (191) send HEARTBEATs of their own under the vehicle's sysid, and routers (ArduPilot's
MAVLink routing, mavlink-router on a companion) forward them to the ground station. The spec's
rule: a component that is not a flight controller says MAV_AUTOPILOT_INVALID in HEARTBEAT.autopilot,
and its MAV_TYPE names what it is. We also refuse the component types as autopilots whatever their
autopilot field says: some cameras and gimbals copy the flight controller's value there.
"""
from __future__ import annotations

from dataclasses import dataclass

from .codec import mavlink

# MAV_TYPE values that name a component or a ground station, never a vehicle.
_COMPONENT_TYPE_NAMES = ("GCS", "ANTENNA_TRACKER", "ONBOARD_CONTROLLER", "GIMBAL", "ADSB", "CAMERA",
                         "CHARGING_STATION", "FLARM", "SERVO", "ODID", "BATTERY", "PARACHUTE", "LOG", "OSD",
                         "IMU", "GPS", "WINCH", "ILLUMINATOR", "GRIPPER")
COMPONENT_TYPES = frozenset(getattr(mavlink, f"MAV_TYPE_{name}") for name in _COMPONENT_TYPE_NAMES
                            if hasattr(mavlink, f"MAV_TYPE_{name}"))


def is_autopilot(mav_type: int, autopilot: int) -> bool:
    """Whether a HEARTBEAT with these fields comes from a vehicle's flight controller."""
    return autopilot != mavlink.MAV_AUTOPILOT_INVALID and mav_type not in COMPONENT_TYPES


def type_name(mav_type: int) -> str:
    """'CAMERA' for MAV_TYPE_CAMERA; 'MAV_TYPE(n)' for a value the dialect does not know."""
    entry = mavlink.enums["MAV_TYPE"].get(mav_type)
    if entry is None or mav_type == mavlink.MAV_TYPE_ENUM_END:
        return f"MAV_TYPE({mav_type})"
    return entry.name.removeprefix("MAV_TYPE_")


@dataclass(frozen=True)
class ComponentKind:
    compid: int
    mav_type: int
    description: str


# The components a simulated vehicle can carry (by the names scenarios and vehicle-sim use).
KINDS = {
    "camera": ComponentKind(mavlink.MAV_COMP_ID_CAMERA, mavlink.MAV_TYPE_CAMERA, "camera (compid 100)"),
    "gimbal": ComponentKind(mavlink.MAV_COMP_ID_GIMBAL, mavlink.MAV_TYPE_GIMBAL, "gimbal (compid 154)"),
    "companion": ComponentKind(mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                               "companion computer (compid 191)"),
}


def parse_kinds(names, where: str = "components") -> tuple[str, ...]:
    """Validated component kinds, in the order given, each at most once."""
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{where}: expected a list of names ({', '.join(KINDS)}), got {names!r}")
    out = []
    for name in names:
        if name not in KINDS:
            raise ValueError(f"{where}: unknown component {name!r}; choose from {', '.join(KINDS)}")
        if name in out:
            raise ValueError(f"{where}: {name!r} given twice")
        out.append(name)
    return tuple(out)
