"""Capture files: .tlog read back by pymavlink and read_tlog, .pcap decoded and validated by tshark."""
from __future__ import annotations

import os
import struct
from fractions import Fraction
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from protocol.recording import PcapWriter, TlogWriter, _internet_checksum, read_tlog
from tests.tshark import CHECKSUM_GOOD, epoch_to_us, fields, frame_numbers as tshark_frame_numbers, tshark

T0_UNIX_S = 1_700_000_000.0
GCS = ("127.0.0.1", 14550)

TSHARK_FIELDS = [
    "frame.number", "frame.time_epoch", "frame.len",
    "eth.src", "eth.dst", "eth.type",
    "ip.src", "ip.dst", "ip.ttl", "ip.id", "ip.flags.df", "ip.proto", "ip.checksum.status",
    "udp.srcport", "udp.dstport", "udp.length", "udp.checksum", "udp.checksum.status", "udp.payload",
]


# --- helpers ---------------------------------------------------------------------------------

def tshark_fields(path: Path, display_filter: str | None = None) -> list[dict[str, str]]:
    return fields(path, TSHARK_FIELDS, display_filter=display_filter, checksums=True)


def exact_us(t_unix_s: float) -> int:
    """The µs a float timestamp denotes, rounded exactly (independent of the writer's arithmetic)."""
    return round(Fraction(t_unix_s) * 1_000_000)


def naive_checksum(data: bytes) -> int:
    """RFC 1071 the textbook way, as a reference for the writer's fast version."""
    if len(data) % 2:
        data += b"\x00"
    total = 0
    for (word,) in struct.iter_unpack("!H", data):
        total += word
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


class Codec:
    """pymavlink used purely as a codec: encode, pack, advance the sequence number by hand."""

    def __init__(self, src_system: int = 1, signed: bool = False) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=src_system, srcComponent=1)
        if signed:
            self.mav.signing.secret_key = bytes(range(32))
            self.mav.signing.link_id = 3
            self.mav.signing.timestamp = 123_456_789
            self.mav.signing.sign_outgoing = True

    def pack(self, msg: mavlink2.MAVLink_message, force_mavlink1: bool = False) -> bytes:
        pkt = msg.pack(self.mav, force_mavlink1=force_mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return pkt


def sample_packets() -> list[tuple[str, dict[str, object], bytes]]:
    """(type, fields to check, packet) for several message types, v1, v2 and signed v2."""
    codec, signed = Codec(), Codec(src_system=2, signed=True)
    m = codec.mav
    out = []

    def add(c: Codec, msg: mavlink2.MAVLink_message, fields: dict[str, object], v1: bool = False) -> None:
        out.append((msg.get_type(), fields, c.pack(msg, force_mavlink1=v1)))

    add(codec, m.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 81, 4, 4),
        {"type": mavlink2.MAV_TYPE_QUADROTOR, "base_mode": 81, "custom_mode": 4})
    add(codec, m.global_position_int_encode(1234, 473977420, 85455940, 488000, 10000, 150, -20, 5, 9000),
        {"time_boot_ms": 1234, "lat": 473977420, "lon": 85455940, "relative_alt": 10000, "hdg": 9000})
    add(codec, m.attitude_encode(1250, 0.25, -0.5, 1.5, 0.0, 0.0, 0.0),
        {"time_boot_ms": 1250, "roll": 0.25, "pitch": -0.5, "yaw": 1.5})
    add(codec, m.statustext_encode(mavlink2.MAV_SEVERITY_INFO, b"formation hold"),
        {"severity": mavlink2.MAV_SEVERITY_INFO, "text": "formation hold"})
    add(codec, m.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0),
        {"type": mavlink2.MAV_TYPE_GCS}, v1=True)
    add(signed, m.command_long_encode(1, 1, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10.0),
        {"command": mavlink2.MAV_CMD_NAV_TAKEOFF, "param7": 10.0})
    add(codec, m.system_time_encode(1_700_000_000_000_000, 1300),
        {"time_unix_usec": 1_700_000_000_000_000, "time_boot_ms": 1300})
    return out


