"""A link-model plug-in for tests: drops every COMMAND_ACK (a radio that eats the small answers)."""
from __future__ import annotations

COMMAND_ACK = 77


class DropCommandAcks:
    """Every datagram through unchanged at once, except MAVLink 2 COMMAND_ACK frames, which are lost."""

    def __init__(self, after_s: float = 0.0) -> None:
        self.after_s = after_s
        self.dropped = 0

    def transmit(self, datagram: bytes, now: float, rng) -> list:
        if now >= self.after_s and datagram[:1] == b"\xfd" and len(datagram) > 9 \
                and int.from_bytes(datagram[7:10], "little") == COMMAND_ACK:
            self.dropped += 1
            return []
        return [(now, datagram)]
