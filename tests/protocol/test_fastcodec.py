"""protocol.fastcodec against pymavlink: the same bytes out, the same message objects back."""
from __future__ import annotations

import struct
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from gcs.scenario import load
from protocol import fastcodec
from protocol.codec import FrameParser, mavlink, new_mav
from protocol.clock import VirtualScheduler
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.runner import SharedLinkRunner
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]

FAST_CLASSES = sorted((layout.cls for layout in fastcodec.LAYOUTS.values()), key=lambda c: c.id)
HOT = [mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_attitude_message,
       mavlink.MAVLink_heartbeat_message, mavlink.MAVLink_set_position_target_local_ned_message,
       mavlink.MAVLink_command_long_message, mavlink.MAVLink_command_ack_message,
       mavlink.MAVLink_global_position_int_message, mavlink.MAVLink_timesync_message]


def _value(draw, code: str):
    if code in "fd":
        return draw(st.floats(width=32 if code == "f" else 64, allow_nan=False) | st.sampled_from([0.0, -0.0]))
    size = struct.calcsize("<" + code)
    signed = code.islower()
    lo, hi = (-(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1) if signed else (0, (1 << (8 * size)) - 1)
    return draw(st.integers(lo, hi) | st.just(0))


@st.composite
def messages(draw, classes=FAST_CLASSES):
    cls = draw(st.sampled_from(classes))
    codes = struct.Struct(cls.unpacker.format).format.lstrip("<")
    wire = [_value(draw, c) for c in codes]
    values = {name: wire[k] for k, name in enumerate(cls.ordered_fieldnames)}
    return cls(*(values[name] for name in cls.fieldnames))


def test_the_hot_messages_take_the_fast_path():
    assert all(cls.id in fastcodec.LAYOUTS for cls in HOT)
    assert mavlink.MAVLINK_MSG_ID_STATUSTEXT not in fastcodec.LAYOUTS  # strings: pymavlink
    assert mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION not in fastcodec.LAYOUTS  # arrays: pymavlink


@settings(max_examples=400, deadline=None)
@given(msg=messages(), seq=st.integers(0, 255), sysid=st.integers(1, 255), compid=st.integers(0, 255))
def test_pack_is_byte_identical_to_pymavlink(msg, seq, sysid, compid):
    mav = new_mav(sysid, compid)
    mav.seq = seq
    ours = fastcodec.pack(msg, mav)
    assert ours == msg.pack(mav)


@settings(max_examples=400, deadline=None)
@given(msg=messages(), seq=st.integers(0, 255), sysid=st.integers(1, 255))
def test_decode_gives_what_pymavlink_decode_gives(msg, seq, sysid):
    mav = new_mav(sysid, 1)
    mav.seq = seq
    frame = msg.pack(mav)
    theirs = new_mav(0, 0).decode(bytearray(frame))
    ours = fastcodec.decode(frame, fastcodec.LAYOUTS[type(msg).id])
    assert ours is not None
    assert type(ours) is type(theirs)
    internals = ("_header", "_msgbuf", "_payload")
    assert {k: v for k, v in vars(ours).items() if k not in internals} == \
        {k: v for k, v in vars(theirs).items() if k not in internals}
    assert vars(ours._header) == vars(theirs._header)
    assert bytes(ours._msgbuf) == bytes(theirs._msgbuf) and bytes(ours._payload) == bytes(theirs._payload)
    assert ours == theirs and ours.get_type() == theirs.get_type()


def test_decode_refuses_a_bad_crc_and_the_parser_counts_it():
    frame = bytearray(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(new_mav(1, 1)))
    frame[12] ^= 0x01  # a payload bit
    assert fastcodec.decode(bytes(frame), fastcodec.LAYOUTS[frame[7]]) is None
    parser = FrameParser()
    assert parser.feed(bytes(frame)) == []
    assert parser.drops == {"bad_crc": 1}


def test_signed_frames_decode_with_the_signature_left_to_the_signing_layer():
    mav = new_mav(7, 1)
    mav.signing.secret_key = bytes(range(32))
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    frame = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav)
    assert frame[2] & 1
    m = fastcodec.decode(frame, fastcodec.LAYOUTS[0])
    assert m is not None and m.custom_mode == 0 and m.autopilot == 12 and m._header.incompat_flags == 1
    assert bytes(m.get_msgbuf()) == frame


