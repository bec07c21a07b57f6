"""A companion's report of what it hears on the mesh, for its ground station: one TUNNEL message
(MAVLink common, id 385, targeted: the mesh relay delivers it to the ground station alone) per
second per companion, instead of a broadcast per neighbour that every neighbour would hear too.

Payload (private TUNNEL payload type, see gcs/formation_upload.py for the upload's): per neighbour
heard lately, 4 bytes: its sysid (uint8), the share of its frames that arrived in the last window
(uint8, 0..255 = 0..1) and the seconds since its last frame (uint16, centiseconds, saturating).
32 neighbours per message; more go in further messages.
"""
from __future__ import annotations

import struct

from protocol.codec import mavlink

LINK_REPORT_PAYLOAD_TYPE = 40018
_ENTRY = struct.Struct("<BBH")
PER_MESSAGE = 128 // _ENTRY.size


def messages(links: dict[int, tuple[float, float]], target_system: int) -> list:
    """TUNNEL messages reporting {neighbour sysid: (quality 0..1, age s)} to `target_system`."""
    entries = [_ENTRY.pack(sysid, round(min(max(q, 0.0), 1.0) * 255), min(round(age_s * 100), 0xFFFF))
               for sysid, (q, age_s) in sorted(links.items())]
    out = []
    for start in range(0, len(entries), PER_MESSAGE):
        payload = b"".join(entries[start:start + PER_MESSAGE])
        out.append(mavlink.MAVLink_tunnel_message(target_system, 0, LINK_REPORT_PAYLOAD_TYPE, len(payload),
                                                  list(payload.ljust(128, b"\0"))))
    return out


def decode(msg) -> list[tuple[int, float, float]] | None:
    """[(neighbour sysid, quality, age s)] of one report; None if it is not one (or is malformed)."""
    if msg.payload_type != LINK_REPORT_PAYLOAD_TYPE or msg.payload_length % _ENTRY.size:
        return None
    data = bytes(msg.payload[:msg.payload_length])
    return [(sysid, q / 255, cs / 100) for sysid, q, cs in _ENTRY.iter_unpack(data)]
