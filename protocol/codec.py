"""pymavlink used purely as a codec.

We import one generated dialect module directly (ardupilotmega, a superset of common, so PX4 and
ArduPilot traffic both decode) instead of going through `mavutil`, whose process-wide globals and
MAVLINK20/MAVLINK_DIALECT environment variables switch behaviour for everything in the process.

`FrameParser` wraps one pymavlink parser per peer and turns everything pymavlink lets through that
is not a valid MAVLink 2 message into a counted drop reason:

* garbage, bad magic, bad CRC, wrong length, unknown incompat flags (pymavlink's "bad data");
* unknown message ids: pymavlink returns `MAVLink_unknown` *before* any CRC check, so such frames
  are unverified bytes and are dropped, never delivered;
* payload length 0: the spec always sends the first payload byte, and pymavlink would otherwise
  zero-fill and deliver an all-zero message (e.g. "fly to 0,0,0 in frame 0");
* MAVLink 1 frames, unless accepted explicitly;
* truncated frames at the end of a datagram;
* with a `verifier` (protocol.signing.SignatureVerifier): frames whose signature, timestamp or
  lack of signature it refuses, checked on the frame's exact bytes before the message is handed on.
  An unsigned frame it accepts (its message is on the allow-list) is handed on marked as such
  (`protocol.signing.accepted_unsigned`): it is not authenticated.

After a frame fails to decode, the parser moves to the byte after that frame's magic, so an
inflated length byte cannot swallow the valid packets that follow it in the same datagram.
Datagrams (UDP) are framed here and each candidate frame is handed to pymavlink's `decode`; byte
streams (TCP) go through pymavlink's own stream parser.
"""
from __future__ import annotations

from collections import Counter
from typing import Mapping

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from . import fastcodec

# pymavlink reads MAV_IGNORE_CRC from the environment at import; a stray variable must not turn
# CRC checking off for our endpoints.
mavlink.MAVLINK_IGNORE_CRC = 0
# The mark protocol.signing.accepted_unsigned reads: False unless a parser set it on a message (a
# class attribute, so that reading it on the usual message costs no failed lookup).
mavlink.MAVLink_message._accepted_unsigned = False

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
_HEADER_V1_MIN = mavlink.HEADER_LEN_V1 + 2  # pymavlink's initial expected_length

# Drop reasons, as counted per peer address. Keep these names stable: they appear in reports.
DROP_REASONS = (
    "bad_prefix",
    "bad_crc",
    "bad_length",
    "bad_incompat_flags",
    "bad_signature",  # signing: forged, corrupted or signed with another key
    "unsigned",  # signing: no signature and not on the allow-list
    "replayed",  # signing: timestamp not newer than its stream's last accepted one
    "stale_timestamp",  # signing: a new stream more than a minute behind our timestamp
    "undecodable",
    "truncated",
    "unknown_msgid",
    "empty_payload",
    "mavlink1",
    "parser_error",
)


def new_mav(system_id: int, component_id: int) -> mavlink.MAVLink:
    """A pymavlink codec object with no file attached: packs and parses bytes, does no I/O."""
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True  # return bad data as objects instead of raising
    return mav


def _reason_of_bad_data(text: str) -> str:
    # pymavlink reports decode failures only as strings; this maps them to counters (not dispatch).
    if text == "Bad prefix":
        return "bad_prefix"
    if "CRC" in text:
        return "bad_crc"
    if "length" in text:
        return "bad_length"
    if "incompat_flags" in text:
        return "bad_incompat_flags"
    if "signature" in text:
        return "bad_signature"
    return "undecodable"


def _plausible(data: bytes, i: int, size: int, v2: bool, flags: int) -> bool:
    """Known message id and a matching CRC: what decode would check, without its overhead."""
    msg_id = int.from_bytes(data[i + 7:i + 10], "little") if v2 else data[i + 5]
    cls = mavlink.mavlink_map.get(msg_id)
    if cls is None:
        return False
    end = i + size - (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags & 1 else 0)
    crc = _x25(data[i + 1:end - 2] + bytes((cls.crc_extra,)))
    return crc == data[end - 2] | (data[end - 1] << 8)


def _x25(buf: bytes) -> int:
    return mavlink.x25crc(buf).crc


