"""vehicle_sim.setpoints.parse_local_ned against the straightforward version it replaced: the same
setpoint (arrays, yaw, mask, frame) or the same refusal text for every message."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from protocol.codec import FrameParser, mavlink, new_mav
from vehicle_sim import setpoints
from vehicle_sim.setpoints import (MASK_POSITION, MASK_POSITION_VELOCITY, MASK_VELOCITY, MAX_ACCEL_M_S2,
                                   MAX_POSITION_M, MAX_SPEED_M_S, Setpoint, in_local_frame, parse_local_ned,
                                   parse_local_ned_ardupilot)


def reference_parse(msg, supported_frames=(mavlink.MAV_FRAME_LOCAL_NED,)) -> Setpoint | str:
    """The per-field version kept as the oracle (one np.full array per group, fields in bit order)."""
    mask = int(msg.type_mask)
    if msg.coordinate_frame not in supported_frames:
        return f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {msg.coordinate_frame} unsupported"
    if mask & (1 << 9) and (mask & 0x1C0) != 0x1C0:  # PX4: a force only with acceleration used
        return "SET_POSITION_TARGET_LOCAL_NED force not supported"
    if mask & 0x1FF == 0x1FF:
        return "SET_POSITION_TARGET_LOCAL_NED invalid"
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
    yaw = math.nan if mask & (1 << 10) else float(msg.yaw)
    yaw_rate = math.nan if mask & (1 << 11) else float(msg.yaw_rate)
    if not mask & (1 << 10) and not math.isfinite(yaw):
        return "setpoint yaw is not finite"
    if not mask & (1 << 11) and not math.isfinite(yaw_rate):
        return "setpoint yaw_rate is not finite"
    return Setpoint(pos, vel, acc, yaw, yaw_rate, mask, int(msg.coordinate_frame))


def assert_same(got, want) -> None:
    if isinstance(want, str):
        assert got == want
        return
    assert isinstance(got, Setpoint), got
    for a, b in ((got.pos_ned, want.pos_ned), (got.vel_ned, want.vel_ned), (got.acc_ned, want.acc_ned)):
        assert a.dtype == b.dtype and a.shape == b.shape and a.flags.writeable
        assert np.array_equal(a, b, equal_nan=True)
        assert np.array_equal(np.signbit(a), np.signbit(b))  # -0.0 stays -0.0
    for a, b in ((got.yaw_rad, want.yaw_rad), (got.yaw_rate_rad_s, want.yaw_rate_rad_s)):
        assert type(a) is float and (a == b or (math.isnan(a) and math.isnan(b)))
    assert (got.type_mask, got.frame) == (want.type_mask, want.frame)
    assert got.kind == want.kind
    assert got.has_position is bool(np.isfinite(want.pos_ned).any())


LIMITS = (MAX_POSITION_M, MAX_SPEED_M_S, MAX_ACCEL_M_S2)
edge_values = st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 3.0e38,
                               *(s * lim for lim in LIMITS for s in (1.0, -1.0)),
                               *(s * math.nextafter(lim, math.inf) for lim in LIMITS for s in (1.0, -1.0))])


def mostly(common, rare, common_share: float = 0.9):
    """`common` with probability about `common_share`, else `rare` (so about half the messages pass)."""
    return st.floats(0.0, 1.0).flatmap(lambda u: common if u < common_share else rare)


values = mostly(st.floats(-45.0, 45.0), st.floats(allow_nan=True, allow_infinity=True) | edge_values)
masks = mostly(st.sampled_from([MASK_POSITION, MASK_VELOCITY, MASK_POSITION_VELOCITY]),
               st.sampled_from([0, 0x0FFF, 0x01FF, 0x09F8, 0x0DFF, 0x05F8, 0x1DF8, 0x0E00]) | st.integers(0, 0xFFFF),
               0.6)
frames = mostly(st.just(mavlink.MAV_FRAME_LOCAL_NED),
                st.sampled_from([mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED])
                | st.integers(0, 255), 0.8)
supported = st.sampled_from([(mavlink.MAV_FRAME_LOCAL_NED,),
                             (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)])


@settings(max_examples=1500, deadline=None, derandomize=True)
@given(mask=masks, frame=frames, fields=st.lists(values, min_size=11, max_size=11), frames_ok=supported)
def test_same_result_as_the_reference(mask, frame, fields, frames_ok):
    msg = mavlink.MAVLink_set_position_target_local_ned_message(1000, 1, 1, frame, mask, *fields)
    assert_same(parse_local_ned(msg, frames_ok), reference_parse(msg, frames_ok))


@settings(max_examples=300, deadline=None, derandomize=True)
@given(mask=masks, fields=st.lists(st.floats(width=32) | edge_values, min_size=11, max_size=11))
def test_same_result_after_a_real_wire_round_trip(mask, fields):
    # Beyond float32's range the sender can only put +-inf on the wire.
    fields = [v if not math.isfinite(v) or abs(v) < 3.4e38 else math.copysign(math.inf, v) for v in fields]
    sender = new_mav(255, 190)
    wire = mavlink.MAVLink_set_position_target_local_ned_message(1000, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                 *fields).pack(sender)
    [msg] = FrameParser().feed(wire)
    assert_same(parse_local_ned(msg), reference_parse(msg))


def test_the_common_masks_give_the_expected_setpoints():
    msg = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                                MASK_POSITION_VELOCITY, 1.0, -2.0, -3.0,
                                                                0.5, 0.0, -0.25, 9.0, 9.0, 9.0, 0.3, 0.1)
    sp = parse_local_ned(msg)
    assert sp.kind == "position+velocity"
    assert sp.pos_ned.tolist() == [1.0, -2.0, -3.0] and sp.vel_ned.tolist() == [0.5, 0.0, -0.25]
    assert np.isnan(sp.acc_ned).all() and math.isnan(sp.yaw_rad) and math.isnan(sp.yaw_rate_rad_s)  # 0x0DC0: no yaw
    msg.type_mask = MASK_VELOCITY
    assert parse_local_ned(msg).kind == "velocity"
    msg.type_mask = MASK_POSITION
    msg.y = math.nan
    assert parse_local_ned(msg) == "setpoint y is not finite"
    msg.y, msg.z = 0.0, -2e4
    assert parse_local_ned(msg) == "setpoint z=-2e+04 out of range"


def test_plans_are_cached_per_vector_mask_only():
    setpoints._PLANS.clear()
    msg = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0, *[0.0] * 11)
    for mask in range(0, 0x10000, 7):
        msg.type_mask = mask
        parse_local_ned(msg)
    assert 0 < len(setpoints._PLANS) <= 512  # a sender cycling masks cannot grow it without bound


def test_values_are_the_three_vectors_for_parsed_and_constructed_setpoints():
    msg = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED,
                                                                MASK_POSITION_VELOCITY, 1.0, -2.0, -3.0,
                                                                0.5, 0.0, -0.25, 9.0, 9.0, 9.0, 0.3, 0.1)
    parsed, made = parse_local_ned(msg), reference_parse(msg)
    for sp in (parsed, made):
        want = np.concatenate([sp.pos_ned, sp.vel_ned, sp.acc_ned])
        assert np.array_equal(np.array(sp.values), want, equal_nan=True)
    fresh = parse_local_ned(msg)
    assert fresh.values == parsed.values and "pos_ned" not in vars(fresh)  # no arrays until read
    with pytest.raises(AttributeError):
        fresh.no_such_field


def _msg(frame=mavlink.MAV_FRAME_LOCAL_NED, mask=MASK_POSITION, *fields):
    values = list(fields) + [0.0] * (11 - len(fields))
    return mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, frame, mask, *values)


def test_ardupilot_reads_a_partly_ignored_vector_as_ignored():
    # velocity x used, y and z ignored: ArduCopter ignores the whole velocity (PX4 takes vx alone)
    mask = 0x0DC0 | (1 << 4) | (1 << 5)
    sp = parse_local_ned_ardupilot(_msg(mavlink.MAV_FRAME_LOCAL_NED, mask, 1.0, 2.0, -3.0, 4.0, 5.0, 6.0))
    assert sp.kind == "position" and np.isnan(sp.vel_ned).all()
    assert parse_local_ned(_msg(mavlink.MAV_FRAME_LOCAL_NED, mask, 1.0, 2.0, -3.0, 4.0)).vel_ned[0] == 4.0
    assert parse_local_ned_ardupilot(_msg(mavlink.MAV_FRAME_LOCAL_NED, 0x0E38)) == \
        "position and acceleration without velocity"
    for frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
        assert isinstance(parse_local_ned_ardupilot(_msg(frame)), Setpoint)
    assert parse_local_ned_ardupilot(_msg(mavlink.MAV_FRAME_GLOBAL)).endswith("unsupported")


def test_body_and_offset_frames_into_the_local_frame():
    sp = parse_local_ned_ardupilot(_msg(mavlink.MAV_FRAME_BODY_NED, MASK_POSITION_VELOCITY, 2.0, 0.0, -1.0, 1.0))
    local = in_local_frame(sp, math.pi / 2, np.array([10.0, 20.0, -5.0]), rotate_position=True, add_position=True,
                           relative_yaw=True)
    assert local.pos_ned == pytest.approx([10.0, 22.0, -6.0]) and local.vel_ned == pytest.approx([0.0, 1.0, 0.0])
    assert local.frame == mavlink.MAV_FRAME_LOCAL_NED and local.has_position
    velocity_only = in_local_frame(parse_local_ned(_msg(mavlink.MAV_FRAME_LOCAL_NED, MASK_VELOCITY, 0, 0, 0, 1.0)),
                                   math.pi, None, rotate_position=False, add_position=False, relative_yaw=False)
    assert velocity_only.vel_ned == pytest.approx([-1.0, 0.0, 0.0]) and not velocity_only.has_position
