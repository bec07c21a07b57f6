"""Periodic message streams (HEARTBEAT at 1 Hz, telemetry at MAV_CMD_SET_MESSAGE_INTERVAL rates)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from .codec import mavlink

MessageProvider = Callable[[float], Optional[mavlink.MAVLink_message]]


@dataclass
class Stream:
    msg_id: int
    provider: MessageProvider
    default_interval_s: float | None  # None: not streamed unless requested
    interval_s: float | None
    next_due_s: float | None


class StreamTable:
    """Which messages to emit when. Providers build the message at send time from current state."""

    def __init__(self) -> None:
        self._streams: dict[int, Stream] = {}

    def register(self, msg_id: int, provider: MessageProvider, default_interval_s: float | None, now: float) -> None:
        self._streams[msg_id] = Stream(msg_id, provider, default_interval_s, default_interval_s,
                                       None if default_interval_s is None else now)

    def provider(self, msg_id: int) -> MessageProvider | None:
        s = self._streams.get(msg_id)
        return s.provider if s else None

    def set_interval(self, msg_id: int, interval_us: float, now: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 disables, 0 restores the default, >0 sets.

        Returns False if this endpoint cannot produce the message (the caller ACKs UNSUPPORTED)."""
        s = self._streams.get(msg_id)
        if s is None:
            return False
        if interval_us < 0:
            s.interval_s = None
        elif interval_us == 0:
            s.interval_s = s.default_interval_s
        else:
            s.interval_s = interval_us * 1e-6
        s.next_due_s = None if s.interval_s is None else now
        return True

    def interval_s(self, msg_id: int) -> float | None:
        s = self._streams.get(msg_id)
        return s.interval_s if s else None

    def next_deadline(self) -> float | None:
        due = [s.next_due_s for s in self._streams.values() if s.next_due_s is not None]
        return min(due) if due else None

    def due(self, now: float) -> list[Stream]:
        """Streams due at `now`, each advanced by one interval (skipping missed slots, no bursts)."""
        out = []
        for s in self._streams.values():
            if s.next_due_s is not None and s.next_due_s <= now:
                out.append(s)
                nxt = s.next_due_s + s.interval_s
                s.next_due_s = nxt if nxt > now else now + s.interval_s
        return out
