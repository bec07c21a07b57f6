"""Hostile MAVLink datagrams for the fuzzer (tools/fuzz/run.py): seeded generators of valid messages of
every type the vehicle and the ground station handle, and the mutations applied to their frames.

Everything random comes from one `numpy.random.Generator`. A datagram is built from one to four
frames taken from a pool of freshly packed base messages (packing is the slow part, so a slot of
the pool is repacked with probability `fresh`), each frame mutated zero to three times; then, for a
fraction `p_fix_crc` of the datagrams, every frame's checksum is recomputed with the crc_extra of
the message id the frame *claims* (after mutation) so that the mutant gets past the CRC check.
Whether a datagram really holds a frame with a valid checksum is checked independently afterwards
(`crc_valid_frames`), which is what the reported fraction counts.
"""
from __future__ import annotations

import bisect
import struct

import numpy as np

from protocol.codec import mavlink, new_mav

# Float values that break naive handling: non-finite, absurd, denormal, signed zero, float32 max.
SPECIAL_F32 = (float("nan"), float("inf"), float("-inf"), 1e30, -1e30, 3.4e38, -3.4e38, 1e-45, -0.0, 0.0)
KNOWN_IDS = tuple(sorted(mavlink.mavlink_map))
CRC_EXTRA = {msg_id: cls.crc_extra for msg_id, cls in mavlink.mavlink_map.items()}

# Commands the simulated autopilot handles itself or through its stream table.
VEHICLE_COMMANDS = (
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND,
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
)
SETPOINT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                   mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_LOCAL_FRD,
                   mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
TYPE_MASKS = (0x0DF8, 0x0DC7, 0x0DC0, 0x09F8, 0x05F8, 0x0000, 0x0FFF, 0xFFFF, 0x0200)
PARAM_NAMES = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "COM_DL_LOSS_T", "NAV_DLL_ACT", "COM_FAIL_ACT_T",
               "COM_DISARM_LAND", "MIS_TAKEOFF_ALT", "MPC_XY_P", "FS_GCS_ENABLE", "GUID_TIMEOUT", "DISARM_DELAY")
STREAM_IDS = (0, 1, 30, 32, 33, 148, 242, 245, 85, 46, 999, 2 ** 24 - 1)


class FastRandom:
    """Scalar draws from a seeded `numpy.random.Generator`, taken in blocks: one numpy call per
    scalar costs about a microsecond, which would dominate the fuzzer's loop."""

    BLOCK = 8192

    def __init__(self, generator: np.random.Generator) -> None:
        self.generator = generator
        self._u: list[float] = []
        self._n: list[float] = []
        self._b = b""
        self._bi = 0

    def random(self) -> float:
        if not self._u:
            self._u = self.generator.random(self.BLOCK).tolist()
        return self._u.pop()

    def normal(self, mean: float = 0.0, sd: float = 1.0) -> float:
        if not self._n:
            self._n = self.generator.standard_normal(self.BLOCK).tolist()
        return mean + sd * self._n.pop()

    def below(self, n: int) -> int:
        """Uniform integer in [0, n) (n up to 2**64)."""
        if n <= 1 << 52:
            return min(n - 1, int(self.random() * n))
        return int.from_bytes(self.bytes(8), "little") % n

    def choice(self, seq):
        return seq[self.below(len(seq))]

    def bytes(self, n: int) -> bytes:
        if self._bi + n > len(self._b):
            self._b = self.generator.bytes(max(65536, n))
            self._bi = 0
        out = self._b[self._bi:self._bi + n]
        self._bi += n
        return out


