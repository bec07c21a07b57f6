"""MAVLink 2 message signing, sans-I/O, on frame bytes (mavlink.io/en/guide/message_signing.html).

A signed frame is an ordinary MAVLink 2 frame with incompat flag 0x01 set (so its CRC changes) and
13 bytes appended: link id (1), timestamp (6, little-endian, 10 µs units since 2015-01-01 UTC) and
the first 6 bytes of SHA-256(key + frame-up-to-and-including-the-timestamp).

Pieces, each usable alone:

* key files: `create_key_file` (32 random bytes, mode 0600 from the first instant) and
  `load_key_file` (refuses files others can read, or of the wrong size);
* `SigningTimestamp`: the one timestamp source of a process, strictly increasing over every
  signed frame of every link, never behind the injected clock nor behind the newest timestamp
  of a correctly signed frame received;
* `sign_frame`: signs an already packed, unsigned MAVLink 2 frame;
* `SignatureVerifier`: accepts or names the reason to drop each incoming frame;
* `Signing` / `LinkSigner`: one per process / one per link (endpoint), tying the above together.

Timestamp rules, as the spec words them, and where it leaves room:

* per stream (sysid, compid, link id) a frame is accepted only if its timestamp is greater than
  the stream's last accepted one. The spec says "rejected if it is smaller"; a sender must add at
  least 1 per frame, so an equal timestamp is a duplicate or a replay and is rejected too
  (pymavlink and the C library do the same);
* the first frame of a stream is accepted if its timestamp is not more than one minute (6,000,000
  ticks) behind the local timestamp. Like the C library we apply the one-minute rule to new streams
  only: a known stream is held to its own last timestamp, which is stricter;
* the local timestamp is replaced by a correctly signed frame's timestamp when that is greater.

Order matters (pymavlink gets it wrong): the signature is verified before anything else, and
stream state and the local timestamp change only for frames that verified. Otherwise one forged
frame carrying a far-future timestamp would make every genuine frame of that stream look replayed.

The allow-list names messages accepted *unsigned* (RADIO_STATUS by default: telemetry radios inject
it and cannot sign). A signed frame must verify whatever its message id. Such a message is delivered
to the application marked (`accepted_unsigned(msg)` is True) and nothing else believes it: an
endpoint takes no route, peer record, broadcast destination or liveness from it, since anyone can
send it under any sysid.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
from collections import Counter
from pathlib import Path
from typing import Iterable, Protocol

from .codec import mavlink

KEY_LEN = 32
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
MAVLINK_EPOCH_UNIX_S = 1_420_070_400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # 10 µs units
NEW_STREAM_WINDOW_TICKS = 6_000_000  # one minute
MAX_TIMESTAMP = (1 << 48) - 1
DEFAULT_ALLOW_UNSIGNED = ("RADIO_STATUS",)

_MAGIC_V2 = 0xFD
_HEADER_LEN = 10
_CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink.mavlink_map.items()}
_CRC_LINK_TIMESTAMP = struct.Struct("<HBQ")  # CRC, link id, timestamp (the top 2 bytes cut off: 48 bits)
_mcrf4xx = getattr(mavlink, "mcrf4xx", None)  # pymavlink's C CRC (fastcrc) when installed


def _crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum)."""
    if _mcrf4xx is not None:
        return _mcrf4xx(data, 0xFFFF)
    return mavlink.x25crc(data).crc


class KeyFileError(ValueError):
    """A signing key file cannot be created or used; the message says why and what to do."""


# ----------------------------------------------------------------------------- key files
def create_key_file(path: str | Path) -> bytes:
    """Write 32 random bytes to a new file readable only by its owner; returns the key.

    O_EXCL: never overwrite an existing key (vehicles may already hold it). The mode is given to
    open() itself, so the file is never group- or world-readable, not even for an instant."""
    path = Path(path)
    key = secrets.token_bytes(KEY_LEN)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: already exists; not overwriting a signing key "
                           f"(remove it first if you really mean to replace it)") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot create the key file ({exc.strerror})") from None
    try:
        os.fchmod(fd, 0o600)  # a umask can only remove bits; this states the intent
        written = os.write(fd, key)
        if written != KEY_LEN:
            raise KeyFileError(f"{path}: short write ({written} of {KEY_LEN} bytes)")
        os.fsync(fd)
    finally:
        os.close(fd)
    return key


