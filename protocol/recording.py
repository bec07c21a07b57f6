"""Capture files for a run: a MAVLink .tlog and a libpcap .pcap of the UDP traffic.

Both are formats users already open with their own tools, so their layout is fixed by those tools:

``.tlog`` (MAVProxy, QGroundControl, ``mavlogdump.py``, ``pymavlink.mavutil``)
    For each MAVLink packet: an 8-byte big-endian unsigned UNIX timestamp in microseconds,
    then the raw packet bytes (MAVLink v1 or v2, signed or not). No file header.

``.pcap`` (Wireshark, tshark, tcpdump)
    Classic libpcap (not pcapng): magic 0xa1b2c3d4 written little-endian, version 2.4,
    microsecond timestamps, snaplen 262144, link type LINKTYPE_ETHERNET (1). Every record
    is laid out exactly as a live ``dumpcap -i lo`` capture on Linux shows loopback traffic,
    so our files and a live capture decode the same way:

    * Ethernet II: destination and source MAC 00:00:00:00:00:00, ethertype IPv4 (0x0800);
    * IPv4: 20-byte header, DF set, IP ID incrementing by one per record (starting at 0,
      wrapping at 65536), protocol UDP, correct header checksum;
    * UDP: correct checksum over the IPv4 pseudo-header (unlike a live capture, where the
      kernel leaves checksums to "offload" and Wireshark reports them as bad);
    * the datagram bytes unchanged.

    **Dropped datagrams.** Datagrams that the link fault model dropped are recorded too,
    marked with IPv4 TTL = 0; delivered datagrams have TTL = 64. In Wireshark:

    * display filter ``ip.ttl == 0`` shows exactly the datagrams the fault model dropped;
    * display filter ``ip.ttl != 0`` shows exactly what the receiver was given.

    (Wireshark adds a "Time To Live only 0" note, ``ip.ttl.too_small``, to the dropped
    ones; that is expected, not a fault in the file.) Checksums are valid on every record;
    Wireshark only verifies them with ``-o ip.check_checksum:TRUE -o udp.check_checksum:TRUE``.

Timestamps are given as float UNIX seconds and stored as integer microseconds rounded with
``round()`` (not truncated), so the same records always give byte-identical files.

Files are opened at construction: a missing or unwritable directory fails there, before any
flight, never mid-run. The caller creates the run directory; an existing file is overwritten.
Writes are buffered (a run writes tens of thousands of packets per second); ``flush()``
hands the buffer to the OS so that other readers see everything written so far.

``read_tlog`` is a small reader for our own tests and tools that needs no pymavlink.
"""
from __future__ import annotations

import math
import os
import socket
import stat
import struct
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Self

__all__ = ["TlogWriter", "PcapWriter", "read_tlog", "trim_tlog", "whole_tlog_bytes"]

_BUFFER_BYTES = 1 << 20

# --- MAVLink framing (shared by the tlog writer's sanity check and read_tlog) ---------------
_MAVLINK_V1_MAGIC = 0xFE
_MAVLINK_V2_MAGIC = 0xFD
_MAVLINK_V1_OVERHEAD_BYTES = 8    # magic, len, seq, sysid, compid, msgid, crc(2)
_MAVLINK_V2_OVERHEAD_BYTES = 12   # magic, len, incompat, compat, seq, sysid, compid, msgid(3), crc(2)
_MAVLINK_V2_SIGNATURE_BYTES = 13  # link id, 48-bit timestamp, 48-bit signature
_MAVLINK_IFLAG_SIGNED = 0x01

_TLOG_TIMESTAMP = struct.Struct(">Q")

# --- pcap / Ethernet / IPv4 / UDP ---------------------------------------------------------
_PCAP_MAGIC_USEC = 0xA1B2C3D4
_PCAP_SNAPLEN_BYTES = 262144       # what dumpcap/tcpdump write for Linux `lo`
_LINKTYPE_ETHERNET = 1
_PCAP_FILE_HEADER = struct.Struct("<IHHiIII")   # magic, major, minor, thiszone, sigfigs, snaplen, linktype
_PCAP_RECORD_HEADER = struct.Struct("<IIII")    # ts_sec, ts_usec, incl_len, orig_len
_ETHERNET_HEADER = struct.Struct("!6s6sH")      # dst MAC, src MAC, ethertype
_IPV4_HEADER = struct.Struct("!BBHHHBBH4s4s")   # ver/ihl, tos, total len, id, flags/frag, ttl, proto, csum, src, dst
_UDP_HEADER = struct.Struct("!HHHH")            # src port, dst port, length, checksum
_UDP_PSEUDO_HEADER = struct.Struct("!4s4sBBH")  # src, dst, zero, proto, UDP length

