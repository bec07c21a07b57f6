"""SET_POSITION_TARGET_LOCAL_NED -> an offboard/guided setpoint, or the reason it is refused.

type_mask bits (1 = ignore): 0-2 position x y z, 3-5 velocity, 6-8 acceleration, 9 "acceleration
is force", 10 yaw, 11 yaw rate. Common masks: position 0x0DF8, velocity 0x0DC7, position+velocity
0x0DC0. Ignored components become NaN, PX4's convention for "not controlled at this level".

`parse_local_ned` reads the message as PX4's mavlink_receiver.cpp does (per-component masks; the
refusal texts are PX4's STATUSTEXTs), `parse_local_ned_ardupilot` as ArduCopter's
GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned (a vector counts as ignored if any
of its three bits is set). Both also refuse non-finite and absurd values (our guard, stricter than
either). `in_local_frame` turns a body or offset frame's setpoint into the vehicle's local NED frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from operator import attrgetter
from typing import Callable

import numpy as np

from protocol.codec import mavlink

MASK_POSITION = 0x0DF8
MASK_VELOCITY = 0x0DC7
MASK_POSITION_VELOCITY = 0x0DC0
_FORCE_BIT = 1 << 9
_ACCEL_BITS = 0x1C0
_YAW_BIT = 1 << 10
_YAW_RATE_BIT = 1 << 11

# Limits beyond which a setpoint is a mistake, not a request (a garbled or hostile message).
MAX_POSITION_M = 10_000.0
MAX_SPEED_M_S = 50.0
MAX_ACCEL_M_S2 = 50.0


@dataclass(frozen=True)
class Setpoint:
    pos_ned: np.ndarray  # (3,) local NED, NaN where ignored
    vel_ned: np.ndarray
    acc_ned: np.ndarray
    yaw_rad: float  # NaN: keep heading
    yaw_rate_rad_s: float  # NaN: none
    type_mask: int
    frame: int

    def __getattr__(self, name: str):
        # Only reached for an attribute not in the instance dict: the three vectors of a setpoint
        # parse_local_ned made, built from its nine floats the first time one is read (most
        # setpoints are only written into the fleet arrays, from the floats, and never read as arrays).
        values = self.__dict__.get("_values")
        if values is None or name not in ("pos_ned", "vel_ned", "acc_ned"):
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        vectors = np.array(values)  # one array, the three vectors are views of it
        self.__dict__.update(pos_ned=vectors[0:3], vel_ned=vectors[3:6], acc_ned=vectors[6:9])
        return self.__dict__[name]

    @property
    def values(self) -> list[float]:
        """pos_ned, vel_ned, acc_ned as nine floats (NaN where ignored); a list not to be modified."""
        values = self.__dict__.get("_values")
        if values is None:  # made with Setpoint(...): read the arrays each time (they may be changed)
            return self.pos_ned.tolist() + self.vel_ned.tolist() + self.acc_ned.tolist()
        return values

    @cached_property
    def has_position(self) -> bool:
        """Any position component controlled (asked every tick in ArduPilot GUIDED: computed once)."""
        return bool(np.isfinite(self.pos_ned).any())

    @property
    def kind(self) -> str:
        p, v = self.has_position, np.isfinite(self.vel_ned).any()
        return "position+velocity" if p and v else "position" if p else "velocity" if v else "acceleration"


# The nine vector fields in type_mask bit order, with the limit of each.
_VECTOR_FIELDS = tuple((name, limit) for names, limit in ((("x", "y", "z"), MAX_POSITION_M),
                                                          (("vx", "vy", "vz"), MAX_SPEED_M_S),
                                                          (("afx", "afy", "afz"), MAX_ACCEL_M_S2))
                       for name in names)
# Vector bits of type_mask (at most 512 keys) -> (getter of the used fields, their (bit, name, limit)).
_VECTOR_BITS = 0x1FF
_PLANS: dict[int, tuple[Callable, tuple[tuple[int, str, float], ...]]] = {}
_NAN = math.nan


def _plan(mask: int):
    mask &= _VECTOR_BITS
    plan = _PLANS.get(mask)
    if plan is None:
        used = tuple((bit, name, limit) for bit, (name, limit) in enumerate(_VECTOR_FIELDS)
                     if not mask & (1 << bit))
        getter = attrgetter(*(name for _, name, _ in used)) if used else None
        if len(used) == 1:  # attrgetter of one name returns the value, not a 1-tuple
            one = getter
            getter = lambda msg: (one(msg),)  # noqa: E731
        plan = _PLANS[mask] = (getter, used)
    return plan


def parse_local_ned(msg, supported_frames=(mavlink.MAV_FRAME_LOCAL_NED,), mask: int | None = None) -> Setpoint | str:
    """The setpoint in `msg`, or a short reason (for STATUSTEXT) why it is refused. `mask`: read
    the message with this type_mask instead of its own (ArduPilot's whole-vector masks)."""
    if mask is None:
        mask = int(msg.type_mask)
    if msg.coordinate_frame not in supported_frames:
        return f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {msg.coordinate_frame} unsupported"
    if mask & _FORCE_BIT and mask & _ACCEL_BITS != _ACCEL_BITS:  # PX4: only a force *with* acceleration
        return "SET_POSITION_TARGET_LOCAL_NED force not supported"
    getter, used = _PLANS.get(mask & _VECTOR_BITS) or _plan(mask)
    if not used:
        return "SET_POSITION_TARGET_LOCAL_NED invalid"
    values = [_NAN] * 9
    for (bit, name, limit), raw in zip(used, getter(msg)):
        value = float(raw)
        if not -limit <= value <= limit:  # False for NaN too
            if not math.isfinite(value):
                return f"setpoint {name} is not finite"
            return f"setpoint {name}={value:.3g} out of range"
        values[bit] = value
    yaw = math.nan if mask & _YAW_BIT else float(msg.yaw)
    yaw_rate = math.nan if mask & _YAW_RATE_BIT else float(msg.yaw_rate)
    if not mask & _YAW_BIT and not math.isfinite(yaw):
        return "setpoint yaw is not finite"
    if not mask & _YAW_RATE_BIT and not math.isfinite(yaw_rate):
        return "setpoint yaw_rate is not finite"
    # What Setpoint(...) builds, without the frozen dataclass's per-field object.__setattr__ calls
    # (this runs for every setpoint of every vehicle); the vectors are made when first read (see
    # Setpoint.__getattr__). Used position components are finite, so has_position is in the mask.
    sp = _new(Setpoint)
    _set_dict(sp, {"_values": values, "yaw_rad": yaw, "yaw_rate_rad_s": yaw_rate, "type_mask": mask,
                   "frame": int(msg.coordinate_frame), "has_position": mask & 7 != 7})
    return sp


ARDUPILOT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
                    mavlink.MAV_FRAME_BODY_OFFSET_NED)