class Values:
    """Field values: plausible ones near a given point, and hostile ones."""

    def __init__(self, rng: FastRandom) -> None:
        self.rng = rng

    def f32(self, near: float = 0.0, scale: float = 5.0) -> float:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(SPECIAL_F32)
        if r < 0.8:
            return _f32(near + self.rng.normal(0.0, scale))
        return _f32(self.rng.normal(0.0, 10.0 ** self.rng.below(8)))

    def u(self, bits: int) -> int:
        r = self.rng.random()
        if r < 0.2:
            return 0
        if r < 0.35:
            return (1 << bits) - 1
        return self.rng.below(1 << bits)

    def i(self, bits: int) -> int:
        return self.u(bits) - (1 << (bits - 1))

    def pick(self, seq):
        return self.rng.choice(seq)

    def text(self, size: int) -> bytes:
        if self.rng.random() < 0.5:
            return self.rng.bytes(self.rng.below(size + 1))
        return b"fuzz " * (size // 5)


class Generator:
    """Base messages and the (sysid, compid) they claim to come from.

    `victim_sysid` is the system under attack, `peer_sysids` the systems it genuinely talks to
    (the ground station for a vehicle), which the hostile frames also claim to be; `protected`
    sysids are never claimed (see DatagramFactory)."""

    def __init__(self, rng: FastRandom, victim_sysid: int, peer_sysids: tuple[int, ...],
                 kinds: str = "vehicle", near_ned=(0.0, 0.0, -5.0), protected: tuple[int, ...] = ()) -> None:
        self.rng = rng
        self.v = Values(rng)
        self.victim = victim_sysid
        self.peers = peer_sysids
        self.near = near_ned
        self.mav = new_mav(1, 1)
        self.protected = frozenset(protected)
        self.free_sysids = [s for s in range(1, 256) if s not in self.protected]
        own = _VEHICLE_SIDE if kinds == "vehicle" else _GCS_SIDE
        other = _GCS_SIDE if kinds == "vehicle" else _VEHICLE_SIDE
        # Mostly what this side handles, some of what the other side handles (type confusion).
        self.builders = [(b, w * 4) for b, w in own] + list(other)
        weights = np.array([w for _, w in self.builders], float)
        self.cum = np.cumsum(weights / weights.sum()).tolist()
        self.generator_errors = 0

    def target(self) -> int:
        r = self.rng.random()
        return self.victim if r < 0.55 else 0 if r < 0.7 else self.rng.below(256)

    def source(self) -> tuple[int, int]:
        r = self.rng.random()
        if r < 0.1:
            sysid = self.victim
        elif r < 0.2:
            sysid = 0
        elif r < 0.35 and self.peers:
            sysid = self.v.pick(self.peers)
        else:
            sysid = self.v.pick(self.free_sysids)
        r = self.rng.random()
        compid = 1 if r < 0.5 else 190 if r < 0.65 else 0 if r < 0.75 else self.rng.below(256)
        return sysid, compid

    def message(self):
        k = bisect.bisect_right(self.cum, self.rng.random())
        return self.builders[min(k, len(self.builders) - 1)][0](self)

    def frame(self) -> bytes:
        """One packed base frame (MAVLink 2, now and then MAVLink 1)."""
        msg = self.message()
        mav = self.mav
        mav.srcSystem, mav.srcComponent = self.source()
        mav.seq = self.rng.below(256)
        try:
            return msg.pack(mav, force_mavlink1=self.rng.random() < 0.04 and msg.id < 256)
        except (struct.error, OverflowError, ValueError):
            self.generator_errors += 1  # a value this generator should not produce: a tool bug
            return mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav)


# ---------------------------------------------------------------------- vehicle-side messages
def _command_params(g: Generator, command: int) -> list[float]:
    v = g.v
    p = [v.f32(0.0, 2.0) for _ in range(7)]
    r = g.rng.random()
    if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                   mavlink.MAV_CMD_GET_MESSAGE_INTERVAL) and r < 0.6:
        p[0] = float(v.pick(STREAM_IDS))
        p[1] = v.pick((-1.0, 0.0, 1.0, 1e5, 1e6, float("nan"), -1e30))
    elif command == mavlink.MAV_CMD_DO_SET_MODE and r < 0.7:
        p[0] = v.pick((1.0, 0.0, 129.0, 217.0, float("nan")))
        p[1] = float(g.rng.below(12))
        p[2] = float(g.rng.below(10))
    elif command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and r < 0.7:
        p[0] = v.pick((0.0, 1.0, 0.4, 0.6, float("nan"), float("inf")))
        p[1] = v.pick((0.0, 21196.0, float("nan"), float("-inf"), 1e30))
    return p


