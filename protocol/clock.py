"""Clocks and the discrete-event scheduler.

Everything above the drivers takes time as an argument. Two time sources exist:

* real time: the asyncio event loop (`loop.time()`, monotonic seconds) schedules with `call_at`;
* virtual time: `VirtualScheduler`, a heap of (t, seq, callback) that jumps from event to event.

Both offer the same small surface (`time()`, `call_at()`, `call_later()` returning a handle with
`cancel()`), so the same runner code drives endpoints on either.
"""
from __future__ import annotations

import heapq
import itertools
import time
from typing import Any, Callable, Protocol


class Clock(Protocol):
    def time(self) -> float:
        """Seconds on this clock's time base (monotonic, not UNIX time)."""


class Scheduler(Clock, Protocol):
    def call_at(self, when: float, callback: Callable[..., Any], *args: Any) -> "TimerHandleLike": ...

    def call_later(self, delay: float, callback: Callable[..., Any], *args: Any) -> "TimerHandleLike": ...


class TimerHandleLike(Protocol):
    def cancel(self) -> None: ...


class WallClock:
    """Monotonic wall-clock seconds; the only place the core may learn real time."""

    def time(self) -> float:
        return time.monotonic()


class _VirtualHandle:
    __slots__ = ("when", "callback", "args", "cancelled")

    def __init__(self, when: float, callback: Callable[..., Any], args: tuple) -> None:
        self.when = when
        self.callback = callback
        self.args = args
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class VirtualScheduler:
    """Deterministic discrete-event scheduler: time only moves forward, ties run in scheduling order."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._heap: list[tuple[float, int, _VirtualHandle]] = []
        self._seq = itertools.count()
        self.events_run = 0

    def time(self) -> float:
        return self._now

    def call_at(self, when: float, callback: Callable[..., Any], *args: Any) -> _VirtualHandle:
        # An event in the past runs "now": virtual time never goes backwards.
        when = max(float(when), self._now)
        handle = _VirtualHandle(when, callback, args)
        heapq.heappush(self._heap, (when, next(self._seq), handle))
        return handle

    def call_later(self, delay: float, callback: Callable[..., Any], *args: Any) -> _VirtualHandle:
        return self.call_at(self._now + max(0.0, delay), callback, *args)

    def next_event_time(self) -> float | None:
        while self._heap and self._heap[0][2].cancelled:
            heapq.heappop(self._heap)
        return self._heap[0][0] if self._heap else None

    def run_until(self, t_end: float) -> None:
        """Run every event due at or before t_end, then leave the clock at t_end."""
        if t_end < self._now:
            raise ValueError(f"run_until({t_end}) is in the past (now is {self._now})")
        heap = self._heap
        while heap and heap[0][0] <= t_end:
            when, _, handle = heapq.heappop(heap)
            if handle.cancelled:
                continue
            self._now = when
            self.events_run += 1
            handle.callback(*handle.args)
        self._now = t_end

    def run_for(self, duration_s: float) -> None:
        self.run_until(self._now + duration_s)