_WHOLE: dict[int, int] = {}  # type_mask -> the same mask with every partly ignored vector wholly ignored


def whole_vectors(mask: int) -> int:
    """type_mask with every partly ignored vector wholly ignored (ArduPilot; PX4 in BODY_NED)."""
    whole = _WHOLE.get(mask)
    if whole is None:
        whole = mask
        for bits in (0x007, 0x038, 0x1C0):
            if mask & bits:
                whole |= bits
        if len(_WHOLE) < 4096:  # type_mask is 16 bits; a sender cycling them must not grow this much
            _WHOLE[mask] = whole
    return whole


def parse_local_ned_ardupilot(msg) -> Setpoint | str:
    """The setpoint in `msg` as ArduCopter reads it, or why it is refused (ArduCopter says nothing
    and stops the vehicle; the reason is for our counters). Frames 1, 7, 8, 9 are taken (the caller
    converts 7-9 with `in_local_frame`); position + acceleration without velocity is refused."""
    mask = whole_vectors(int(msg.type_mask))
    if mask & 0x1FF == 0x038:
        return "position and acceleration without velocity"
    return parse_local_ned(msg, ARDUPILOT_FRAMES, mask)


def in_local_frame(sp: Setpoint, yaw_rad: float, p_local, rotate_position: bool,
                   add_position: bool, relative_yaw: bool) -> Setpoint:
    """`sp` given in a body frame (axes turned by the vehicle's yaw) and/or relative to the
    vehicle's position (offset frames), as a setpoint in the local NED frame."""
    v = list(sp.values)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    for first in ((0, 3, 6) if rotate_position else (3, 6)):
        x, y = v[first], v[first + 1]
        if x == x and y == y:  # not NaN (whole vectors: both or neither)
            v[first], v[first + 1] = c * x - s * y, s * x + c * y
    if add_position:
        for k in range(3):
            v[k] += float(p_local[k])  # NaN stays NaN
    yaw = sp.yaw_rad + yaw_rad if relative_yaw and math.isfinite(sp.yaw_rad) else sp.yaw_rad
    out = _new(Setpoint)
    _set_dict(out, {"_values": v, "yaw_rad": yaw, "yaw_rate_rad_s": sp.yaw_rate_rad_s, "type_mask": sp.type_mask,
                    "frame": mavlink.MAV_FRAME_LOCAL_NED, "has_position": v[0] == v[0] or v[1] == v[1] or v[2] == v[2]})
    return out


_new = object.__new__
_set_dict = Setpoint.__dict__["__dict__"].__set__  # the instance dict in one assignment, past the frozen __setattr__
