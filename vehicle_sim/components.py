"""The other MAVLink components a real vehicle carries: a camera, a gimbal, a companion computer.

Each is a component of the vehicle's system (the vehicle's sysid, its own compid and sequence
numbers) that sends its own HEARTBEAT at 1 Hz (MAV_AUTOPILOT_INVALID, its own MAV_TYPE, base_mode
0); the gimbal also streams GIMBAL_DEVICE_ATTITUDE_STATUS. Their frames leave through the vehicle's
link, forwarded by the autopilot as ArduPilot's MAVLink routing and PX4's forwarding do, so a ground
station hears them from the autopilot's address. With signing on they sign with the vehicle's link
id (their own stream: the compid differs).

They are there to be in the way: a ground station that takes a camera's HEARTBEAT for the vehicle's
reads "disarmed, mode 0" once a second.
"""
from __future__ import annotations

from typing import Callable, Mapping

from protocol import fastcodec
from protocol.codec import mavlink, new_mav
from protocol.components import KINDS
from protocol.streams import StreamTable

HEARTBEAT_PERIOD_S = 1.0
GIMBAL_STATUS_PERIOD_S = 0.1  # a MAVLink gimbal device reports its attitude at about 10 Hz


class SimComponent:
    """One component of vehicle `system_id`. `poll(now)` returns the frames due (packed and signed;
    `layouts`: the codec choice of the vehicle's endpoint, fastcodec.layouts_for)."""

    def __init__(self, kind: str, system_id: int, now: float, sign: Callable[[bytes], bytes] | None = None,
                 layouts: Mapping = fastcodec.LAYOUTS) -> None:
        self.kind = KINDS[kind]
        self.name = kind
        self._mav = new_mav(system_id, self.kind.compid)
        self._sign = sign
        self._layouts = layouts
        self._boot_s = now
        self.streams = StreamTable()
        self.streams.register(mavlink.MAVLINK_MSG_ID_HEARTBEAT, self._heartbeat, HEARTBEAT_PERIOD_S, now)
        if kind == "gimbal":
            self.streams.register(mavlink.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS, self._gimbal_status,
                                  GIMBAL_STATUS_PERIOD_S, now)
        self.frames_sent = 0

    def next_deadline(self) -> float | None:
        return self.streams.next_deadline()

    def poll(self, now: float) -> list[bytes]:
        frames = []
        for stream in self.streams.due(now):
            data = fastcodec.pack(stream.provider(now), self._mav, self._layouts)
            if self._sign is not None:
                data = self._sign(data)
            self._mav.seq = (self._mav.seq + 1) & 0xFF
            frames.append(data)
        self.frames_sent += len(frames)
        return frames

    def _heartbeat(self, now: float):
        return mavlink.MAVLink_heartbeat_message(self.kind.mav_type, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 mavlink.MAV_STATE_ACTIVE, 3)

    def _gimbal_status(self, now: float):
        # Stabilised and pointing ahead (roll and pitch locked level, yaw following the vehicle).
        return mavlink.MAVLink_gimbal_device_attitude_status_message(
            0, 0, int((now - self._boot_s) * 1000) & 0xFFFFFFFF, _GIMBAL_FLAGS, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0,
            0.0, 0.0, 0)


_GIMBAL_FLAGS = mavlink.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