def _command_long(g: Generator):
    command = g.v.pick(VEHICLE_COMMANDS) if g.rng.random() < 0.85 else g.v.u(16)
    return mavlink.MAVLink_command_long_message(g.target(), g.v.pick((1, 0, 190, g.v.u(8))), command,
                                                g.v.u(8), *_command_params(g, command))


def _command_int(g: Generator):
    command = g.v.pick(VEHICLE_COMMANDS) if g.rng.random() < 0.85 else g.v.u(16)
    p = _command_params(g, command)
    return mavlink.MAVLink_command_int_message(g.target(), g.v.pick((1, 0, g.v.u(8))), g.v.u(8), command,
                                               g.v.u(8), g.v.u(8), p[0], p[1], p[2], p[3], g.v.i(32), g.v.i(32),
                                               p[6])


def _setpoint_local(g: Generator):
    v, (n, e, d) = g.v, g.near
    frame = mavlink.MAV_FRAME_LOCAL_NED if g.rng.random() < 0.6 else (
        v.pick(SETPOINT_FRAMES) if g.rng.random() < 0.7 else v.u(8))
    mask = v.pick(TYPE_MASKS) if g.rng.random() < 0.8 else v.u(16)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        v.u(32), g.target(), v.pick((1, 0, v.u(8))), frame, mask, v.f32(n), v.f32(e), v.f32(d),
        v.f32(0, 1), v.f32(0, 1), v.f32(0, 1), v.f32(0, 1), v.f32(0, 1), v.f32(0, 1), v.f32(0, 1), v.f32(0, 0.3))


def _setpoint_global(g: Generator):
    v = g.v
    return mavlink.MAVLink_set_position_target_global_int_message(
        v.u(32), g.target(), v.pick((1, 0)), v.pick(SETPOINT_FRAMES), v.pick(TYPE_MASKS), v.i(32), v.i(32),
        v.f32(10), v.f32(), v.f32(), v.f32(), v.f32(), v.f32(), v.f32(), v.f32(), v.f32())


def _param_set(g: Generator):
    v = g.v
    name = v.pick(PARAM_NAMES).encode() if g.rng.random() < 0.7 else v.text(16)[:16]
    value = v.f32(1.0, 3.0)
    return mavlink.MAVLink_param_set_message(g.target(), v.pick((1, 0)), name, value, v.pick((6, 9, v.u(8))))


def _param_request_read(g: Generator):
    v = g.v
    name = v.pick(PARAM_NAMES).encode() if g.rng.random() < 0.5 else v.text(16)[:16]
    return mavlink.MAVLink_param_request_read_message(g.target(), v.pick((1, 0)), name,
                                                      v.pick((-1, 0, 3, 200, -32768, 32767)))


def _param_request_list(g: Generator):
    return mavlink.MAVLink_param_request_list_message(g.target(), g.v.pick((1, 0)))


def _set_mode(g: Generator):
    v = g.v
    custom = v.pick((6 << 16, (4 << 16) | (3 << 24), (4 << 16) | (6 << 24), 4, 9, 6, 0)) \
        if g.rng.random() < 0.6 else v.u(32)
    return mavlink.MAVLink_set_mode_message(g.target(), v.pick((1, 0, 129, 217, v.u(8))), custom)


def _heartbeat(g: Generator):
    v = g.v
    mav_type = v.pick((mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_QUADROTOR, v.u(8)))
    autopilot = v.pick((mavlink.MAV_AUTOPILOT_PX4, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        mavlink.MAV_AUTOPILOT_INVALID, v.u(8)))
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, v.u(8), v.u(32), v.u(8), v.pick((3, v.u(8))))


