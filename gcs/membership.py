"""Who flew the formation, and for how long: each vehicle, the whole fleet, and why each one left.

The station feeds `FormationMembership.update` once per formation cycle with the formation time,
the mask of vehicles flying the formation in that cycle (ready, armed, in OFFBOARD/GUIDED, telemetry
fresh) and a function that says why a vehicle is out. Each cycle's mask holds from that cycle to the
next, so the times add up to the formation phase's length.

A ground station that resumed a formation in flight (distributed mode) counts from its first cycle
(`counted_from_t_s`): the shares are of the time it saw, not of time before it was there.

A run flew its formation when its formation phase ran to the end and the formation was held (at
least two vehicles in it, or the one vehicle of a fleet of one) for at least `min_held_share` of
that phase. Everything else is reported as not flown, with the reason (`verdict`).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np


class FormationMembership:
    def __init__(self, sysids: Sequence[int], min_held_share: float) -> None:
        self.sysids = list(sysids)
        self.min_held_share = min_held_share
        n = len(self.sysids)
        self.in_formation_s = np.zeros(n)  # per vehicle
        self.fleet_s = 0.0  # every vehicle in it
        self.held_s = 0.0  # the formation existed: at least two in it (one for a fleet of one)
        self.phase_s = 0.0  # formation phase time counted so far
        self.left: list[list[tuple[float, str]]] = [[] for _ in range(n)]  # (formation t, why)
        self.rejoined: list[list[float]] = [[] for _ in range(n)]
        self._was = np.zeros(n, bool)
        self.first_t_s: float | None = None  # formation time of the first cycle counted (> 0: a resumed run)
        self._last_t = 0.0
        self._started = False
        self._need = min(2, n)

    def update(self, t_formation_s: float, flying: np.ndarray, why_out: Callable[[int], str]) -> None:
        """The formation cycle at formation time `t_formation_s`; the previous cycle's mask counts up
        to it. why_out(k) explains vehicle k's absence (called only when it has just left)."""
        flying = np.asarray(flying, bool)
        if self._started:
            self._count_since_last(t_formation_s)
            for k in np.flatnonzero(self._was != flying).tolist():
                if flying[k]:
                    self.rejoined[k].append(round(t_formation_s, 3))
                else:
                    self.left[k].append((round(t_formation_s, 3), why_out(k)))
        else:
            self._started, self._last_t, self.first_t_s = True, t_formation_s, t_formation_s
            for k in np.flatnonzero(~flying).tolist():  # out from the first cycle
                self.left[k].append((round(t_formation_s, 3), why_out(k)))
        self._was = flying

    def close(self, t_formation_s: float) -> None:
        """The formation phase ended at `t_formation_s`: the last cycle's mask counts up to then."""
        if self._started:
            self._count_since_last(t_formation_s)

    @property
    def in_formation_now(self) -> np.ndarray:
        """The mask of the latest formation cycle (all False before the first)."""
        return self._was

    def _count_since_last(self, t_formation_s: float) -> None:
        dt = max(0.0, t_formation_s - self._last_t)
        self._last_t = t_formation_s
        was = self._was
        self.phase_s += dt
        self.in_formation_s[was] += dt
        count = int(was.sum())
        if count == len(was):
            self.fleet_s += dt
        if count >= self._need:
            self.held_s += dt

    def flown(self, completed: bool) -> bool:
        return completed and self.phase_s > 0 and self.held_s >= self.min_held_share * self.phase_s

    def verdict(self, completed: bool, duration_s: float, no_phase_reason: str | None = None) -> str:
        """One line: what happened to the formation."""
        if self.phase_s == 0:
            return f"no formation phase ({no_phase_reason or 'the mission never reached it'})"
        held = f"held {self.held_s:.1f} s of {self.phase_s:.1f} s ({100 * self.held_s / self.phase_s:.0f} %)"
        if self.flown(completed):
            return f"flown: {held}, the whole fleet {self.fleet_s:.1f} s"
        if not completed:
            return f"formation phase cut short after {self.phase_s:.1f} of {duration_s:g} s; {held}"
        by_why: dict[str, list[tuple[float, int]]] = {}  # the vehicles out at the end, by why they left
        for k, events in enumerate(self.left):
            if events and not self._was[k]:
                t, why = events[-1]
                by_why.setdefault(why, []).append((t, self.sysids[k]))
        out = [f"{'vehicle' if len(v) == 1 else 'vehicles'} {', '.join(str(s) for _, s in v)} from "
               f"{min(t for t, _ in v):.2f} s: {why}" for why, v in by_why.items()]
        what = "never held" if self.held_s == 0 else f"{held}, below the {100 * self.min_held_share:.0f} % required"
        return f"formation not flown: {what}" + (f"; out: {'; '.join(out)}" if out else "")

    def vehicle_report(self, k: int) -> dict:
        return {"in_formation_s": round(float(self.in_formation_s[k]), 3),
                "left_formation": [{"t_s": t, "why": why} for t, why in self.left[k]],
                "rejoined_t_s": list(self.rejoined[k])}

    def report(self, completed: bool, duration_s: float, no_phase_reason: str | None = None) -> dict:
        share = self.held_s / self.phase_s if self.phase_s > 0 else math.nan
        return {"flown": self.flown(completed), "verdict": self.verdict(completed, duration_s, no_phase_reason),
                "phase_s": round(self.phase_s, 3), "phase_completed": completed,
                "held_s": round(self.held_s, 3), "held_share": round(share, 4) if math.isfinite(share) else None,
                "min_held_share": self.min_held_share, "fleet_in_formation_s": round(self.fleet_s, 3),
                "counted_from_t_s": round(self.first_t_s, 3) if self.first_t_s is not None else None}
