"""UDP port layout of a fleet, shared by the simulator and the ground station.

Vehicle i (0-based) is MAVLink system i + 1, component 1. For i < 40 the ports are PX4 SITL's:
the vehicle listens on 14580 + i and sends to 14540 + i, where the ground station listens. PX4's
two ranges collide from i = 40 on (14540 + 40 = 14580), so vehicles 40..254 use two ranges of
their own, clear of each other, of PX4's and of Linux's ephemeral ports (32768-60999):

    ground station side: 20000 + i        vehicle side: 30000 + i

A shared link (QGroundControl style) carries every sysid on one port instead, 14550 by default.
Over TCP, as ArduPilot SITL's instance i serves its SERIAL0: vehicle i listens on 5760 + 10 i.
"""
from __future__ import annotations

MAX_VEHICLES = 254  # sysids 1..254; 255 is the ground station
PX4_RANGE = 40
SHARED_LINK_PORT = 14550
SITL_TCP_PORT, SITL_TCP_STRIDE = 5760, 10


def _check(index: int) -> None:
    if not 0 <= index < MAX_VEHICLES:
        raise ValueError(f"vehicle index must be 0..{MAX_VEHICLES - 1}, got {index}")


def system_id(index: int) -> int:
    _check(index)
    return index + 1


def gcs_port(index: int) -> int:
    """Where the ground station listens for vehicle `index` (the vehicle sends here)."""
    _check(index)
    return 14540 + index if index < PX4_RANGE else 20000 + index


def vehicle_port(index: int) -> int:
    """Where vehicle `index` listens (its API/offboard link)."""
    _check(index)
    return 14580 + index if index < PX4_RANGE else 30000 + index


def tcp_port(index: int, base: int = SITL_TCP_PORT) -> int:
    """Where vehicle `index` serves TCP (ArduPilot SITL: 5760 + 10 i)."""
    _check(index)
    return base + SITL_TCP_STRIDE * index


# Distributed mode (an onboard formation companion per vehicle, an inter-vehicle mesh). Clear of
# every range above and of the ephemeral ports:
#     companion i's link to its autopilot: 24000 + i (it sends to the autopilot's vehicle_port(i))
#     companion i's mesh radio:            25000 + i
#     the mesh relay (the radio medium):   26000; the ground station's mesh radio: 26001
#     vehicle i's onboard link (its second MAVLink instance, where the companion sends): 14280 + i
# The onboard port is PX4 SITL's (px4-rc.mavlink: `mavlink start -u $((14280+px4_instance)) -m onboard`,
# its onboard payload link); 14280..14533 for every index stays below the ground station's 14540.
ONBOARD_PORT = 14280
MESH_RELAY_PORT = 26000
GCS_MESH_PORT = 26001


def companion_port(index: int) -> int:
    """Where vehicle `index`'s formation companion listens on its link to the autopilot."""
    _check(index)
    return 24000 + index


def mesh_port(index: int) -> int:
    """Where vehicle `index`'s formation companion listens on the inter-vehicle mesh."""
    _check(index)
    return 25000 + index


def onboard_port(index: int) -> int:
    """Where vehicle `index` listens on its onboard link (its own MAVLink instance for the companion,
    with its own stream table; vehicle_sim.host.HostConfig.onboard_links)."""
    _check(index)
    return ONBOARD_PORT + index
