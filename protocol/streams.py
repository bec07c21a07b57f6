"""Periodic message streams (HEARTBEAT at 1 Hz, telemetry at MAV_CMD_SET_MESSAGE_INTERVAL rates)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

from .codec import mavlink

CATCH_UP_SLOTS = 3
MessageProvider = Callable[[float], Optional[mavlink.MAVLink_message]]


@dataclass(slots=True)  # attributes read per message: slots are faster to reach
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
        self._next: float | None = None  # cached earliest next_due_s (polled every tick)
        self._next_valid = False

    def register(self, msg_id: int, provider: MessageProvider, default_interval_s: float | None, now: float) -> None:
        self._streams[msg_id] = Stream(msg_id, provider, default_interval_s, default_interval_s,
                                       None if default_interval_s is None else now)
        self._next_valid = False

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
        old_due = s.next_due_s
        s.next_due_s = None if s.interval_s is None else now
        if old_due is not None and s.interval_s is not None and old_due > now:
            s.next_due_s = now + (old_due - now) % s.interval_s  # keep the stream's phase
        self._next_valid = False
        return True

    def stagger(self, fraction: float) -> None:
        """Shift every stream's phase by `fraction` of its interval, so that many endpoints on one
        host do not all send in the same tick (as independent vehicles would not)."""
        for s in self._streams.values():
            if s.next_due_s is not None and s.interval_s:
                s.next_due_s += (fraction % 1.0) * s.interval_s
        self._next_valid = False

    def interval_s(self, msg_id: int) -> float | None:
        s = self._streams.get(msg_id)
        return s.interval_s if s else None

    def next_deadline(self) -> float | None:
        if not self._next_valid:
            due = [s.next_due_s for s in self._streams.values() if s.next_due_s is not None]
            self._next = min(due) if due else None
            self._next_valid = True
        return self._next

    def due(self, now: float) -> list[Stream]:
        """Streams due at `now`, each advanced by one interval.

        At most one message per stream per call. A stream less than CATCH_UP_SLOTS behind keeps its
        schedule, so it catches up one slot per call and the average rate stays exact when the
        caller polls late; further behind, it restarts from now instead of bursting."""
        if self._next_valid and (self._next is None or self._next > now):
            return []  # the usual case: asked every tick, most ticks send nothing
        out = []
        earliest = None  # the new next deadline, found in the same pass (next_deadline asks every tick)
        for s in self._streams.values():
            due_s = s.next_due_s
            if due_s is None:
                continue
            if due_s <= now:
                out.append(s)
                nxt = due_s + s.interval_s
                due_s = s.next_due_s = nxt if nxt > now - CATCH_UP_SLOTS * s.interval_s else now + s.interval_s
            if earliest is None or due_s < earliest:
                earliest = due_s
        self._next, self._next_valid = earliest, True
        return out
