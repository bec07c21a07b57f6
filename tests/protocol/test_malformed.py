"""Bad input never raises out of an endpoint, is counted by reason, and cannot hide valid packets."""
import struct

import numpy as np
from hypothesis import given, settings, strategies as st

from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from tests.helpers import Sender, command_long_msg

SRC = ("127.0.0.1", 14580)
SRC2 = ("127.0.0.1", 14581)


def gcs(**kw) -> Endpoint:
    return Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None, **kw))


def x25(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc


def with_valid_crc(frame: bytearray, crc_extra: int) -> bytes:
    """Recompute a v2 frame's checksum so that it passes the CRC check (for mutated headers)."""
    body = bytes(frame[1:-2])
    frame[-2:] = struct.pack("<H", x25(body + bytes([crc_extra])))
    return bytes(frame)


def types(msgs):
    return [m.get_type() for m in msgs]


def test_random_bytes_are_counted_and_dropped():
    ep = gcs()
    rng = np.random.default_rng(7)
    for _ in range(500):
        data = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        assert ep.receive_datagram(data, SRC, 0.0) == []
    assert ep.addresses[SRC].datagrams == 500
    assert ep.addresses[SRC].malformed >= 500  # every datagram had at least one bad region
    assert ep.peers == {}
    assert types(ep.receive_datagram(Sender().heartbeat(), SRC, 1.0)) == ["HEARTBEAT"]


def test_bad_magic():
    ep = gcs()
    data = bytearray(Sender().heartbeat())
    data[0] = 0x55
    assert ep.receive_datagram(bytes(data), SRC, 0.0) == []
    assert ep.malformed["bad_prefix"] == 1


def test_bad_crc():
    ep = gcs()
    data = bytearray(Sender().heartbeat())
    data[-1] ^= 0x01
    assert ep.receive_datagram(bytes(data), SRC, 0.0) == []
    assert ep.malformed == {"bad_crc": 1}


def test_bad_crc_in_payload_bit_flip():
    ep = gcs()
    data = bytearray(Sender().pack(command_long_msg(255, 400, 1)))
    data[12] ^= 0x40
    assert ep.receive_datagram(bytes(data), SRC, 0.0) == []
    assert ep.malformed["bad_crc"] == 1


def test_truncated_datagram():
    ep = gcs()
    data = Sender().heartbeat()
    for cut in (1, 5, 10, len(data) - 1):
        assert ep.receive_datagram(data[:cut], SRC, 0.0) == []
    assert ep.malformed["truncated"] == 4
    # Nothing of the truncated frames lingers to corrupt the next datagram.
    assert types(ep.receive_datagram(Sender().heartbeat(), SRC, 0.0)) == ["HEARTBEAT"]


def test_inflated_length_byte_does_not_swallow_the_next_packet():
    s = Sender()
    first = bytearray(s.heartbeat())
    second = s.pack(command_long_msg(255, 400, 1))
    for inflated in (first[1] + 3, 200, 255):
        ep = gcs()
        bad = bytearray(first)
        bad[1] = inflated
        got = ep.receive_datagram(bytes(bad) + second, SRC, 0.0)
        assert types(got) == ["COMMAND_LONG"], inflated
        assert sum(ep.malformed.values()) == 1


def test_length_zero_payload_is_refused_not_zero_filled():
    # pymavlink zero-fills short payloads, so a zero-length SET_POSITION_TARGET_LOCAL_NED would
    # decode as "fly to 0,0,0 in frame 0". The spec always sends the first payload byte.
    header = struct.pack("<BBBBBBBHB", 0xFD, 0, 0, 0, 7, 1, 1, 84, 0)
    frame = bytearray(header + b"\0\0")
    frame = with_valid_crc(frame, mavlink.MAVLink_set_position_target_local_ned_message.crc_extra)
    ep = gcs()
    assert ep.receive_datagram(frame, SRC, 0.0) == []
    assert ep.malformed["empty_payload"] == 1


def test_unknown_incompat_flags():
    ep = gcs()
    frame = bytearray(Sender().heartbeat())
    frame[2] = 0x02  # only 0x01 (signed) is defined
    frame = with_valid_crc(frame, mavlink.MAVLink_heartbeat_message.crc_extra)
    assert ep.receive_datagram(frame, SRC, 0.0) == []
    assert ep.malformed["bad_incompat_flags"] == 1


def test_unknown_message_id_is_dropped_even_with_a_valid_crc():
    # pymavlink returns MAVLink_unknown before checking the CRC: unverified bytes, never delivered.
    ep = gcs()
    s = Sender()
    frame = bytearray(s.heartbeat())
    frame[7:10] = (0xABCDE).to_bytes(3, "little")
    for crc_extra in (0, 50, 255):
        assert ep.receive_datagram(with_valid_crc(bytearray(frame), crc_extra), SRC, 0.0) == []
    assert ep.malformed["unknown_msgid"] == 3
    # ... and it hides nothing behind it
    got = ep.receive_datagram(bytes(frame) + s.heartbeat(), SRC, 0.0)
    assert types(got) == ["HEARTBEAT"]


def test_several_packets_with_garbage_between_them():
    s = Sender()
    packets = [s.heartbeat(), s.pack(command_long_msg(255, 400, 1)), s.heartbeat()]
    data = b"\x00\x01garbage" + packets[0] + b"\xfd\x09" + packets[1] + b"\xfe" + packets[2] + b"tail"
    ep = gcs()
    got = ep.receive_datagram(data, SRC, 0.0)
    assert types(got) == ["HEARTBEAT", "COMMAND_LONG", "HEARTBEAT"]
    assert ep.peers[(1, 1)].received == 3 and ep.peers[(1, 1)].lost == 0
    assert sum(ep.malformed.values()) == 4  # four separate bad regions


def test_mavlink1_frames_are_counted_and_dropped_unless_accepted():
    frame = Sender().pack(command_long_msg(255, 400, 1), mavlink1=True)
    assert frame[0] == 0xFE
    ep = gcs()
    assert ep.receive_datagram(frame, SRC, 0.0) == []
    assert ep.malformed["mavlink1"] == 1
    tolerant = gcs(accept_mavlink1=True)
    assert types(tolerant.receive_datagram(frame, SRC, 0.0)) == ["COMMAND_LONG"]


def test_messages_addressed_to_another_system_are_ignored():
    ep = gcs()
    got = ep.receive_datagram(Sender().pack(command_long_msg(42, 400, 1)), SRC, 0.0)
    assert got == [] and ep.drops["not_for_us"] == 1


def test_one_peers_garbage_cannot_corrupt_another_peers_stream():
    # Byte-stream framing (TCP): a frame may span chunks, so each source needs its own parser.
    ep = gcs()
    a, b = Sender(1, 1), Sender(2, 1)
    pa, pb = a.heartbeat(), b.heartbeat()
    assert ep.receive_bytes(pa[:7], SRC, 0.0) == []  # first half of A's packet
    assert ep.receive_bytes(b"\xfd\xff\x00junk", SRC2, 0.0) == []  # B's link sends garbage...
    assert types(ep.receive_bytes(pb, SRC2, 0.0)) == []  # ...whose claimed length eats B's packet
    assert types(ep.receive_bytes(pa[7:], SRC, 0.0)) == ["HEARTBEAT"]  # A is unaffected
    assert ep.peers[(1, 1)].received == 1


def test_stream_framing_recovers_after_a_corrupt_frame():
    ep = gcs()
    s = Sender()
    good1 = s.heartbeat()
    bad = bytearray(s.heartbeat())
    bad[-1] ^= 0xFF
    good2 = s.heartbeat()
    stream = good1 + bytes(bad) + good2
    got = []
    for i in range(0, len(stream), 5):  # arrives in small chunks
        got += ep.receive_bytes(stream[i:i + 5], SRC, 0.0)
    assert types(got) == ["HEARTBEAT", "HEARTBEAT"]
    assert ep.malformed["bad_crc"] == 1
    assert ep.peers[(1, 1)].lost == 1  # the corrupt one shows up as a sequence gap


@settings(max_examples=300, deadline=None)
@given(garbage=st.binary(max_size=400), split=st.integers(0, 400))
def test_fuzz_garbage_never_raises_and_never_hides_a_following_packet(garbage, split):
    ep = gcs()
    s = Sender(3, 1)
    packet = s.pack(command_long_msg(255, 400, 2))
    got = ep.receive_datagram(garbage[:split] + packet, SRC, 0.0)
    assert types(got)[-1:] == ["COMMAND_LONG"]
    assert got[-1].param1 == 2.0
    ep.receive_datagram(garbage, SRC, 0.0)
    assert types(ep.receive_datagram(packet, SRC2, 0.0)) == ["COMMAND_LONG"]


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_fuzz_valid_crc_mutants_never_raise(data):
    # Mutate a real frame, then fix its CRC so the mutation gets past the checksum.
    s = Sender()
    msg_cls = data.draw(st.sampled_from([mavlink.MAVLink_heartbeat_message,
                                         mavlink.MAVLink_command_long_message,
                                         mavlink.MAVLink_set_position_target_local_ned_message]))
    frame = bytearray({
        mavlink.MAVLink_heartbeat_message: lambda: s.heartbeat(),
        mavlink.MAVLink_command_long_message: lambda: s.pack(command_long_msg(255, 400, 1)),
        mavlink.MAVLink_set_position_target_local_ned_message: lambda: s.pack(
            mavlink.MAVLink_set_position_target_local_ned_message(0, 255, 190, 1, 0x0DF8, 1.0, 2.0, -5.0,
                                                                   0, 0, 0, 0, 0, 0, 0, 0)),
    }[msg_cls]())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(frame) - 3))
        frame[i] = data.draw(st.integers(0, 255))
    fixed = with_valid_crc(bytearray(frame), msg_cls.crc_extra) if len(frame) > 12 else bytes(frame)
    ep = gcs()
    for m in ep.receive_datagram(fixed, SRC, 0.0):
        assert m.get_type() != "UNKNOWN" and m.get_type() != "BAD_DATA"
    assert ep.addresses[SRC].datagrams == 1