# Sub-µs offsets: at 1.7e9 s a double resolves ~0.24 µs, so these land near .24-.29 and
# .72-.77 µs, clear of the .5 boundary; for the odd ones rounding and truncation differ.
TIMESTAMPS_S = [T0_UNIX_S + i * 0.0137 + (0.75e-6 if i % 2 else 0.25e-6) for i in range(7)]


def test_sample_timestamps_tell_rounding_from_truncation():
    assert [int(t * 1_000_000) != exact_us(t) for t in TIMESTAMPS_S] == [i % 2 == 1 for i in range(7)]


# --- tlog ------------------------------------------------------------------------------------

def test_tlog_is_read_back_by_mavutil_with_types_fields_order_and_timestamps(tmp_path, read_with_mavutil):
    samples = sample_packets()
    path = tmp_path / "run.tlog"
    with TlogWriter(path) as tlog:
        for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples):
            tlog.write(t, pkt)

    msgs = read_with_mavutil(path)

    assert [m.get_type() for m in msgs] == [mtype for mtype, _, _ in samples]
    for msg, (mtype, fields, _), t in zip(msgs, samples, TIMESTAMPS_S):
        for name, value in fields.items():
            assert getattr(msg, name) == pytest.approx(value), (mtype, name)
        assert round(msg._timestamp * 1_000_000) == exact_us(t), mtype
    assert [m.get_srcSystem() for m in msgs] == [1, 1, 1, 1, 1, 2, 1]
    assert [m.get_seq() for m in msgs] == [0, 1, 2, 3, 4, 0, 5]


def test_tlog_byte_layout_is_big_endian_us_then_packet(tmp_path):
    samples = sample_packets()
    path = tmp_path / "run.tlog"
    with TlogWriter(path) as tlog:
        for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples):
            tlog.write(t, pkt)

    expected = b"".join(struct.pack(">Q", exact_us(t)) + pkt for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples))
    data = path.read_bytes()
    assert data == expected
    assert data[:8] == exact_us(TIMESTAMPS_S[0]).to_bytes(8, "big")
    assert tlog.packets_written == len(samples)
    assert tlog.bytes_written == len(data)


@pytest.mark.parametrize("t_s", [12.0000009, T0_UNIX_S + 0.75e-6], ids=["small", "2023"])
def test_timestamps_are_rounded_not_truncated(tmp_path, t_s):
    path = tmp_path / "run.tlog"
    pkt = sample_packets()[0][2]
    assert int(t_s * 1_000_000) == exact_us(t_s) - 1   # the sample really tells the two apart
    with TlogWriter(path) as tlog:
        tlog.write(t_s, pkt)
    assert struct.unpack(">Q", path.read_bytes()[:8])[0] == exact_us(t_s)


def test_read_tlog_splits_v1_v2_and_signed_packets(tmp_path):
    samples = sample_packets()
    path = tmp_path / "run.tlog"
    with TlogWriter(path) as tlog:
        for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples):
            tlog.write(t, pkt)

    records = read_tlog(path)

    assert [pkt for _, pkt in records] == [pkt for _, _, pkt in samples]
    assert [round(t * 1_000_000) for t, _ in records] == [exact_us(t) for t in TIMESTAMPS_S]
    packets = [pkt for _, pkt in records]
    assert {pkt[0] for pkt in packets} == {0xFE, 0xFD}
    assert any(pkt[0] == 0xFD and pkt[2] & 0x01 for pkt in packets), "no signed packet in the sample"


