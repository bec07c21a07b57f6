"""How late a periodic task starts and how long it runs, measured on the clock it is given.

On the virtual clock every run starts on time and takes no time; in real time the same numbers say
whether a host kept its physics ticks or a ground station its control cycles. Fixed-width bins keep
the memory constant over hours of running; percentiles are read from the cumulative counts, to
within one bin (0.1 ms).
"""
from __future__ import annotations

import numpy as np

BIN_S = 1e-4
MAX_S = 2.0


class _Histogram:
    __slots__ = ("counts", "n", "max_s")

    def __init__(self) -> None:
        self.counts = np.zeros(int(MAX_S / BIN_S) + 1, dtype=np.int64)
        self.n = 0
        self.max_s = 0.0

    def add(self, value_s: float) -> None:
        value_s = max(value_s, 0.0)
        self.counts[min(int(value_s / BIN_S), len(self.counts) - 1)] += 1
        self.n += 1
        if value_s > self.max_s:
            self.max_s = value_s

    def percentile_s(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (the top bin: the maximum seen)."""
        if self.n == 0:
            return float("nan")
        k = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.n))
        return self.max_s if k >= len(self.counts) - 1 else min((k + 1) * BIN_S, self.max_s)

    def as_dict_ms(self) -> dict:
        return {f"p{q}": round(1e3 * self.percentile_s(q), 2) for q in (50, 95, 99)} | \
            {"max": round(1e3 * self.max_s, 2)}


MAX_LATE_KEPT = 10_000
"""Start times of late runs kept (when they happened: start-up, a burst, a stall of the machine)."""


class TickStats:
    """Runs of one periodic task: `record(due_s, start_s, end_s)` after each."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.runs = 0
        self.late = 0
        self.lateness = _Histogram()
        self.duration = _Histogram()
        self.late_at_s: list[float] = []  # due times of the first MAX_LATE_KEPT late runs

    def record(self, due_s: float, start_s: float, end_s: float) -> None:
        self.runs += 1
        lateness_s = start_s - due_s
        if lateness_s > self.period_s:
            self.late += 1  # started after the next run was already due: missed its slot
            if len(self.late_at_s) < MAX_LATE_KEPT:
                self.late_at_s.append(due_s)
        self.lateness.add(lateness_s)
        self.duration.add(end_s - start_s)

    def late_between(self, t0_s: float, t1_s: float) -> int:
        """Late runs due in [t0_s, t1_s] (of those kept)."""
        return sum(1 for t in self.late_at_s if t0_s <= t <= t1_s)

    def as_dict(self, with_times: bool = False) -> dict:
        out = {"period_ms": round(1e3 * self.period_s, 3), "runs": self.runs, "late": self.late,
               "late_fraction": (self.late / self.runs) if self.runs else 0.0,
               "lateness_ms": self.lateness.as_dict_ms(), "duration_ms": self.duration.as_dict_ms()}
        if with_times:
            out["late_due_s"] = [round(t, 4) for t in self.late_at_s]
        return out