_ETHERTYPE_IPV4 = 0x0800
_IPV4_VERSION_IHL = 0x45
_IPV4_FLAG_DF = 0x4000
_IPPROTO_UDP = 17
_TTL_DELIVERED = 64
_TTL_DROPPED = 0
_MAX_UDP_PAYLOAD_BYTES = 0xFFFF - _IPV4_HEADER.size - _UDP_HEADER.size   # 65507
_ETHERNET_IPV4_UDP_PREFIX = _ETHERNET_HEADER.pack(bytes(6), bytes(6), _ETHERTYPE_IPV4)


_TLOG_MAX_S = 1.8e13
"""Below 2**64 microseconds (1.8447e13 s) with margin: times under it need no further check."""


def _unix_s_to_us(t_unix_s: float) -> int:
    """Round (not truncate) to whole microseconds: the one conversion both writers use."""
    if not math.isfinite(t_unix_s) or t_unix_s < 0:
        raise ValueError(f"timestamp must be finite, non-negative UNIX seconds, got {t_unix_s!r}")
    return round(t_unix_s * 1_000_000)


def _mavlink_packet_length(buf: bytes, offset: int) -> int | None:
    """Length of the MAVLink packet starting at buf[offset], from its header.

    Returns None if the header itself is cut short; raises ValueError on an unknown magic byte.
    """
    magic = buf[offset] if offset < len(buf) else None
    if magic == _MAVLINK_V1_MAGIC:
        if offset + 2 > len(buf):
            return None
        return _MAVLINK_V1_OVERHEAD_BYTES + buf[offset + 1]
    if magic == _MAVLINK_V2_MAGIC:
        if offset + 3 > len(buf):
            return None
        length = _MAVLINK_V2_OVERHEAD_BYTES + buf[offset + 1]
        if buf[offset + 2] & _MAVLINK_IFLAG_SIGNED:
            length += _MAVLINK_V2_SIGNATURE_BYTES
        return length
    if magic is None:
        return None
    raise ValueError(f"no MAVLink magic (0xFE or 0xFD) at byte offset {offset}: found 0x{magic:02X}")


def _internet_checksum(data: bytes) -> int:
    """RFC 1071 checksum (ones' complement of the ones' complement sum of 16-bit words).

    Computed as the big-endian integer modulo 0xFFFF (65536 = 1 mod 65535, so that is the
    end-around-carry sum), with a non-zero sum of 0 mod 0xFFFF meaning 0xFFFF. One C-level
    bigint operation instead of a Python loop over words: the writer runs per datagram.
    """
    if len(data) % 2:
        data += b"\x00"
    value = int.from_bytes(data, "big")
    total = value % 0xFFFF
    if total == 0 and value != 0:
        total = 0xFFFF
    return 0xFFFF - total


def _ipv4_endpoint(endpoint: tuple[str, int], role: str) -> tuple[bytes, int]:
    """("127.0.0.1", 14550) -> (4 address bytes, port); hostnames and IPv6 are refused."""
    try:
        host, port = endpoint
    except (TypeError, ValueError):
        raise ValueError(f"{role} must be a (IPv4 address, port) tuple, got {endpoint!r}") from None
    if not isinstance(host, str):
        raise ValueError(f"{role} address must be an IPv4 literal string like '127.0.0.1', got {host!r}")
    try:
        address = socket.inet_pton(socket.AF_INET, host)
    except OSError:
        raise ValueError(
            f"{role} address {host!r} is not an IPv4 literal like '127.0.0.1' "
            "(hostnames and IPv6 cannot be recorded in the IPv4 pcap)"
        ) from None
    if not isinstance(port, int) or isinstance(port, bool) or not 0 <= port <= 0xFFFF:
        raise ValueError(f"{role} port must be an int in 0..65535, got {port!r}")
    return address, port