@settings(max_examples=60, deadline=None)
@given(
    entries=st.lists(
        st.tuples(
            st.floats(min_value=0.0, max_value=4_000_000_000.0, allow_nan=False),
            st.binary(max_size=255),
            st.booleans(),
        ),
        max_size=8,
    )
)
def test_read_tlog_round_trips_arbitrary_payloads_and_times(tmp_path_factory, entries):
    codec = Codec()
    packets = []
    for _, payload, v1 in entries:
        # MAVLink 2 strips trailing zeros from payloads; the framing must follow the header's length.
        msg = codec.mav.file_transfer_protocol_encode(0, 0, 0, list(payload.ljust(251, b"\x00")[:251]))
        packets.append(codec.pack(msg, force_mavlink1=v1))
    path = tmp_path_factory.mktemp("tlog") / "p.tlog"
    with TlogWriter(path) as tlog:
        for (t, _, _), pkt in zip(entries, packets):
            tlog.write(t, pkt)

    records = read_tlog(path)

    assert [pkt for _, pkt in records] == packets
    assert [round(t * 1_000_000) for t, _ in records] == [round(t * 1_000_000) for t, _, _ in entries]


def _write_three(path: Path) -> list[int]:
    """Write three packets (the last one signed); return the byte offset of each record."""
    pkts = [sample_packets()[i][2] for i in (0, 1, 5)]
    offsets, offset = [], 0
    with TlogWriter(path) as tlog:
        for i, pkt in enumerate(pkts):
            tlog.write(T0_UNIX_S + i, pkt)
            offsets.append(offset)
            offset += 8 + len(pkt)
    assert offset == path.stat().st_size
    return offsets


@pytest.mark.parametrize(
    "keep",
    [lambda n: 3, lambda n: 8, lambda n: 8 + 2, lambda n: 8 + 20, lambda n: n - 13 - 1, lambda n: n - 1],
    ids=["in-timestamp", "before-packet", "in-v2-header", "in-payload", "in-crc", "in-signature"],
)
def test_read_tlog_on_truncated_file_names_the_offset(tmp_path, keep):
    path = tmp_path / "cut.tlog"
    last_offset = _write_three(path)[-1]
    data = path.read_bytes()
    last_record_bytes = len(data) - last_offset
    path.write_bytes(data[: last_offset + keep(last_record_bytes)])

    with pytest.raises(ValueError, match=rf"truncated .* byte offset {last_offset}\b"):
        read_tlog(path)


def test_read_tlog_on_garbage_names_the_offset(tmp_path):
    path = tmp_path / "bad.tlog"
    offsets = _write_three(path)
    data = bytearray(path.read_bytes())
    data[offsets[1] + 8] = 0x55   # not a MAVLink magic
    path.write_bytes(bytes(data))

    with pytest.raises(ValueError, match=rf"byte offset {offsets[1]}\b.*0x55"):
        read_tlog(path)


def test_read_tlog_of_empty_file_is_empty(tmp_path):
    path = tmp_path / "empty.tlog"
    TlogWriter(path).close()
    assert path.stat().st_size == 0
    assert read_tlog(path) == []


@pytest.mark.parametrize(
    "make_bad",
    [lambda p: b"", lambda p: b"\x55" * 20, lambda p: p[0] + p[1], lambda p: p[1][:-1]],
    ids=["empty", "no-magic", "two-packets", "cut-packet"],
)
def test_tlog_write_refuses_anything_but_one_whole_packet(tmp_path, make_bad):
    bad = make_bad([pkt for _, _, pkt in sample_packets()])
    with TlogWriter(tmp_path / "run.tlog") as tlog:
        with pytest.raises(ValueError, match="not one complete MAVLink packet"):
            tlog.write(T0_UNIX_S, bad)
        assert tlog.packets_written == 0 and tlog.bytes_written == 0


@pytest.mark.parametrize("t_s", [-1.0, float("nan"), float("inf")])
def test_bad_timestamps_are_refused(tmp_path, t_s):
    pkt = sample_packets()[0][2]
    with TlogWriter(tmp_path / "a.tlog") as tlog, PcapWriter(tmp_path / "a.pcap") as pcap:
        with pytest.raises(ValueError, match="timestamp"):
            tlog.write(t_s, pkt)
        with pytest.raises(ValueError, match="timestamp"):
            pcap.write(t_s, GCS, ("127.0.0.1", 14555), pkt)
        assert tlog.packets_written == pcap.packets_written == 0


