"""Formation biases d_i0 that change during flight (paper Fig. 12: the inter-distances are enlarged
while the fleet keeps following the reference).

A `BiasSchedule` starts from `initial` and applies changes one after another. Each change blends from
the biases in force when it starts to its new biases over `transition_s` with the quintic
(minimum-jerk) profile s(u) = 10u^3 - 15u^4 + 6u^5, u = (t - t_start) / transition_s, so d and ḋ are
continuous (ḋ is zero at both ends of a blend) and the new biases hold exactly once it is over.
Transitions may not overlap. transition_s = 0 is a step (d jumps, ḋ is reported as zero).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np


def _blend(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk s(u) and ds/du for u clipped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
    ds = 30.0 * u * u * (1.0 - u) * (1.0 - u)
    return s, ds


@dataclass(frozen=True)
class BiasChange:
    t_start_s: float
    biases: np.ndarray
    """(N, 2) the biases in force once the transition is over."""
    transition_s: float


class BiasSchedule:
    """Biases over time: `at(t_s) -> (d (N, 2), d_dot (N, 2))`; an array of K times gives (K, N, 2).

    changes: [(t_start_s, biases (N, 2), transition_s), ...] in time order; each starts no earlier
    than the previous transition ends."""

    def __init__(self, initial: Any, changes: Sequence[tuple[float, Any, float]] = ()):
        d0 = np.array(initial, dtype=float)
        if d0.ndim != 2 or d0.shape[1] != 2 or len(d0) == 0:
            raise ValueError(f"BiasSchedule: initial biases must have shape (N, 2), got {d0.shape}")
        if not np.isfinite(d0).all():
            raise ValueError("BiasSchedule: initial biases must be finite")
        parsed: list[BiasChange] = []
        for k, change in enumerate(changes):
            where = f"BiasSchedule: changes[{k}]"
            try:
                t_start, biases, transition = change
            except (TypeError, ValueError):
                raise ValueError(f"{where}: expected (t_start_s, biases, transition_s), got {change!r}") from None
            t_start = float(t_start)
            transition = float(transition)
            b = np.array(biases, dtype=float)
            if not math.isfinite(t_start):
                raise ValueError(f"{where}: t_start_s must be finite, got {t_start!r}")
            if not (math.isfinite(transition) and transition >= 0):
                raise ValueError(f"{where}: transition_s must be a finite time >= 0, got {transition!r}")
            if b.shape != d0.shape:
                raise ValueError(f"{where}: biases must have the initial shape {d0.shape}, got {b.shape}")
            if not np.isfinite(b).all():
                raise ValueError(f"{where}: biases must be finite")
            if parsed:
                prev = parsed[-1]
                prev_end = prev.t_start_s + prev.transition_s
                if t_start < prev_end or (t_start <= prev.t_start_s):
                    raise ValueError(f"{where}: starts at {t_start:g} s, before changes[{k - 1}] "
                                     f"(starting {prev.t_start_s:g} s) has finished at {prev_end:g} s; "
                                     f"changes must be in time order and not overlap")
            b.setflags(write=False)
            parsed.append(BiasChange(t_start, b, transition))
        d0.setflags(write=False)
        self.initial = d0
        self.changes: tuple[BiasChange, ...] = tuple(parsed)
        # Biases in force at the start of each change (the previous change's target).
        self._before = [d0] + [c.biases for c in parsed[:-1]]

    def _steady_at(self, t_s: Any) -> np.ndarray | None:
        """For a plain number t_s outside every transition (the ground station's usual cycle), the
        biases in force then (ḋ is zero); None when t_s is an array or falls inside a blend."""
        if not isinstance(t_s, (float, int)) or isinstance(t_s, bool):
            return None
        t = float(t_s)
        current = self.initial
        for change in self.changes:
            if not t >= change.t_start_s:  # NaN too, as the array path
                break
            if change.transition_s != 0 and (t - change.t_start_s) / change.transition_s < 1.0:
                return None
            current = change.biases
        return current

    @property
    def n(self) -> int:
        return len(self.initial)

    def at(self, t_s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        steady = self._steady_at(t_s)
        if steady is not None:
            return steady.copy(), np.zeros_like(steady)
        t = np.asarray(t_s, dtype=float)
        if t.ndim > 1:
            raise ValueError(f"t_s must be a scalar or a 1-D array of times, got shape {t.shape}")
        times = np.atleast_1d(t)
        d = np.broadcast_to(self.initial, (len(times),) + self.initial.shape).copy()
        d_dot = np.zeros_like(d)
        for before, change in zip(self._before, self.changes):
            started = times >= change.t_start_s
            if not started.any():
                break
            delta = change.biases - before
            if change.transition_s == 0:
                d[started] = change.biases
                d_dot[started] = 0.0
                continue
            u = (times - change.t_start_s) / change.transition_s
            done = u >= 1.0
            blending = started & ~done
            s, ds = _blend(u[blending])
            d[blending] = before + s[:, None, None] * delta
            d_dot[blending] = (ds / change.transition_s)[:, None, None] * delta
            d[done] = change.biases  # exactly, not before + 1.0 * delta
            d_dot[done] = 0.0
        if t.ndim == 0:
            return d[0], d_dot[0]
        return d, d_dot
