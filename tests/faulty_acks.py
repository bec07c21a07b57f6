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


COMMAND_LONG, SET_MESSAGE_INTERVAL = 76, 511


class DropStreamRequests:
    """Loses every SET_MESSAGE_INTERVAL (COMMAND_LONG 511) sent before `until_s`; the rest passes at once."""

    def __init__(self, until_s: float) -> None:
        self.until_s = until_s

    def transmit(self, datagram: bytes, now: float, rng) -> list:
        if now < self.until_s and datagram[:1] == b"\xfd" and len(datagram) >= 40 \
                and int.from_bytes(datagram[7:10], "little") == COMMAND_LONG \
                and int.from_bytes(datagram[38:40], "little") == SET_MESSAGE_INTERVAL:
            return []
        return [(now, datagram)]