def load_key_file(path: str | Path) -> bytes:
    """The 32-byte key in `path`. Refuses a file that group or others may read, a file that is not
    a regular file, and a file of any other size."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the signing key file ({exc.strerror}); "
                           f"create one with `formation keygen {path}`") from None
    try:
        st = os.fstat(fd)  # of the file we opened, not of whatever the name points to later
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{path}: not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(f"{path}: readable or writable by group/others (mode "
                               f"{stat.S_IMODE(st.st_mode):04o}); a signing key must be private: chmod 600 {path}")
        data = os.read(fd, KEY_LEN + 1)
    finally:
        os.close(fd)
    if len(data) != KEY_LEN:
        raise KeyFileError(f"{path}: a signing key is exactly {KEY_LEN} bytes, this file has "
                           f"{'more' if len(data) > KEY_LEN else len(data)}")
    return data


def message_ids(names: Iterable[str], where: str = "allow_unsigned") -> frozenset[int]:
    """MAVLink message names ('RADIO_STATUS') -> ids, with an error naming an unknown one."""
    out = set()
    for name in names:
        if not isinstance(name, str) or not hasattr(mavlink, f"MAVLINK_MSG_ID_{name}"):
            raise ValueError(f"{where}: no MAVLink message called {name!r}")
        out.add(getattr(mavlink, f"MAVLINK_MSG_ID_{name}"))
    return frozenset(out)


# ----------------------------------------------------------------------------- timestamps
class Clock(Protocol):
    def time(self) -> float: ...


class SigningTimestamp:
    """The local signing timestamp of one process, shared by all its links.

    `clock.time()` is seconds on the clock's own base and `epoch_unix_s` the UNIX time of that
    base's zero (virtual clock: protocol.netsim.DEFAULT_EPOCH_S; the asyncio loop:
    time.time() - loop.time()). Not persisted: we start from the clock, which on the hosts we run
    on is the real-time clock, so a restarted process does not fall behind its previous streams."""

    __slots__ = ("_clock", "_offset_ticks", "_last")

    def __init__(self, clock: Clock, epoch_unix_s: float) -> None:
        self._clock = clock
        self._offset_ticks = round((epoch_unix_s - MAVLINK_EPOCH_UNIX_S) * TICKS_PER_S)
        if self._offset_ticks < 0:
            raise ValueError(f"epoch_unix_s {epoch_unix_s} is before the MAVLink signing epoch (2015-01-01)")
        self._last = 0

    def clock_ticks(self, now: float | None = None) -> int:
        """The clock's time (now, or the clock read) in signing ticks."""
        t = self._clock.time() if now is None else now
        return self._offset_ticks + int(t * TICKS_PER_S)

    def current(self, now: float | None = None) -> int:
        """The local timestamp: the clock, or the newest timestamp used or accepted if that is ahead."""
        ticks = self.clock_ticks(now)
        return ticks if ticks > self._last else self._last

    def next(self) -> int:
        """The timestamp for the next signed frame: greater than every one before it."""
        ticks = self.clock_ticks()
        last = self._last + 1
        t = ticks if ticks > last else last
        if t > MAX_TIMESTAMP:
            raise OverflowError("signing timestamp exceeds 48 bits")
        self._last = t
        return t

    def observe(self, timestamp: int) -> None:
        """A correctly signed frame carried `timestamp` (never call this for one that did not verify)."""
        if timestamp > self._last:
            self._last = timestamp


# ----------------------------------------------------------------------------- signing
def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """Sign an unsigned MAVLink 2 frame (as packed): set incompat flag 0x01, recompute the CRC with
    the message's CRC_EXTRA, append link id, timestamp and signature."""
    n = len(frame)
    if n < _HEADER_LEN + 2 or frame[0] != _MAGIC_V2:
        raise ValueError("only MAVLink 2 frames can be signed")
    if n != _HEADER_LEN + frame[1] + 2 or frame[2] & IFLAG_SIGNED:
        raise ValueError("not a whole unsigned MAVLink 2 frame (already signed, or the length byte disagrees)")
    if len(key) != KEY_LEN:
        raise ValueError(f"a signing key is {KEY_LEN} bytes, got {len(key)}")
    if not 0 <= link_id <= 255 or not 0 <= timestamp <= MAX_TIMESTAMP:
        raise ValueError(f"link_id must be 0..255 and timestamp 0..2^48-1, got {link_id}, {timestamp}")
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    crc_extra = _CRC_EXTRA.get(msg_id)
    if crc_extra is None:
        raise ValueError(f"unknown message id {msg_id}: no CRC_EXTRA to sign it with")
    # The flag is in the CRC'd header, so the CRC is computed afresh (not patched from the old one).
    body = bytearray(frame[:-2])
    body[2] |= IFLAG_SIGNED
    signed = body + _CRC_LINK_TIMESTAMP.pack(_crc16(body[1:] + crc_extra), link_id, timestamp)[:9]
    return bytes(signed + hashlib.sha256(key + signed).digest()[:6])


def signature_fields(frame: bytes) -> tuple[int, int]:
    """(link id, timestamp) of a signed frame."""
    return frame[-13], int.from_bytes(frame[-12:-6], "little")


def accepted_unsigned(msg) -> bool:
    """True if signing is on and `msg` was accepted without a signature, only because the allow-list
    names its type (protocol.codec.FrameParser marks it): it is not authenticated, so its sender and
    content are claims. False for verified frames and whenever signing is off."""
    return getattr(msg, "_accepted_unsigned", False)