def _timesync(g: Generator):
    v = g.v
    return mavlink.MAVLink_timesync_message(v.pick((0, v.i(64))), v.i(64))


def _request_data_stream(g: Generator):
    v = g.v
    return mavlink.MAVLink_request_data_stream_message(g.target(), v.pick((1, 0)), v.u(8), v.u(16), v.u(8))


# ---------------------------------------------------------------------- GCS-side (telemetry) messages
def _local_position(g: Generator):
    v, (n, e, d) = g.v, g.near
    return mavlink.MAVLink_local_position_ned_message(v.u(32), v.f32(n), v.f32(e), v.f32(d), v.f32(0, 1),
                                                      v.f32(0, 1), v.f32(0, 1))


def _attitude(g: Generator):
    v = g.v
    return mavlink.MAVLink_attitude_message(v.u(32), v.f32(0, 0.2), v.f32(0, 0.2), v.f32(0, 2), v.f32(0, 1),
                                            v.f32(0, 1), v.f32(0, 1))


def _global_position(g: Generator):
    v = g.v
    lat = v.pick((473977420, 900000000, -900000001, v.i(32)))
    lon = v.pick((85455940, 1800000000, v.i(32)))
    return mavlink.MAVLink_global_position_int_message(v.u(32), lat, lon, v.i(32), v.i(32), v.i(16), v.i(16),
                                                       v.i(16), v.u(16))


def _home_position(g: Generator):
    v = g.v
    return mavlink.MAVLink_home_position_message(
        v.pick((473977420, v.i(32))), v.pick((85455940, v.i(32))), v.i(32), v.f32(0, 1), v.f32(0, 1), v.f32(0, 1),
        [v.f32(1, 0.1), v.f32(0, 0.1), v.f32(0, 0.1), v.f32(0, 0.1)], v.f32(), v.f32(), v.f32(), v.u(64))


def _gps_origin(g: Generator):
    v = g.v
    return mavlink.MAVLink_gps_global_origin_message(v.pick((473977420, v.i(32))), v.pick((85455940, v.i(32))),
                                                     v.i(32), v.u(64))


def _extended_sys_state(g: Generator):
    return mavlink.MAVLink_extended_sys_state_message(g.v.u(8), g.v.pick((0, 1, 2, 3, 4, g.v.u(8))))


def _statustext(g: Generator):
    v = g.v
    return mavlink.MAVLink_statustext_message(v.u(8), v.text(50)[:50], v.u(16), v.u(8))


def _command_ack(g: Generator):
    v = g.v
    return mavlink.MAVLink_command_ack_message(v.pick(VEHICLE_COMMANDS + (v.u(16),)), v.u(8), v.u(8), v.i(32),
                                               g.target(), v.pick((190, 0, v.u(8))))


def _sys_status(g: Generator):
    v = g.v
    return mavlink.MAVLink_sys_status_message(v.u(32), v.u(32), v.u(32), v.u(16), v.u(16), v.i(16), v.i(8),
                                              v.u(16), v.u(16), v.u(16), v.u(16), v.u(16), v.u(16))


def _position_target(g: Generator):
    v = g.v
    return mavlink.MAVLink_position_target_local_ned_message(v.u(32), v.u(8), v.u(16), *(v.f32() for _ in range(11)))


def _param_value(g: Generator):
    v = g.v
    return mavlink.MAVLink_param_value_message(v.text(16)[:16], v.f32(), v.u(8), v.u(16), v.u(16))


def _autopilot_version(g: Generator):
    v = g.v
    return mavlink.MAVLink_autopilot_version_message(v.u(64), v.u(32), v.u(32), v.u(32), v.u(32), b"\0" * 8,
                                                     b"\0" * 8, b"\0" * 8, v.u(16), v.u(16), v.u(64))


def _message_interval(g: Generator):
    return mavlink.MAVLink_message_interval_message(g.v.u(16), g.v.i(32))