# --- pcap ------------------------------------------------------------------------------------

def pcap_records() -> list[tuple[float, tuple[str, int], tuple[str, int], bytes, bool]]:
    """(t, src, dst, datagram, dropped): vehicle<->GCS traffic, some dropped, odd and even lengths."""
    pkts = [pkt for _, _, pkt in sample_packets()]
    vehicle = [("127.0.0.1", 14555 + i) for i in range(3)]
    records = []
    for i, pkt in enumerate(pkts):
        src, dst = (vehicle[i % 3], GCS) if i % 2 == 0 else (GCS, vehicle[i % 3])
        records.append((TIMESTAMPS_S[i], src, dst, pkt, i in (1, 4)))
    records.append((T0_UNIX_S + 1.0, ("10.1.2.3", 40000), ("192.168.7.200", 14550), pkts[0] + pkts[2], False))
    records.append((T0_UNIX_S + 1.5, ("127.0.0.1", 1), ("127.0.0.1", 65535), b"", True))
    return records


def write_pcap(path: Path, records) -> PcapWriter:
    with PcapWriter(path) as pcap:
        for t, src, dst, datagram, dropped in records:
            pcap.write(t, src, dst, datagram, dropped=dropped)
    return pcap


def test_pcap_decodes_in_tshark_with_valid_checksums_addresses_ttl_payload_and_time(tmp_path):
    records = pcap_records()
    path = tmp_path / "run.pcap"
    pcap = write_pcap(path, records)
    assert pcap.packets_written == len(records)
    assert pcap.bytes_written == path.stat().st_size

    rows = tshark_fields(path)

    assert len(rows) == len(records)
    for i, (row, (t, src, dst, datagram, dropped)) in enumerate(zip(rows, records)):
        assert int(row["frame.number"]) == i + 1
        assert epoch_to_us(row["frame.time_epoch"]) == exact_us(t)
        assert int(row["frame.len"]) == 14 + 20 + 8 + len(datagram)
        assert (row["eth.src"], row["eth.dst"], row["eth.type"]) == ("00:00:00:00:00:00",) * 2 + ("0x0800",)
        assert (row["ip.src"], int(row["udp.srcport"])) == src
        assert (row["ip.dst"], int(row["udp.dstport"])) == dst
        assert int(row["ip.ttl"]) == (0 if dropped else 64)
        assert int(row["ip.id"], 16) == i
        assert (row["ip.flags.df"], row["ip.proto"]) in {("1", "17"), ("True", "17")}
        assert int(row["udp.length"]) == 8 + len(datagram)
        assert bytes.fromhex(row["udp.payload"]) == datagram
        assert row["ip.checksum.status"] == CHECKSUM_GOOD, row
        assert row["udp.checksum.status"] == CHECKSUM_GOOD, row


def test_pcap_ttl_display_filters_select_dropped_and_delivered(tmp_path):
    records = pcap_records()
    path = tmp_path / "run.pcap"
    write_pcap(path, records)
    dropped = [i + 1 for i, r in enumerate(records) if r[4]]
    delivered = [i + 1 for i, r in enumerate(records) if not r[4]]
    assert dropped and delivered

    assert tshark_frame_numbers(path, "ip.ttl == 0") == dropped
    assert tshark_frame_numbers(path, "ip.ttl != 0") == delivered


def test_pcap_has_no_malformed_frames_and_no_warnings(tmp_path):
    path = tmp_path / "run.pcap"
    write_pcap(path, pcap_records())

    assert tshark_frame_numbers(path, "_ws.malformed") == []
    # Checksum errors are expert infos of severity error; TTL 0 only adds a note.
    assert tshark_frame_numbers(path, "_ws.expert.severity >= warning") == []
    assert tshark_frame_numbers(path, "ip.checksum.status != 1 || udp.checksum.status != 1") == []
    assert tshark_frame_numbers(path, "ip && udp") == list(range(1, len(pcap_records()) + 1))


