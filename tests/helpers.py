"""Small builders shared by the tests: real MAVLink bytes from pymavlink used as a codec."""
from __future__ import annotations

import asyncio
import functools
import socket

import pytest

from protocol.codec import mavlink, new_mav


class Sender:
    """Packs messages as system (sysid, compid) with its own sequence numbers."""

    def __init__(self, system_id: int = 1, component_id: int = 1) -> None:
        self.mav = new_mav(system_id, component_id)

    def pack(self, msg, mavlink1: bool = False) -> bytes:
        data = msg.pack(self.mav, force_mavlink1=mavlink1)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return data

    def heartbeat(self, **kw) -> bytes:
        return self.pack(heartbeat_msg(**kw))


def heartbeat_msg(mav_type: int = mavlink.MAV_TYPE_QUADROTOR, autopilot: int = mavlink.MAV_AUTOPILOT_PX4):
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, mavlink.MAV_STATE_STANDBY, 3)


def command_long_msg(target_system: int, command: int, *params: float, target_component: int = 0):
    p = list(params) + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, target_component, command, 0, *p)


def free_consecutive_ports(n: int, first: int = 36000) -> int:
    """A base port with n free consecutive UDP ports on 127.0.0.1 above it (tests of processes that
    take a base port and count up), searching from `first`."""
    for base in range(first, first + 4000, n):
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free ports")


def realtime_test(timeout_s: float = 8.0):
    """Run an `async def` test body on a fresh event loop, bounded by `timeout_s` of wall-clock time."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            async def bounded():
                try:
                    return await asyncio.wait_for(fn(*args, **kwargs), timeout_s)
                except TimeoutError:
                    pytest.fail(f"{fn.__name__} did not finish within {timeout_s} s")
            asyncio.run(bounded())
        return wrapper

    return decorate
