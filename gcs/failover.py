"""Leader failover: when a leader's telemetry goes stale (its link is lost), promote a follower so
the formation keeps tracking r(t); when the old leader comes back, it rejoins as configured.

Leader-follower formations are fragile to the leader's failure (the paper's introduction): with
the leader gone, no vehicle receives r(t) and the followers only hold each other. The promoted
vehicle keeps its own bias, so the formation keeps its shape around r(t).

Rules (deterministic, for reproducible studies):
  lowest_sysid          the follower with the lowest sysid among those with fresh data
  nearest_to_reference  the follower closest to r(t) + its bias (least disturbance), ties by sysid
  order                 the first fresh follower in `order` (a list of sysids)
Rejoin: "follower" (the promoted vehicle stays leader) or "leader" (the old leader takes over again
and the promoted one returns to follower).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

RULES = ("lowest_sysid", "nearest_to_reference", "order")
REFORM_HOLD_S = 5.0  # re-formed = back within the convergence band for this long
REJOIN = ("follower", "leader")


@dataclass(frozen=True)
class FailoverSpec:
    enabled: bool = False
    rule: str = "lowest_sysid"
    order: tuple[int, ...] = ()
    lost_after_s: float = 1.0
    """A leader whose telemetry is older than this is lost."""
    rejoin: str = "follower"

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"failover.rule: must be one of {', '.join(RULES)}, got {self.rule!r}")
        if self.rejoin not in REJOIN:
            raise ValueError(f"failover.rejoin: must be one of {', '.join(REJOIN)}, got {self.rejoin!r}")
        if not (self.lost_after_s > 0):
            raise ValueError(f"failover.lost_after_s: must be > 0, got {self.lost_after_s!r}")


@dataclass
class Failover:
    spec: FailoverSpec
    sysids: list[int]
    configured_leaders: np.ndarray
    leaders: np.ndarray = field(init=False)
    promoted_for: dict[int, int] = field(default_factory=dict)  # promoted index -> lost leader index
    events: list[tuple[float, str]] = field(default_factory=list)
    lost_since_s: dict[int, float] = field(default_factory=dict)  # lost leader index -> when
    reform_times_s: list[float] = field(default_factory=list)
    _awaiting_reform_since: float | None = None
    _inside_since: float | None = None

    def __post_init__(self) -> None:
        self.leaders = self.configured_leaders.copy()

    def update(self, t_s: float, p_ne_m: np.ndarray, ages_s: np.ndarray, r_ne_m: np.ndarray,
               biases: np.ndarray) -> np.ndarray:
        """The leader mask to use this cycle."""
        if not self.spec.enabled:
            return self.leaders
        fresh = ages_s <= self.spec.lost_after_s
        for k in np.nonzero(self.configured_leaders)[0]:
            k = int(k)
            if not fresh[k] and k not in self.lost_since_s:
                self.lost_since_s[k] = t_s
                self.leaders[k] = False
                successor = self._choose(fresh, p_ne_m, r_ne_m, biases)
                if successor is None:
                    self.events.append((t_s, f"leader {self.sysids[k]} lost; no fresh follower to promote"))
                else:
                    self.leaders[successor] = True
                    self.promoted_for[successor] = k
                    self.events.append((t_s, f"leader {self.sysids[k]} lost: {self.sysids[successor]} promoted "
                                             f"({self.spec.rule})"))
                self._awaiting_reform_since = t_s
            elif fresh[k] and k in self.lost_since_s:
                del self.lost_since_s[k]
                if self.spec.rejoin == "leader":
                    for promoted, lost in list(self.promoted_for.items()):
                        if lost == k:
                            self.leaders[promoted] = bool(self.configured_leaders[promoted])
                            del self.promoted_for[promoted]
                    self.leaders[k] = True
                    self.events.append((t_s, f"leader {self.sysids[k]} back: leads again"))
                else:
                    self.events.append((t_s, f"leader {self.sysids[k]} back: rejoins as a follower"))
        return self.leaders

    def _choose(self, fresh: np.ndarray, p_ne_m, r_ne_m, biases) -> int | None:
        candidates = [k for k in range(len(self.sysids)) if fresh[k] and not self.leaders[k]
                      and np.isfinite(p_ne_m[k]).all()]
        if not candidates:
            return None
        if self.spec.rule == "lowest_sysid":
            return min(candidates, key=lambda k: self.sysids[k])
        if self.spec.rule == "order":
            for sysid in self.spec.order:
                if sysid in self.sysids and self.sysids.index(sysid) in candidates:
                    return self.sysids.index(sysid)
            return min(candidates, key=lambda k: self.sysids[k])
        return min(candidates, key=lambda k: (float(np.linalg.norm(p_ne_m[k] - r_ne_m - biases[k])), self.sysids[k]))

    def note_rms(self, t_s: float, rms_fresh_m: float, converged_m: float) -> None:
        """Time to re-form: from a leader loss until the fresh vehicles' RMS error is below
        converged_m and stays there for REFORM_HOLD_S (0 if the formation never left the band)."""
        if self._awaiting_reform_since is None:
            return
        inside = math.isfinite(rms_fresh_m) and rms_fresh_m < converged_m
        if not inside:
            self._inside_since = None
            return
        if self._inside_since is None:
            self._inside_since = t_s
        if t_s - self._inside_since >= REFORM_HOLD_S:
            dt = max(0.0, self._inside_since - self._awaiting_reform_since)
            self.reform_times_s.append(round(dt, 3))
            self.events.append((t_s, f"re-formed {dt:.2f} s after the leader loss"))
            self._awaiting_reform_since = None
            self._inside_since = None

    def report(self) -> dict:
        return {"enabled": self.spec.enabled, "rule": self.spec.rule, "rejoin": self.spec.rejoin,
                "leaders_now": [self.sysids[k] for k in np.nonzero(self.leaders)[0]],
                "events": [(round(t, 3), text) for t, text in self.events],
                "reform_times_s": self.reform_times_s}