_VEHICLE_SIDE = [(_command_long, 6), (_command_int, 3), (_setpoint_local, 6), (_setpoint_global, 1),
                 (_param_set, 2), (_param_request_read, 1), (_param_request_list, 0.2), (_set_mode, 2),
                 (_heartbeat, 2), (_timesync, 1), (_request_data_stream, 1)]
_GCS_SIDE = [(_heartbeat, 3), (_local_position, 6), (_attitude, 3), (_global_position, 2), (_home_position, 2),
             (_gps_origin, 1), (_extended_sys_state, 1), (_statustext, 2), (_command_ack, 2), (_sys_status, 1),
             (_position_target, 1), (_param_value, 1), (_autopilot_version, 0.5), (_message_interval, 0.5),
             (_timesync, 1)]


# ---------------------------------------------------------------------- mutations
def _layout(frame) -> tuple[int, int, int]:
    """(header length, claimed payload length, claimed message id) of a v1 or v2 frame."""
    if frame[0] == 0xFD and len(frame) >= 10:
        return 10, frame[1], frame[7] | (frame[8] << 8) | (frame[9] << 16)
    if len(frame) >= 6:
        return 6, frame[1], frame[5]
    return 0, 0, -1


def _x25(data: bytes) -> int:
    return mavlink.x25crc(data).crc


def fix_crc(frame: bytearray, rng: FastRandom) -> bytearray:
    """The frame rebuilt to its claimed length (payload cut or padded with random bytes) with a
    checksum valid for its claimed message id (a random crc_extra for an unknown id) and, if it
    claims to be signed, a 13-byte (random) signature block."""
    header, length, msg_id = _layout(frame)
    if header == 0:
        return frame
    payload = bytes(frame[header:header + length])
    if len(payload) < length:
        payload += rng.bytes(length - len(payload))
    body = bytes(frame[1:header]) + payload
    extra = CRC_EXTRA.get(msg_id)
    if extra is None:
        extra = rng.below(256)
    out = bytearray(frame[:1]) + body + struct.pack("<H", _x25(body + bytes((extra,))))
    if header == 10 and frame[2] & 1:
        out += rng.bytes(13)
    return out


def crc_valid(data: bytes, start: int) -> bool:
    """Whether the frame claimed at data[start] is complete and its checksum is right for its msgid."""
    header, length, msg_id = _layout(data[start:start + 10])
    end = start + header + length + 2
    extra = CRC_EXTRA.get(msg_id)
    if header == 0 or extra is None or end > len(data):
        return False
    return _x25(data[start + 1:end - 2] + bytes((extra,))) == data[end - 2] | (data[end - 1] << 8)


MUTATIONS = ("bit_flip", "byte_sub", "length_byte", "resize", "incompat", "header", "msgid", "special_float")