def test_longer_payload_than_the_dialect_knows_is_cut_like_pymavlink():
    """A newer sender may append extension fields we do not know; both codecs ignore them."""
    msg = mavlink.MAVLink_heartbeat_message(2, 12, 81, 0x01020304, 4, 3)
    frame = bytearray(msg.pack(new_mav(1, 1)))
    extra = b"\x05\x06"
    payload = bytes(frame[10:-2]) + extra
    body = bytes((0xFD, len(payload))) + bytes(frame[2:10]) + payload
    crc = mavlink.x25crc(body[1:] + bytes((msg.crc_extra,))).crc
    longer = body + crc.to_bytes(2, "little")
    ours = fastcodec.decode(longer, fastcodec.LAYOUTS[0])
    theirs = new_mav(0, 0).decode(bytearray(longer))
    assert ours.custom_mode == theirs.custom_mode == 0x01020304 and ours.base_mode == theirs.base_mode == 81


@pytest.mark.parametrize("cls", HOT, ids=lambda c: c.msgname)
def test_all_zero_fields_keep_one_payload_byte(cls):
    msg = cls(*([0] * len(cls.fieldnames)))
    mav = new_mav(1, 1)
    frame = fastcodec.pack(msg, mav)
    assert frame[1] == 1 and frame == msg.pack(mav)


def test_the_pymavlink_choice_packs_and_parses_everything_through_pymavlink():
    assert fastcodec.layouts_for("fast") is fastcodec.LAYOUTS and fastcodec.layouts_for("pymavlink") == {}
    with pytest.raises(ValueError, match="codec must be one of fast, pymavlink"):
        EndpointConfig(1, 1, codec="fastest")
    slow = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None, codec="pymavlink"))
    assert slow.layouts == {} and slow.receive_datagram(b"", ("gcs", 1), 0.0) == []
    assert slow._parsers[("gcs", 1)].layouts == {}  # the parser it made for that source follows its choice


def test_endpoints_on_a_shared_link_share_one_codec_choice():
    shared = SharedLinkRunner(VirtualScheduler(), lambda data, dst: None)
    for sysid in (1, 2):
        shared.add(Endpoint(EndpointConfig(sysid, 1, heartbeat_interval_s=None, codec="pymavlink")))
    shared.deliver(b"\xfd", ("gcs", 1))
    assert shared.parsers[("gcs", 1)].layouts == {}
    with pytest.raises(ValueError, match="same codec"):
        shared.add(Endpoint(EndpointConfig(3, 1, heartbeat_interval_s=None)))


def test_a_flight_is_the_same_bytes_whichever_codec_packs_and_parses_it(tmp_path):
    """`formation batch --codec pymavlink` (the benchmark's baseline) flies the same flight: every
    frame of the tlog identical, components (camera, gimbal: their own packing) included."""
    scenario = load(ROOT / "scenarios" / "paper_4_circle.toml").with_overrides(duration_s=2.0)
    scenario = scenario.with_overrides(mission=replace(scenario.mission, components=("camera", "gimbal")))
    fast = run_batch(scenario, tmp_path / "fast")
    slow = run_batch(scenario, tmp_path / "pymavlink", codec="pymavlink")
    assert all(ep.layouts == {} for ep in slow.host.endpoints)
    assert all(ep.layouts is fastcodec.LAYOUTS for ep in fast.host.endpoints)
    assert fast.summary["ended"] == "completed"
    tlog = (tmp_path / "fast" / "flight.tlog").read_bytes()
    assert len(tlog) > 100_000 and tlog == (tmp_path / "pymavlink" / "flight.tlog").read_bytes()