def test_pcap_udp_checksum_that_computes_to_zero_is_sent_as_ffff(tmp_path):
    src, dst = ("127.0.0.1", 14550), ("127.0.0.1", 14555)
    base = b"\x12\x34\x56"
    udp_length = 8 + len(base) + 3
    pseudo_and_header = (
        bytes([127, 0, 0, 1, 127, 0, 0, 1, 0, 17]) + udp_length.to_bytes(2, "big")
        + struct.pack("!HHHH", src[1], dst[1], udp_length, 0)
    )
    # Pad to a word boundary, then append the partial sum's own checksum: the sum becomes 0xFFFF.
    partial = pseudo_and_header + base + b"\x00"
    datagram = base + b"\x00" + naive_checksum(partial).to_bytes(2, "big")
    assert naive_checksum(pseudo_and_header + datagram) == 0   # the case RFC 768 sends as 0xFFFF

    path = tmp_path / "zero.pcap"
    write_pcap(path, [(T0_UNIX_S, src, dst, datagram, False)])

    (row,) = tshark_fields(path)
    assert row["udp.checksum"] == "0xffff"
    assert row["udp.checksum.status"] == CHECKSUM_GOOD


def test_pcap_file_header_is_classic_usec_ethernet(tmp_path):
    path = tmp_path / "empty.pcap"
    pcap = PcapWriter(path)
    pcap.close()
    header = path.read_bytes()
    assert header == struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 262144, 1)
    assert pcap.bytes_written == 24 and pcap.packets_written == 0
    assert tshark("-r", str(path), "-T", "fields", "-e", "frame.number") == ""


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_internet_checksum_matches_textbook_rfc1071(data):
    assert _internet_checksum(data) == naive_checksum(data)


def test_pcap_ip_id_wraps_at_16_bits(tmp_path):
    path = tmp_path / "wrap.pcap"
    with PcapWriter(path) as pcap:
        for i in range(65537):
            pcap.write(T0_UNIX_S, GCS, GCS, b"x", dropped=False)
    data = path.read_bytes()
    record_bytes = 16 + 14 + 20 + 8 + 1
    ip_id_at = 24 + 16 + 14 + 4
    ip_ids = [struct.unpack_from("!H", data, ip_id_at + k * record_bytes)[0] for k in (0, 1, 65535, 65536)]
    assert ip_ids == [0, 1, 65535, 0]


@pytest.mark.parametrize(
    "address",
    ["localhost", "::1", "fe80::1", "127.0.0.256", "127.1", "", " 127.0.0.1", 0x7F000001, None],
)
@pytest.mark.parametrize("side", ["src", "dst"])
def test_pcap_refuses_non_ipv4_addresses(tmp_path, address, side):
    with PcapWriter(tmp_path / "run.pcap") as pcap:
        endpoints = {"src": GCS, "dst": GCS, side: (address, 14550)}
        with pytest.raises(ValueError, match=rf"{side} address .*IPv4"):
            pcap.write(T0_UNIX_S, endpoints["src"], endpoints["dst"], b"hi")
        assert pcap.packets_written == 0


@pytest.mark.parametrize("endpoint", [("127.0.0.1", -1), ("127.0.0.1", 65536), ("127.0.0.1", "14550"), "127.0.0.1"])
def test_pcap_refuses_bad_ports_and_shapes(tmp_path, endpoint):
    with PcapWriter(tmp_path / "run.pcap") as pcap:
        with pytest.raises(ValueError, match="dst"):
            pcap.write(T0_UNIX_S, GCS, endpoint, b"hi")


def test_pcap_refuses_datagram_too_big_for_ipv4(tmp_path):
    with PcapWriter(tmp_path / "run.pcap") as pcap:
        pcap.write(T0_UNIX_S, GCS, GCS, bytes(65507))
        with pytest.raises(ValueError, match="65508 bytes"):
            pcap.write(T0_UNIX_S, GCS, GCS, bytes(65508))
        assert pcap.packets_written == 1


