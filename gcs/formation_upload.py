"""The formation as mission data: what the ground station uploads to every onboard companion.

The payload is the resolved scenario (gcs.scenario.Scenario.as_dict, which from_dict reads back):
biases and their schedule, leaders, the reference r(t), the law's settings, rates, the mesh. It
travels as zlib-compressed JSON in TUNNEL messages (MAVLink common, id 385: a payload for one
target component), each carrying

    crc32 of the whole blob (uint32) | chunk index (uint16) | chunk count (uint16) | up to 120 bytes

under a private payload type (TUNNEL_PAYLOAD_TYPE: not registered with MAVLink, above the
registered range). A companion keeps chunks until it has them all for one crc, then checks the
crc and loads the scenario; it says what it holds in its HEARTBEAT's custom_mode (the crc, 0 for
none), which is how the ground station knows an upload arrived (it resends until then).
"""
from __future__ import annotations

import json
import struct
import zlib
from typing import Any, Mapping

from protocol.codec import mavlink

TUNNEL_PAYLOAD_TYPE = 40017
"""Our payload type in TUNNEL.payload_type (private; MAVLink registers values below 32768)."""
CHUNK_DATA_BYTES = 120
_HEADER = struct.Struct("<IHH")
MAX_CHUNKS = 2048  # 240 KB of compressed scenario: far beyond 254 vehicles with long bias schedules


def encode(formation: Mapping[str, Any]) -> tuple[int, list[bytes]]:
    """(crc32, chunk payloads) of a formation dict (JSON-safe)."""
    blob = zlib.compress(json.dumps(formation, sort_keys=True, separators=(",", ":")).encode(), 9)
    crc = zlib.crc32(blob)
    count = max(1, -(-len(blob) // CHUNK_DATA_BYTES))
    if count > MAX_CHUNKS:
        raise ValueError(f"the formation is {len(blob)} bytes compressed, more than {MAX_CHUNKS} chunks")
    return crc, [_HEADER.pack(crc, k, count) + blob[k * CHUNK_DATA_BYTES:(k + 1) * CHUNK_DATA_BYTES]
                 for k in range(count)]


def tunnel_messages(chunks: list[bytes], target_system: int, target_component: int) -> list:
    """The TUNNEL messages carrying `chunks` to one component."""
    out = []
    for chunk in chunks:
        out.append(mavlink.MAVLink_tunnel_message(target_system, target_component, TUNNEL_PAYLOAD_TYPE, len(chunk),
                                                  list(chunk.ljust(128, b"\0"))))
    return out


class Reassembler:
    """Collects TUNNEL chunks; `feed` returns the formation dict once one is complete and checks.
    Counters say what was refused (a chunk of the wrong type, garbage, a crc that does not check)."""

    def __init__(self) -> None:
        self.crc: int | None = None  # the upload being collected
        self.chunks: dict[int, bytes] = {}
        self.count = 0
        self.refused: dict[str, int] = {}

    def _refuse(self, why: str) -> None:
        self.refused[why] = self.refused.get(why, 0) + 1

    def feed(self, msg) -> tuple[int, dict] | None:
        """One TUNNEL message; (crc, formation) when this chunk completes an upload that checks."""
        if msg.payload_type != TUNNEL_PAYLOAD_TYPE:
            self._refuse("payload_type")
            return None
        length = msg.payload_length
        data = bytes(msg.payload[:length])
        if length < _HEADER.size or length > _HEADER.size + CHUNK_DATA_BYTES:
            self._refuse("length")
            return None
        crc, index, count = _HEADER.unpack_from(data)
        if not (0 < count <= MAX_CHUNKS and index < count):
            self._refuse("header")
            return None
        if crc != self.crc or count != self.count:  # a new upload supersedes a partial one
            self.crc, self.count, self.chunks = crc, count, {}
        self.chunks[index] = data[_HEADER.size:]
        if len(self.chunks) < count:
            return None
        blob = b"".join(self.chunks[k] for k in range(count))
        self.crc, self.count, self.chunks = None, 0, {}
        if zlib.crc32(blob) != crc:
            self._refuse("crc")
            return None
        try:
            formation = json.loads(zlib.decompress(blob))
        except (zlib.error, ValueError):
            self._refuse("decode")
            return None
        if not isinstance(formation, dict):
            self._refuse("decode")
            return None
        return crc, formation