class _CaptureFile:
    """What both writers share: open at construction, buffered writes, counts, flush, close."""

    def __init__(self, path: str | os.PathLike[str], file_header: bytes = b"") -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb", buffering=_BUFFER_BYTES)
        except OSError as exc:
            # Same OSError subclass, clearer words: this is raised before any flight starts.
            raise type(exc)(
                exc.errno,
                f"cannot create capture file (does the run directory exist and is it writable?): {exc.strerror}",
                str(self.path),
            ) from exc
        self.packets_written = 0
        self.bytes_written = 0   # file bytes, headers included: equals the file size once flushed
        if file_header:
            self._file.write(file_header)
            self.bytes_written += len(file_header)

    def _write_record(self, record: bytes) -> None:
        self._file.write(record)
        self.packets_written += 1
        self.bytes_written += len(record)

    def flush(self, fsync: bool = False) -> None:
        """Hand buffered records to the OS (other readers then see them); fsync=True also waits for the disk."""
        self._file.flush()
        if fsync:
            os.fsync(self._file.fileno())

    @property
    def closed(self) -> bool:
        return self._file.closed

    def close(self) -> None:
        """Flush and close; calling it again does nothing."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class TlogWriter(_CaptureFile):
    """MAVLink telemetry log: (8-byte big-endian µs UNIX timestamp, packet) per MAVLink packet."""

    def write(self, t_unix_s: float, packet: bytes) -> None:
        """Record one complete MAVLink packet (v1 or v2) at UNIX time t_unix_s.

        Exactly one packet per call: anything else would make the whole tlog unreadable, so
        the header is checked against the length here rather than discovered by the user later.
        """
        packet = bytes(packet)
        try:
            expected_bytes = _mavlink_packet_length(packet, 0)
        except ValueError:
            expected_bytes = None
        if expected_bytes != len(packet):
            header_says = f"its header says {expected_bytes}" if expected_bytes else "no MAVLink v1/v2 header"
            raise ValueError(
                f"not one complete MAVLink packet: {len(packet)} bytes starting "
                f"{packet[:4].hex() or '(empty)'}, {header_says}"
            )
        self.write_frame(t_unix_s, packet)

    def write_frame(self, t_unix_s: float, frame: bytes) -> None:
        """Record a frame this process framed itself (our parser's output or our packer's), whose
        length is right by construction: `write` without re-reading its header (per packet, hot)."""
        if not 0.0 <= t_unix_s < _TLOG_MAX_S:  # the usual case in one comparison (NaN fails it too)
            t_us = _unix_s_to_us(t_unix_s)  # raises for NaN, inf and negative times
            if t_us >= 1 << 64:
                raise ValueError(f"timestamp {t_unix_s!r} s does not fit the tlog's 64-bit microseconds")
        record = _TLOG_TIMESTAMP.pack(round(t_unix_s * 1_000_000)) + frame  # as _unix_s_to_us rounds
        self._file.write(record)  # _write_record, inline: once per packet of the run
        self.packets_written += 1
        self.bytes_written += len(record)


class PcapWriter(_CaptureFile):
    """libpcap file of UDP/IPv4 datagrams, framed like a Linux loopback capture; dropped ones have TTL 0."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        header = _PCAP_FILE_HEADER.pack(_PCAP_MAGIC_USEC, 2, 4, 0, 0, _PCAP_SNAPLEN_BYTES, _LINKTYPE_ETHERNET)
        super().__init__(path, header)
        self._next_ip_id = 0

    def write(
        self,
        t_unix_s: float,
        src: tuple[str, int],
        dst: tuple[str, int],
        datagram: bytes,
        dropped: bool = False,
    ) -> None:
        """Record one UDP datagram sent from src to dst; dropped=True marks it with TTL 0."""
        src_addr, src_port = _ipv4_endpoint(src, "src")
        dst_addr, dst_port = _ipv4_endpoint(dst, "dst")
        datagram = bytes(datagram)
        if len(datagram) > _MAX_UDP_PAYLOAD_BYTES:
            raise ValueError(f"UDP datagram of {len(datagram)} bytes exceeds the IPv4 maximum {_MAX_UDP_PAYLOAD_BYTES}")
        t_us = _unix_s_to_us(t_unix_s)
        ts_sec, ts_usec = divmod(t_us, 1_000_000)
        if ts_sec >= 1 << 32:
            raise ValueError(f"timestamp {t_unix_s!r} s does not fit the pcap's 32-bit seconds")

        udp_length = _UDP_HEADER.size + len(datagram)
        pseudo_header = _UDP_PSEUDO_HEADER.pack(src_addr, dst_addr, 0, _IPPROTO_UDP, udp_length)
        udp_checksum = _internet_checksum(
            pseudo_header + _UDP_HEADER.pack(src_port, dst_port, udp_length, 0) + datagram
        )
        if udp_checksum == 0:
            udp_checksum = 0xFFFF   # 0 on the wire means "no checksum" (RFC 768)
        udp_header = _UDP_HEADER.pack(src_port, dst_port, udp_length, udp_checksum)

        ttl = _TTL_DROPPED if dropped else _TTL_DELIVERED
        ip_total_length = _IPV4_HEADER.size + udp_length
        ip_id = self._next_ip_id
        self._next_ip_id = (ip_id + 1) & 0xFFFF
        ip_fields = [_IPV4_VERSION_IHL, 0, ip_total_length, ip_id, _IPV4_FLAG_DF, ttl, _IPPROTO_UDP, 0, src_addr, dst_addr]
        ip_fields[7] = _internet_checksum(_IPV4_HEADER.pack(*ip_fields))
        ip_header = _IPV4_HEADER.pack(*ip_fields)

        frame_length = len(_ETHERNET_IPV4_UDP_PREFIX) + ip_total_length
        record_header = _PCAP_RECORD_HEADER.pack(ts_sec, ts_usec, frame_length, frame_length)
        self._write_record(record_header + _ETHERNET_IPV4_UDP_PREFIX + ip_header + udp_header + datagram)