class SignatureVerifier:
    """Decides, frame by frame, whether a received frame is accepted; counts every refusal.

    `check` returns None (accept) or a drop reason: 'unsigned' (and not on the allow-list),
    'bad_signature' (forged, corrupted, or another key), 'replayed' (not newer than its stream's
    last accepted frame), 'stale_timestamp' (a new stream more than a minute behind us)."""

    REASONS = ("unsigned", "bad_signature", "replayed", "stale_timestamp")

    def __init__(self, key: bytes, timestamp: SigningTimestamp,
                 allow_unsigned_ids: Iterable[int] = message_ids(DEFAULT_ALLOW_UNSIGNED)) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
            raise ValueError(f"a signing key is {KEY_LEN} bytes")
        self._key = bytes(key)
        self.timestamp = timestamp
        self.allow_unsigned_ids = frozenset(allow_unsigned_ids)
        self.streams: dict[tuple[int, int, int], int] = {}  # (sysid, compid, link id) -> last timestamp
        self.drops: Counter[str] = Counter()
        self.bad_signature_by_sysid: Counter[int] = Counter()  # claimed sysid: unauthenticated, for diagnosis
        self.accepted_signed = 0
        self.accepted_unsigned = 0

    def __repr__(self) -> str:  # never show the key
        return f"SignatureVerifier(streams={len(self.streams)}, drops={dict(self.drops)})"

    def check(self, frame: bytes, now: float | None = None) -> str | None:
        """Accept (None) or the reason to drop one whole frame (`now`: seconds on the timestamp's clock)."""
        signed = frame[0] == _MAGIC_V2 and frame[2] & IFLAG_SIGNED
        if not signed:
            msg_id = (frame[7] | (frame[8] << 8) | (frame[9] << 16)) if frame[0] == _MAGIC_V2 else frame[5]
            if msg_id in self.allow_unsigned_ids:
                self.accepted_unsigned += 1
                return None
            self.drops["unsigned"] += 1
            return "unsigned"
        # 1. The signature, before anything is believed or remembered.
        if len(frame) < _HEADER_LEN + 2 + SIGNATURE_LEN or not hmac.compare_digest(
                hashlib.sha256(self._key + frame[:-6]).digest()[:6], frame[-6:]):
            self.drops["bad_signature"] += 1
            self.bad_signature_by_sysid[frame[5]] += 1
            return "bad_signature"
        # 2. Only now the timestamp rules, and only now any state change.
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[5], frame[6], link_id)
        last = self.streams.get(stream)
        if last is None:
            if ts + NEW_STREAM_WINDOW_TICKS < self.timestamp.current(now):
                self.drops["stale_timestamp"] += 1
                return "stale_timestamp"
        elif ts <= last:
            self.drops["replayed"] += 1
            return "replayed"
        self.streams[stream] = ts
        self.timestamp.observe(ts)
        self.accepted_signed += 1
        return None

    def report(self) -> dict:
        """For summaries: what was accepted and what was refused, by reason."""
        return {"accepted_signed": self.accepted_signed, "accepted_unsigned": self.accepted_unsigned,
                "drops": {r: self.drops[r] for r in self.REASONS if self.drops[r]},
                "bad_signature_sysids": sorted(self.bad_signature_by_sysid),
                "streams": len(self.streams)}


class LinkSigner:
    """Signing for one link (endpoint): its link id, the process's key, timestamp and verifier."""

    __slots__ = ("_key", "link_id", "timestamp", "verifier")

    def __init__(self, key: bytes, link_id: int, timestamp: SigningTimestamp, verifier: SignatureVerifier) -> None:
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {link_id}")
        self._key = bytes(key)
        self.link_id = link_id
        self.timestamp = timestamp
        self.verifier = verifier

    def __repr__(self) -> str:
        return f"LinkSigner(link_id={self.link_id})"

    def sign(self, frame: bytes) -> bytes:
        return sign_frame(frame, self._key, self.link_id, self.timestamp.next())


class Signing:
    """One per process: the key, the process's timestamp source, one verifier shared by every link
    (so a frame captured on one link and replayed on another is still a replay), and link ids.

    Link ids: `link()` hands out 0, 1, 2, ... in the order the process opens its links (the ground
    station: link k for its k-th vehicle connection; a vehicle host: k for its k-th vehicle)."""

    def __init__(self, key: bytes, clock: Clock, epoch_unix_s: float,
                 allow_unsigned: Iterable[str] = DEFAULT_ALLOW_UNSIGNED) -> None:
        self.allow_unsigned = tuple(allow_unsigned)
        self.timestamp = SigningTimestamp(clock, epoch_unix_s)
        self.verifier = SignatureVerifier(key, self.timestamp, message_ids(self.allow_unsigned))
        self._key = bytes(key)
        self._next_link_id = 0

    def __repr__(self) -> str:
        return f"Signing(allow_unsigned={self.allow_unsigned}, links={self._next_link_id})"

    def link(self) -> LinkSigner:
        if self._next_link_id > 255:
            raise ValueError("a process signs on at most 256 links (MAVLink link ids are 8 bits)")
        signer = LinkSigner(self._key, self._next_link_id, self.timestamp, self.verifier)
        self._next_link_id += 1
        return signer

    def report(self) -> dict:
        return {"enabled": True, "allow_unsigned": list(self.allow_unsigned), **self.verifier.report()}