# --- shared behaviour ------------------------------------------------------------------------

def test_same_records_give_byte_identical_files(tmp_path):
    samples = sample_packets()
    for run in ("a", "b"):
        with TlogWriter(tmp_path / f"{run}.tlog") as tlog:
            for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples):
                tlog.write(t, pkt)
        write_pcap(tmp_path / f"{run}.pcap", pcap_records())

    assert (tmp_path / "a.tlog").read_bytes() == (tmp_path / "b.tlog").read_bytes()
    assert (tmp_path / "a.pcap").read_bytes() == (tmp_path / "b.pcap").read_bytes()
    assert (tmp_path / "a.pcap").stat().st_size > 24 * 10


WRITERS = [TlogWriter, PcapWriter]


@pytest.mark.parametrize("writer", WRITERS, ids=lambda w: w.__name__)
@pytest.mark.parametrize(
    "make_path, error",
    [
        (lambda d: d / "no-such-run-dir" / "capture", FileNotFoundError),
        (lambda d: d / "a-file" / "capture", NotADirectoryError),
        (lambda d: d, IsADirectoryError),
    ],
    ids=["missing-dir", "parent-is-file", "path-is-dir"],
)
def test_unusable_path_raises_at_construction_naming_it(tmp_path, writer, make_path, error):
    (tmp_path / "a-file").write_bytes(b"")
    path = make_path(tmp_path)
    with pytest.raises(error) as excinfo:
        writer(path)
    assert str(path) in str(excinfo.value)
    assert "run directory" in str(excinfo.value)
    assert not (tmp_path / "no-such-run-dir").exists()   # the writer does not create directories


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
@pytest.mark.parametrize("writer", WRITERS, ids=lambda w: w.__name__)
def test_read_only_directory_raises_at_construction(tmp_path, writer):
    run_dir = tmp_path / "ro"
    run_dir.mkdir(mode=0o500)
    with pytest.raises(PermissionError, match=str(run_dir)):
        writer(run_dir / "capture")


def test_flush_without_close_lets_another_reader_see_everything(tmp_path):
    samples = sample_packets()
    tlog_path, pcap_path = tmp_path / "run.tlog", tmp_path / "run.pcap"
    tlog, pcap = TlogWriter(tlog_path), PcapWriter(pcap_path)
    try:
        for t, (_, _, pkt) in zip(TIMESTAMPS_S, samples):
            tlog.write(t, pkt)
            pcap.write(t, GCS, ("127.0.0.1", 14555), pkt, dropped=False)
        # Buffered: nothing reached the file yet (this is the point of not flushing per packet).
        assert tlog_path.stat().st_size == 0
        assert pcap_path.stat().st_size == 0

        tlog.flush()
        pcap.flush(fsync=True)

        assert tlog_path.stat().st_size == tlog.bytes_written
        assert pcap_path.stat().st_size == pcap.bytes_written
        assert [pkt for _, pkt in read_tlog(tlog_path)] == [pkt for _, _, pkt in samples]
        assert tshark_frame_numbers(pcap_path, "udp") == list(range(1, len(samples) + 1))
        assert not tlog.closed and not pcap.closed
    finally:
        tlog.close()
        pcap.close()
    assert tlog.closed and pcap.closed
    tlog.close()   # idempotent


def test_context_manager_closes_and_counts(tmp_path):
    pkt = sample_packets()[0][2]
    with TlogWriter(tmp_path / "run.tlog") as tlog:
        for i in range(100):
            tlog.write(T0_UNIX_S + i, pkt)
        assert not tlog.closed
    assert tlog.closed
    assert tlog.packets_written == 100
    assert tlog.bytes_written == 100 * (8 + len(pkt)) == (tmp_path / "run.tlog").stat().st_size
    with pytest.raises(ValueError):
        tlog.write(T0_UNIX_S, pkt)