def whole_tlog_bytes(buf: bytes) -> int:
    """Length of the longest prefix of `buf` made of whole tlog records (a write cut short by a
    full disk leaves a partial last record: truncating to this keeps the file readable)."""
    offset = 0
    while offset < len(buf):
        packet_offset = offset + _TLOG_TIMESTAMP.size
        try:
            packet_bytes = _mavlink_packet_length(buf, packet_offset)
        except ValueError:
            break
        if packet_bytes is None or packet_offset + packet_bytes > len(buf):
            break
        offset = packet_offset + packet_bytes
    return offset


def trim_tlog(path: str | os.PathLike[str]) -> int:
    """Cut a partial last record off the tlog at `path`; returns the bytes removed. Anything but a
    regular file (a device, a pipe) is left alone."""
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        return 0
    size = st.st_size
    with open(path, "rb") as f:
        keep = whole_tlog_bytes(f.read(size))
    if keep < size:
        os.truncate(path, keep)
    return size - keep


def read_tlog(path: str | os.PathLike[str]) -> list[tuple[float, bytes]]:
    """Split a tlog into (t_unix_s, packet) using MAVLink framing alone (no pymavlink, no CRC check).

    Raises ValueError naming the byte offset if a record is cut short or does not start a packet.
    """
    buf = Path(path).read_bytes()
    records: list[tuple[float, bytes]] = []
    offset = 0
    while offset < len(buf):
        packet_offset = offset + _TLOG_TIMESTAMP.size
        if packet_offset > len(buf):
            raise ValueError(
                f"{path}: truncated tlog record at byte offset {offset}: "
                f"{len(buf) - offset} of {_TLOG_TIMESTAMP.size} timestamp bytes"
            )
        (t_us,) = _TLOG_TIMESTAMP.unpack_from(buf, offset)
        try:
            packet_bytes = _mavlink_packet_length(buf, packet_offset)
        except ValueError as exc:
            raise ValueError(f"{path}: bad tlog record at byte offset {offset}: {exc}") from None
        if packet_bytes is None or packet_offset + packet_bytes > len(buf):
            raise ValueError(
                f"{path}: truncated tlog record at byte offset {offset}: MAVLink packet at byte offset "
                f"{packet_offset} needs {packet_bytes or 'more'} bytes, file has {len(buf) - packet_offset}"
            )
        end = packet_offset + packet_bytes
        records.append((t_us / 1_000_000, buf[packet_offset:end]))
        offset = end
    return records