def mutate(frame: bytearray, rng: FastRandom, counts: dict) -> bytearray:
    kind = rng.choice(MUTATIONS)
    counts[kind] = counts.get(kind, 0) + 1
    n = len(frame)
    v2 = frame[0] == 0xFD
    if kind == "bit_flip":
        i = rng.below(n)
        frame[i] ^= 1 << rng.below(8)
    elif kind == "byte_sub":
        frame[rng.below(n)] = rng.below(256)
    elif kind == "length_byte":  # the bytes stay: an inflated or shrunk length byte
        frame[1] = rng.choice((0, 1, frame[1] + 1, frame[1] + 3, 200, 255, rng.below(256))) & 0xFF
    elif kind == "resize":  # the frame really shrinks or grows (truncated / padded payload, fixed later)
        header = 10 if v2 else 6
        length = rng.choice((0, 1, max(0, frame[1] - 1), frame[1] // 2, frame[1] + 4, rng.below(256)))
        frame[1] = min(255, length)
        del frame[header + frame[1]:]
    elif kind == "incompat" and v2:
        frame[2] = rng.choice((1, 2, 0x80, 0xFF, rng.below(256)))
    elif kind == "header":
        i = (3 if v2 else 2) + rng.below(4 if v2 else 3)  # compat flags, seq, sysid, compid
        frame[i] = rng.choice((0, 1, 255, rng.below(256)))
    elif kind == "msgid":  # claim another known message (type confusion) or an unknown one
        new_id = rng.choice(KNOWN_IDS) if rng.random() < 0.85 else rng.below(1 << 24)
        if v2:
            frame[7:10] = new_id.to_bytes(3, "little")
        else:
            frame[5] = new_id & 0xFF
    elif kind == "special_float":
        header = 10 if v2 else 6
        slots = (n - header - 2) // 4  # 4-byte slots before the checksum (floats are 4-aligned)
        if slots > 0:
            i = header + 4 * rng.below(slots)
            frame[i:i + 4] = struct.pack("<f", rng.choice(SPECIAL_F32))
    return frame


class DatagramFactory:
    """Builds hostile datagrams; keeps the counts the report shows."""

    def __init__(self, gen: Generator, rng: FastRandom, p_fix_crc: float = 0.65, pool_size: int = 2048,
                 fresh: float = 0.15) -> None:
        self.gen = gen
        self.rng = rng
        self.p_fix_crc = p_fix_crc
        self.fresh = fresh
        self.pool = [gen.frame() for _ in range(pool_size)]
        self.mutations: dict[str, int] = {}
        self.datagrams = 0
        self.crc_valid_datagrams = 0
        self.frames = 0
        self.crc_valid_frames = 0

    def _unprotect(self, frame: bytearray) -> None:
        """A mutation may have made the frame claim a protected sysid: give it another one."""
        i = 5 if frame[0] == 0xFD else 3
        if len(frame) > i and frame[i] in self.gen.protected:
            frame[i] = self.gen.v.pick(self.gen.free_sysids)

    def _base(self) -> bytearray:
        k = self.rng.below(len(self.pool))
        if self.rng.random() < self.fresh:
            self.pool[k] = self.gen.frame()
        return bytearray(self.pool[k])

    def datagram(self) -> bytes:
        rng = self.rng
        self.datagrams += 1
        r = rng.random()
        if r < 0.02:
            data = rng.bytes(rng.below(300))
            starts: list[int] = []
        elif r < 0.025:
            data, starts = b"", []
        else:
            count = 1 if rng.random() < 0.7 else 2 + rng.below(3)
            fix = rng.random() < self.p_fix_crc
            parts, starts, pos = [], [], 0
            for _ in range(count):
                frame = self._base()
                for _ in range(rng.choice((0, 1, 1, 1, 2, 2, 3))):
                    frame = mutate(frame, rng, self.mutations)
                if self.gen.protected:
                    self._unprotect(frame)
                if fix:
                    frame = fix_crc(frame, rng)
                if rng.random() < 0.1:  # garbage between frames
                    junk = rng.bytes(1 + rng.below(11))
                    parts.append(junk)
                    pos += len(junk)
                starts.append(pos)
                parts.append(bytes(frame))
                pos += len(frame)
            data = b"".join(parts)
            if rng.random() < 0.08:  # the datagram itself is cut short
                self.mutations["truncate_datagram"] = self.mutations.get("truncate_datagram", 0) + 1
                data = data[:rng.below(len(data) + 1)]
        valid = sum(1 for s in starts if s < len(data) and crc_valid(data, s))
        self.frames += len(starts)
        self.crc_valid_frames += valid
        self.crc_valid_datagrams += valid > 0
        return data

    @property
    def crc_valid_fraction(self) -> float:
        return self.crc_valid_datagrams / self.datagrams if self.datagrams else 0.0


def _f32(x: float) -> float:
    """x rounded to float32 (what the wire carries), saturating instead of overflowing."""
    return struct.unpack("<f", struct.pack("<f", max(-3.4e38, min(3.4e38, x))))[0]