class FrameParser:
    """Parser state for one peer address; errors here cannot affect another peer's stream.

    `datagram_framing=True` (UDP): every datagram holds whole packets, so bytes left over at its end
    are a truncated frame and are dropped. `False` (TCP): a frame may continue in the next chunk.
    `verifier`: signing is on; it may be shared by many parsers (one per process).
    `layouts`: the message types fastcodec decodes (`fastcodec.layouts_for(codec)`); pymavlink the rest.
    """

    __slots__ = ("_mav", "datagram_framing", "accept_mavlink1", "drops", "_resyncing", "verifier", "_now", "layouts")

    def __init__(self, datagram_framing: bool = True, accept_mavlink1: bool = False, verifier=None,
                 layouts: Mapping = fastcodec.LAYOUTS) -> None:
        self._mav = new_mav(0, 0)
        self.layouts = layouts
        self.datagram_framing = datagram_framing
        self.accept_mavlink1 = accept_mavlink1
        self.drops: Counter[str] = Counter()
        self._resyncing = False
        self.verifier = verifier
        self._now: float | None = None

    def feed(self, data: bytes, now: float | None = None) -> list[mavlink.MAVLink_message]:
        """Valid messages in `data`, in order; everything else is counted in `drops`. `now` is only
        needed with a verifier (the new-stream timestamp rule); without it the verifier's clock is read."""
        out: list[mavlink.MAVLink_message] = []
        self._now = now
        try:
            if self.datagram_framing:
                self._resyncing = False
                # The usual datagram: exactly one whole MAVLink 2 frame of a type fastcodec knows.
                # Anything else, or a frame that fails its CRC, takes the general scan (which counts it).
                n = len(data)
                if n >= 12 and data[0] == MAGIC_V2 and data[2] <= 1 and n == data[1] + 12 + 13 * data[2]:
                    layout = self.layouts.get(data[7] | data[8] << 8 | data[9] << 16)
                    if layout is not None:
                        m = fastcodec.decode(data, layout)
                        if m is not None:
                            self._accept(m, out)
                            return out
                self._scan_datagram(data, out)
            else:
                self._parse(data, out)
        except Exception:  # noqa: BLE001 - hostile input must never escape the endpoint
            self.drops["parser_error"] += 1
            self._mav = new_mav(0, 0)
        return out

    def _scan_datagram(self, data: bytes, out: list) -> None:
        """Frame a whole datagram ourselves and let pymavlink decode (CRC, length, signature) one
        candidate frame at a time. After a bad or truncated candidate the scan moves one byte past
        its magic, so packets behind an inflated length byte are still found; it costs at most one
        frame's length (<= 280 bytes) per magic byte, so crafted datagrams stay linear in size."""
        n = len(data)
        i = 0
        next_v2 = next_v1 = -1
        decode = self._mav.decode
        while i < n:
            if data[i] != MAGIC_V2 and data[i] != MAGIC_V1:
                if next_v2 < i:  # next magic bytes at or after i (n: none left)
                    next_v2 = data.find(b"\xfd", i) % (n + 1)
                if next_v1 < i:
                    next_v1 = data.find(b"\xfe", i) % (n + 1)
                j = min(next_v2, next_v1)
                self._count("bad_prefix")  # garbage up to the next magic byte (or the end)
                i = j
                if i >= n:
                    break
            v2 = data[i] == MAGIC_V2
            header = 10 if v2 else 6
            if n - i < 3:
                self._count("truncated")
                i += 1
                continue
            flags = data[i + 2] if v2 else 0
            size = header + data[i + 1] + 2 + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if flags & 1 else 0)
            if n - i < size:
                self._count("truncated")
                i += 1
                continue
            if flags & ~1:
                self._count("bad_incompat_flags")
                i += 1
                continue
            if self._resyncing and not _plausible(data, i, size, v2, flags):
                i += 1  # inside a damaged region: a cheap check before pymavlink's slower decode
                continue
            layout = self.layouts.get(int.from_bytes(data[i + 7:i + 10], "little")) if v2 else None
            if layout is not None:
                m = fastcodec.decode(data[i:i + size], layout)
                if m is None:
                    self._count("bad_crc")
                    i += 1
                    continue
                self._accept(m, out)
                i += size
                continue
            try:
                m = decode(bytearray(data[i:i + size]))
            except mavlink.MAVError as exc:
                self._count(_reason_of_bad_data(exc.message))
                i += 1
                continue
            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_UNKNOWN:
                self._count("unknown_msgid")  # returned before any CRC check: unverified bytes
                i += 1
                continue
            self._accept(m, out)
            i += size

    def _accept(self, m, out: list) -> None:
        self._resyncing = False
        if m._header.mlen == 0:
            self.drops["empty_payload"] += 1
        elif m._msgbuf[0] == MAGIC_V1 and not self.accept_mavlink1:
            self.drops["mavlink1"] += 1
        elif self.verifier is None:
            out.append(m)
        elif (reason := self.verifier.check(m._msgbuf, self._now)) is not None:
            self.drops[reason] += 1  # a whole, well-formed frame: the scan goes on after it
        else:
            if not m._header.incompat_flags & 1:
                # Accepted only because the allow-list names it: the mark protocol.signing.accepted_unsigned
                # reads, set in this rare case only, so verified frames and unsigned links pay nothing.
                m._accepted_unsigned = True
            out.append(m)

    def _parse(self, data: bytes, out: list) -> None:
        parse_char = self._mav.parse_char
        m = parse_char(data)
        while m is not None:
            msg_id = m._header.msgId if hasattr(m, "_header") else m.get_msgId()
            if msg_id < 0:  # pymavlink's BAD_DATA (-1) and UNKNOWN (-2) pseudo messages
                reason = "unknown_msgid" if msg_id == mavlink.MAVLINK_MSG_ID_UNKNOWN else _reason_of_bad_data(m.reason)
                self._count(reason)
                if reason != "bad_prefix":
                    # The claimed frame was consumed whole; put back all of it but its magic byte
                    # so a packet hidden behind an inflated length is still found.
                    self._replace_buffer(bytes(m.data[1:]) + self._pending_bytes())
            else:
                self._accept(m, out)
            m = parse_char(b"")

    def _count(self, reason: str) -> None:
        # One corrupted region counts once: bytes skipped while resynchronising inside it (and
        # false frame starts found there) are part of the same damage.
        if not self._resyncing:
            self.drops[reason] += 1
            self._resyncing = True

    # pymavlink keeps unparsed bytes in buf[buf_index:] and the length it waits for in
    # expected_length; these two helpers are the only places that touch them.
    def _pending_bytes(self) -> bytes:
        mav = self._mav
        return bytes(mav.buf[mav.buf_index:])

    def _replace_buffer(self, data: bytes) -> None:
        mav = self._mav
        mav.buf = bytearray(data)
        mav.buf_index = 0
        mav.expected_length = _HEADER_V1_MIN
