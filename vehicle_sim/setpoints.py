"""SET_POSITION_TARGET_LOCAL_NED -> an offboard/guided setpoint, or the reason it is refused.

type_mask bits (1 = ignore): 0-2 position x y z, 3-5 velocity, 6-8 acceleration, 9 "acceleration
is force", 10 yaw, 11 yaw rate. Common masks: position 0x0DF8, velocity 0x0DC7, position+velocity
0x0DC0. Ignored components become NaN, PX4's convention for "not controlled at this level".
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.codec import mavlink

MASK_POSITION = 0x0DF8
MASK_VELOCITY = 0x0DC7
MASK_POSITION_VELOCITY = 0x0DC0
_FORCE_BIT = 1 << 9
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

    @property
    def kind(self) -> str:
        p, v = np.isfinite(self.pos_ned).any(), np.isfinite(self.vel_ned).any()
        return "position+velocity" if p and v else "position" if p else "velocity" if v else "acceleration"


def parse_local_ned(msg, supported_frames=(mavlink.MAV_FRAME_LOCAL_NED,)) -> Setpoint | str:
    """The setpoint in `msg`, or a short reason (for STATUSTEXT) why it is refused."""
    mask = int(msg.type_mask)
    if msg.coordinate_frame not in supported_frames:
        return f"setpoint frame {msg.coordinate_frame} unsupported"
    if mask & _FORCE_BIT:
        return "force setpoints unsupported"
    groups = []
    for first_bit, fields, limit in ((0, ("x", "y", "z"), MAX_POSITION_M), (3, ("vx", "vy", "vz"), MAX_SPEED_M_S),
                                     (6, ("afx", "afy", "afz"), MAX_ACCEL_M_S2)):
        values = np.full(3, np.nan)
        for k, name in enumerate(fields):
            if not mask & (1 << (first_bit + k)):
                value = float(getattr(msg, name))
                if not math.isfinite(value):
                    return f"setpoint {name} is not finite"
                if abs(value) > limit:
                    return f"setpoint {name}={value:.3g} out of range"
                values[k] = value
        groups.append(values)
    pos, vel, acc = groups
    if not (np.isfinite(pos).any() or np.isfinite(vel).any() or np.isfinite(acc).any()):
        return "setpoint ignores every field"
    yaw = math.nan if mask & _YAW_BIT else float(msg.yaw)
    yaw_rate = math.nan if mask & _YAW_RATE_BIT else float(msg.yaw_rate)
    if not mask & _YAW_BIT and not math.isfinite(yaw):
        return "setpoint yaw is not finite"
    if not mask & _YAW_RATE_BIT and not math.isfinite(yaw_rate):
        return "setpoint yaw_rate is not finite"
    return Setpoint(pos, vel, acc, yaw, yaw_rate, mask, int(msg.coordinate_frame))
