"""The neighbour-based trajectory generation law (Ibrahim & Noura, eq. 3 and eq. 4), fleet-vectorised.

Everything is a pure function of arrays across the fleet, in one common planar frame (NED x north,
y east, metres; the paper's (X, Y) are written as (x, y)):

    p_ne_m (N, 2)        positions the ground station holds
    v_ne_m_s (N, 2)      velocities
    biases (N, 2)        d_i0, the desired offset of vehicle i from the reference r(t)
    leaders (N,) bool    V_L, the vehicles that are given r(t) (one or more; none is allowed)

Per cycle: `neighbor_sets` (eq. 3, optionally with hysteresis or from the desired geometry), then
`generate` (eq. 4, plus an optional velocity feed-forward), or `formation_step` for both plus metrics.

    follower: x̄_i = (1/|N_i|) Σ_{j∈N_i} (x_j + d_ij)                      d_ij = d_i0 - d_j0
    leader:   x̄_i = (1/(|N_i|+1)) (Σ_{j∈N_i} (x_j + d_ij) + r(t) + d_i0)

A follower with no neighbours has no defined target: `has_target` is False, it should hold.

`LawParams.paper()` is the literal law. `LawParams.default()` adds hysteresis on the neighbour set and
a velocity feed-forward: with realistic position-loop gains the literal law tears the paper's own
formations apart (tests/gcs/test_formation.py pins both findings in closed loop).

Two paths, chosen by fleet size only: up to FUSED_MAX_N vehicles one compiled call per cycle
(gcs/formation_kernel.py), above it scipy's cKDTree for eq. 3 and the compiled eq. 4. Both are held
to the plain-Python gcs/formation_reference.py, bit for bit (tests/gcs/test_formation.py).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from functools import cached_property
from typing import Any, Mapping

import numpy as np
from scipy.spatial import cKDTree

from gcs import formation_kernel, graph_metrics
from gcs.formation_kernel import FUSED_MAX_N

NEIGHBOR_MODES = ("sensing", "hysteresis", "fixed")
FEEDFORWARD_MODES = ("none", "neighbors")
DELAY_COMPENSATION_MODES = ("none", "predict")
PRESETS = ("paper", "default", "delay_aware")

# cKDTree compares squared distances with its own rounding; it is asked for a slightly larger radius
# and every candidate is then decided by the expression the compiled all-pairs search uses, so both
# paths agree bit for bit, ties at exactly d included.
_KDTREE_RADIUS_SLACK = 1e-9


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class LawParams:
    """Which variant of the formation law runs. Report it with `as_dict()` in every run."""

    sensing_range_m: float = 3.0
    """d of eq. 3: vehicles at most this far apart are neighbours (metres)."""

    neighbor_mode: str = "hysteresis"
    """How neighbour sets are formed. "sensing": eq. 3 literally, from the current positions.
    "hysteresis": a new edge needs distance <= d, an existing edge (in the previous cycle's adjacency)
    is kept until distance > d + hysteresis_margin_m. "fixed": from the desired geometry, an edge if
    ||d_i0 - d_j0|| <= d, whatever the positions."""

    hysteresis_margin_m: float = 1.0
    """Extra distance beyond d for which an existing edge survives in "hysteresis" mode (metres)."""

    feedforward: str = "neighbors"
    """Velocity in the setpoint. "none": position only, as the paper (v_target = 0). "neighbors":
    follower v_target = mean of its neighbours' velocities; leader v_target =
    (Σ_{j∈N_i} v_j + ṙ) / (|N_i| + 1); plus bias rates when biases change (the time derivative of
    eq. 4 with the neighbour set held)."""

    stale_after_s: float = 1.0
    """A neighbour whose data is older than this is left out of eq. 4 (seconds; math.inf: never)."""

    extrapolate: bool = False
    """Use x_j + v_j * age_j instead of x_j for a neighbour that is not stale (constant-velocity
    prediction of where it is now). Helps at moderate delay, can destabilise at large delay."""

    delay_compensation: str = "none"
    """"none": the law sees the data as it arrives. "predict" (gcs/delay.py): every vehicle's state is
    flown forward by a model of its position loop (gains read from the vehicle), under the setpoints
    already sent to it, from the instant it was measured (its time stamp, on the vehicle's clock as
    estimated from TIMESYNC) to the instant the setpoints sent now act (uplink latency plus half a
    setpoint period); r(t) and the biases are taken at that instant, neighbour sets are formed from
    the predicted positions. A neighbour is stale (`stale_after_s`) by the age of its data since it
    was measured, not since it arrived. Excludes `extrapolate`."""

    max_prediction_s: float = 1.0
    """The prediction's horizon from a sample is capped here (seconds): the model is a model, and
    beyond it its errors are worth more than the delay they hide."""

    def __post_init__(self) -> None:
        def number(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"LawParams.{name} must be a number, got {value!r}")
            return float(value)

        d = number("sensing_range_m")
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"LawParams.sensing_range_m must be a positive finite distance, got {d!r}")
        if self.neighbor_mode not in NEIGHBOR_MODES:
            raise ValueError(f"LawParams.neighbor_mode must be one of {NEIGHBOR_MODES}, got {self.neighbor_mode!r}")
        margin = number("hysteresis_margin_m")
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"LawParams.hysteresis_margin_m must be a finite distance >= 0, got {margin!r}")
        if self.feedforward not in FEEDFORWARD_MODES:
            raise ValueError(f"LawParams.feedforward must be one of {FEEDFORWARD_MODES}, got {self.feedforward!r}")
        stale = number("stale_after_s")
        if not (stale > 0):  # also rejects NaN; inf means "never stale"
            raise ValueError(f"LawParams.stale_after_s must be > 0 (math.inf: never), got {stale!r}")
        if not isinstance(self.extrapolate, (bool, np.bool_)):
            raise ValueError(f"LawParams.extrapolate must be a bool, got {self.extrapolate!r}")
        if self.delay_compensation not in DELAY_COMPENSATION_MODES:
            raise ValueError(f"LawParams.delay_compensation must be one of {DELAY_COMPENSATION_MODES}, "
                             f"got {self.delay_compensation!r}")
        if self.delay_compensation == "predict" and self.extrapolate:
            raise ValueError("LawParams: extrapolate and delay_compensation = 'predict' both move neighbours "
                             "forward in time; choose one")
        horizon = number("max_prediction_s")
        if not (math.isfinite(horizon) and horizon >= 0):
            raise ValueError(f"LawParams.max_prediction_s must be a finite time >= 0, got {horizon!r}")

    @classmethod
    def paper(cls, sensing_range_m: float = 3.0) -> "LawParams":
        """The literal law of the paper: eq. 3 from the current positions, position-only setpoints,
        no ageing of neighbour data."""
        return cls(sensing_range_m=sensing_range_m, neighbor_mode="sensing", hysteresis_margin_m=0.0,
                   feedforward="none", stale_after_s=math.inf, extrapolate=False)

    @classmethod
    def default(cls, sensing_range_m: float = 3.0) -> "LawParams":
        """The improved law that holds the paper's formations in closed loop: hysteresis 1 m beyond d
        and the neighbours' velocity feed-forward; neighbour data older than 1 s is dropped."""
        return cls(sensing_range_m=sensing_range_m)

    @classmethod
    def delay_aware(cls, sensing_range_m: float = 3.0) -> "LawParams":
        """The default law with delay compensation: what a link with tens to hundreds of milliseconds
        of latency needs (docs/fault-study.md)."""
        return cls(sensing_range_m=sensing_range_m, delay_compensation="predict")

    @classmethod
    def of_preset(cls, preset: str, sensing_range_m: float = 3.0) -> "LawParams":
        return {"paper": cls.paper, "default": cls.default, "delay_aware": cls.delay_aware}[preset](sensing_range_m)

    @property
    def preset(self) -> str:
        """The preset these settings are (for this d), else "custom"."""
        for name in PRESETS:
            if self == LawParams.of_preset(name, self.sensing_range_m):
                return name
        return "custom"

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON/TOML-safe dict of the settings plus "preset"; a stale_after_s of inf is None."""
        out: dict[str, Any] = {"preset": self.preset}
        out.update(asdict(self))
        out["sensing_range_m"] = float(self.sensing_range_m)
        out["hysteresis_margin_m"] = float(self.hysteresis_margin_m)
        out["stale_after_s"] = None if math.isinf(self.stale_after_s) else float(self.stale_after_s)
        out["extrapolate"] = bool(self.extrapolate)
        out["max_prediction_s"] = float(self.max_prediction_s)
        return out

    @classmethod
    def from_dict(cls, config: Mapping[str, Any], where: str = "law") -> "LawParams":
        """Build from the TOML shape `{preset = "default", sensing_range_m = 3, ...}`: the preset
        (one of PRESETS, default "default") with the given fields overriding it. Unknown keys
        are errors; stale_after_s = None (as `as_dict` writes it) means never."""
        config = dict(config)
        preset = config.pop("preset", "default")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(config) - names)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown} (known: preset, {', '.join(sorted(names))})")
        if preset not in PRESETS + ("custom",):  # "custom" (as as_dict writes it): default + fields
            raise ValueError(f"{where}.preset: must be one of {', '.join(PRESETS)} or 'custom', got {preset!r}")
        d = config.get("sensing_range_m", 3.0)
        base = cls.of_preset("default" if preset == "custom" else preset, d)
        if config.get("stale_after_s", 0.0) is None:
            config["stale_after_s"] = math.inf
        try:
            return cls(**{**asdict(base), **config})
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------- adjacency


@dataclass(frozen=True, eq=False)
class Adjacency:
    """Neighbour sets as directed pairs i <- j ("j is in N_i"), sorted by (dst, src), no self-loops.

    `dst[k]` is the vehicle whose set it is, `src[k]` the neighbour. All neighbour modes produce
    symmetric graphs, but nothing here requires it. Build one with the `from_*` constructors; the
    raw constructor trusts its pairs to be sorted and unique (it is the hot path).
    """

    n: int
    dst: np.ndarray
    src: np.ndarray
    memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    """Results other modules derive from this graph (gcs.graph_metrics: components, spectrum), kept
    with it: formation_step hands back the previous cycle's Adjacency while the sets do not change."""

    def __post_init__(self) -> None:
        dst = np.asarray(self.dst, dtype=np.intp)
        src = np.asarray(self.src, dtype=np.intp)
        if dst.shape != src.shape or dst.ndim != 1:
            raise ValueError(f"Adjacency: dst and src must be equal-length 1-D arrays, got {dst.shape} and {src.shape}")
        if len(dst) and not (0 <= min(dst.min(), src.min()) and max(dst.max(), src.max()) < self.n):
            # The compiled law indexes with these unchecked: out of range would write past its arrays.
            raise ValueError(f"Adjacency: vehicle indices must be in 0..{self.n - 1}")
        object.__setattr__(self, "dst", dst)
        object.__setattr__(self, "src", src)

    @classmethod
    def from_undirected(cls, n: int, i: np.ndarray, j: np.ndarray) -> "Adjacency":
        """Both directions of each undirected edge (i, j), i != j, no duplicates among the edges."""
        dst = np.concatenate([i, j])
        src = np.concatenate([j, i])
        keys = np.sort(dst * n + src)
        return cls(n, keys // n, keys % n)

    @classmethod
    def empty(cls, n: int) -> "Adjacency":
        return cls(n, np.empty(0, np.intp), np.empty(0, np.intp))

    def to_lists(self) -> list[list[int]]:
        """N_i as sorted Python lists."""
        return [self.src[a:b].tolist() for a, b in zip(self.indptr[:-1], self.indptr[1:])]

    @cached_property
    def indptr(self) -> np.ndarray:
        """CSR row pointer: N_i is src[indptr[i]:indptr[i+1]] (pairs are sorted by dst)."""
        return np.concatenate([[0], np.cumsum(np.bincount(self.dst, minlength=self.n))])

    @cached_property
    def degree(self) -> np.ndarray:
        """|N_i| for each vehicle, (N,) int."""
        return np.bincount(self.dst, minlength=self.n)

    @cached_property
    def undirected_keys(self) -> np.ndarray:
        """Sorted unique i * n + j (i < j) for every linked pair, either direction present."""
        lo = np.minimum(self.dst, self.src)
        hi = np.maximum(self.dst, self.src)
        return np.unique(lo * self.n + hi)

    @property
    def n_edges(self) -> int:
        """Number of linked pairs (undirected)."""
        return len(self.undirected_keys)

    def has_undirected(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Vectorised: is the pair (i[k], j[k]) linked in either direction?"""
        keys = self.undirected_keys
        q = np.minimum(i, j) * self.n + np.maximum(i, j)
        pos = np.searchsorted(keys, q)
        found = pos < len(keys)
        found[found] = keys[pos[found]] == q[found]
        return found

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Adjacency):
            return NotImplemented
        return (self.n == other.n and np.array_equal(self.dst, other.dst)
                and np.array_equal(self.src, other.src))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Adjacency(n={self.n}, directed_pairs={len(self.dst)})"


# --------------------------------------------------------------------------- input checking


def _points(name: str, value: Any, n: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        want = "(N, 2)" if n is None else f"({n}, 2)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _vector2(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,):
        raise ValueError(f"{name} must be a planar vector of shape (2,), got {arr.shape}")
    return arr


def _mask(name: str, value: Any, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,) or arr.dtype != bool:
        raise ValueError(f"{name} must be a boolean array of shape ({n},), got {arr.dtype} {arr.shape}")
    return arr


def _ages(value: Any, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"ages_s must have shape ({n},), got {arr.shape}")
    if np.any(arr < 0):
        raise ValueError(f"ages_s must be >= 0 (data from the future?), got min {arr.min():g} s")
    return arr


def _usable(p_ne_m: np.ndarray, valid: Any) -> np.ndarray:
    usable = np.isfinite(p_ne_m).all(axis=1)
    if valid is not None:
        usable &= _mask("valid", valid, len(p_ne_m))
    return usable


def _pair_distance(pts: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    # The expression that decides "<= d" for the k-d tree's candidates, as formation_kernel.eq3 writes it.
    x, y = pts[:, 0], pts[:, 1]
    dx = x.take(i) - x.take(j)
    dy = y.take(i) - y.take(j)
    return np.sqrt(dx * dx + dy * dy)


# Stand-ins for the compiled kernels' inputs that a call does not use (they take arrays, never None).
_NO_POINTS = np.zeros((0, 2))
_NO_AGES = np.empty(0)


# np.take along axis 0 is several times faster than fancy indexing rows of an (N, 2) array.
def _rows(a: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.take(a, index, axis=0)


# --------------------------------------------------------------------------- eq. 3


def neighbor_sets(p_ne_m: np.ndarray, biases: np.ndarray, params: LawParams,
                  previous_adjacency: Adjacency | None = None, valid: np.ndarray | None = None) -> Adjacency:
    """Neighbour sets N_i for every vehicle (eq. 3 and its variants, see `LawParams.neighbor_mode`).

    valid: (N,) bool; a vehicle marked False (no usable data: stale or absent) is in nobody's set and
    has an empty set itself (its distance to anyone is unknown). Vehicles with a non-finite position
    are treated as invalid.
    previous_adjacency: last cycle's result, used by "hysteresis" (None: behaves as "sensing").
    Up to FUSED_MAX_N vehicles the compiled all-pairs search (formation_kernel.eq3), above it scipy's
    cKDTree; both decide every pair by the same expression, so they agree bit for bit.
    """
    p_ne_m = _points("p_ne_m", p_ne_m)
    n = len(p_ne_m)
    biases = _points("biases", biases, n)
    if previous_adjacency is not None and previous_adjacency.n != n:
        raise ValueError(f"previous_adjacency is for {previous_adjacency.n} vehicles, positions for {n}")
    usable = _usable(p_ne_m, valid)
    fixed = params.neighbor_mode == "fixed"
    pts = biases if fixed else p_ne_m
    d = float(params.sensing_range_m)
    hysteresis = params.neighbor_mode == "hysteresis" and previous_adjacency is not None
    if n <= FUSED_MAX_N:
        previous = previous_adjacency if previous_adjacency is not None else Adjacency.empty(n)
        dst, src = formation_kernel.eq3(pts, usable, previous.dst, previous.src, hysteresis, d,
                                        float(params.hysteresis_margin_m))
        return Adjacency(n, dst, src)
    if fixed:
        usable &= np.isfinite(biases).all(axis=1)
    radius = d + float(params.hysteresis_margin_m) if hysteresis else d
    everyone = bool(usable.all())
    idx = np.arange(n) if everyone else np.flatnonzero(usable)
    if len(idx) < 2:
        return Adjacency.empty(n)
    # Pairs come as (i, j) with i < j in sub's numbering; idx is increasing, so also globally.
    # A sliding-midpoint tree with small leaves builds and answers fastest for a few neighbours each
    # (about 2x the default at N = 1000; tools/bench/formation.py).
    sub = pts if everyone else _rows(pts, idx)
    tree = cKDTree(sub, leafsize=8, balanced_tree=False, compact_nodes=False)
    local = tree.query_pairs(radius * (1.0 + _KDTREE_RADIUS_SLACK), output_type="ndarray")
    li, lj = local[:, 0], local[:, 1]
    i, j = (li, lj) if everyone else (idx.take(li), idx.take(lj))

    dist = _pair_distance(pts, i, j)
    keep = dist <= d
    if hysteresis:
        keep |= (dist <= radius) & previous_adjacency.has_undirected(i, j)
    return Adjacency.from_undirected(n, i[keep], j[keep])


# --------------------------------------------------------------------------- eq. 4


@dataclass(frozen=True, eq=False)
class Targets:
    """Generated setpoints for one cycle."""

    p_target_ne_m: np.ndarray
    """(N, 2) generated position x̄_i. For a vehicle without a target: its own current position (a
    fallback only: the caller should hold, i.e. latch, where it was)."""
    v_target_ne_m_s: np.ndarray
    """(N, 2) velocity feed-forward; zeros when feedforward == "none" or without a target."""
    has_target: np.ndarray
    """(N,) bool; False for a follower with no (fresh) neighbours: it holds and is reported."""
    n_neighbors: np.ndarray
    """(N,) int, |N_i| actually used (after dropping stale neighbours)."""


def generate(p_ne_m: np.ndarray, v_ne_m_s: np.ndarray | None, biases: np.ndarray, leaders: np.ndarray,
             r_ne_m: np.ndarray, r_dot_ne_m_s: np.ndarray, adjacency: Adjacency, params: LawParams,
             ages_s: np.ndarray | None = None, *, bias_rates_ne_m_s: np.ndarray | None = None) -> Targets:
    """Eq. 4 for every vehicle over the given neighbour sets, in one call of formation_kernel.eq4.

    ages_s: (N,) age of the data held for each vehicle, seconds (None: all fresh). A neighbour j with
    ages_s[j] > stale_after_s (or NaN) is left out; with params.extrapolate a fresh one contributes
    x_j + v_j * ages_s[j]. (Unlike formation_step, a stale vehicle keeps its own neighbours here.)
    bias_rates_ne_m_s: (N, 2) ḋ_i0 while biases change (gcs.biases.BiasSchedule); only used by the
    feed-forward, which is then the exact time derivative of eq. 4 for the current neighbour sets.
    v_ne_m_s may be None when neither the feed-forward nor extrapolation needs it.
    """
    p_ne_m = _points("p_ne_m", p_ne_m)
    n = len(p_ne_m)
    biases = _points("biases", biases, n)
    leaders = _mask("leaders", leaders, n)
    r_ne_m = _vector2("r_ne_m", r_ne_m)
    feedforward = params.feedforward == "neighbors"
    need_v = feedforward or (params.extrapolate and ages_s is not None)
    if need_v:
        if v_ne_m_s is None:
            raise ValueError("v_ne_m_s is needed for the velocity feed-forward and for extrapolation")
        v_ne_m_s = _points("v_ne_m_s", v_ne_m_s, n)
    if adjacency.n != n:
        raise ValueError(f"adjacency is for {adjacency.n} vehicles, positions for {n}")
    if ages_s is not None:
        ages_s = _ages(ages_s, n)
    rates = bias_rates_ne_m_s is not None and feedforward
    count, p_target, v_target, has_target = formation_kernel.eq4(
        p_ne_m, v_ne_m_s if need_v else _NO_POINTS, biases, leaders, r_ne_m,
        _vector2("r_dot_ne_m_s", r_dot_ne_m_s) if feedforward else _NO_AGES,
        ages_s if ages_s is not None else _NO_AGES, ages_s is not None, adjacency.dst, adjacency.src,
        _points("bias_rates_ne_m_s", bias_rates_ne_m_s, n) if rates else _NO_POINTS, rates,
        float(params.stale_after_s), bool(params.extrapolate), feedforward)
    return Targets(p_target_ne_m=p_target, v_target_ne_m_s=v_target, has_target=has_target, n_neighbors=count)


# --------------------------------------------------------------------------- one cycle


@dataclass(frozen=True, eq=False)
class FormationCycle:
    """Everything one cycle of the law produces. Keep `adjacency` for the next cycle."""

    adjacency: Adjacency
    targets: Targets
    valid: np.ndarray
    """(N,) bool, the vehicles whose data was used (given mask, finite position, not stale)."""
    metrics: graph_metrics.CycleMetrics | None
    params: LawParams = field(repr=False)


def formation_step(p_ne_m: np.ndarray, v_ne_m_s: np.ndarray | None, biases: np.ndarray, leaders: np.ndarray,
                   r_ne_m: np.ndarray, r_dot_ne_m_s: np.ndarray, params: LawParams, *,
                   previous_adjacency: Adjacency | None = None, ages_s: np.ndarray | None = None,
                   valid: np.ndarray | None = None, bias_rates_ne_m_s: np.ndarray | None = None,
                   with_metrics: bool = True, spectral_max_n: int = graph_metrics.SPECTRAL_MAX_N) -> FormationCycle:
    """Neighbour sets + eq. 4 (+ per-cycle metrics) in one call.

    A vehicle whose data is older than params.stale_after_s is marked invalid for the neighbour sets
    (so hysteresis does not keep an edge to it) as well as left out of eq. 4. Metrics compare with
    previous_adjacency for edge additions/breaks (none are reported on the first cycle).
    Up to FUSED_MAX_N vehicles the whole cycle is one compiled call (formation_kernel.fused_cycle);
    above, the k-d tree neighbour search, formation_kernel.eq4 and gcs.graph_metrics.cycle_metrics.
    """
    p_ne_m = _points("p_ne_m", p_ne_m)
    n = len(p_ne_m)
    if 0 < n <= FUSED_MAX_N:
        return _formation_step_fused(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, params,
                                     previous_adjacency, ages_s, valid, bias_rates_ne_m_s, with_metrics,
                                     spectral_max_n)
    usable = _usable(p_ne_m, valid)
    if ages_s is not None:
        ages_s = _ages(ages_s, n)
        usable &= ages_s <= params.stale_after_s
    adjacency = neighbor_sets(p_ne_m, biases, params, previous_adjacency, usable)
    if previous_adjacency is not None and adjacency == previous_adjacency:
        adjacency = previous_adjacency  # the same sets: keep the object and what is known about it
    targets = generate(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, adjacency, params, ages_s,
                       bias_rates_ne_m_s=bias_rates_ne_m_s)
    metrics = None
    if with_metrics:
        metrics = graph_metrics.cycle_metrics(p_ne_m, biases, leaders, r_ne_m, adjacency, targets.has_target,
                                              previous_adjacency=previous_adjacency, valid=usable,
                                              spectral_max_n=spectral_max_n)
    return FormationCycle(adjacency=adjacency, targets=targets, valid=usable, metrics=metrics, params=params)


_MODE_CODES = {"sensing": formation_kernel.MODE_SENSING, "hysteresis": formation_kernel.MODE_HYSTERESIS,
               "fixed": formation_kernel.MODE_FIXED}
_NO_PAIRS = np.empty(0, np.intp)


def _formation_step_fused(p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot_ne_m_s, params, previous_adjacency,
                          ages_s, valid, bias_rates_ne_m_s, with_metrics, spectral_max_n) -> FormationCycle:
    """formation_step for a small fleet: the same checks as the k-d tree path, then one call of
    formation_kernel.fused_cycle (eq. 3, eq. 4 and the per-vehicle metrics)."""
    n = len(p_ne_m)
    biases = _points("biases", biases, n)
    leaders = _mask("leaders", leaders, n)
    r_ne_m = _vector2("r_ne_m", r_ne_m)
    valid = _VALID_ALL[n] if valid is None else _mask("valid", valid, n)
    feedforward = params.feedforward == "neighbors"
    use_ages = ages_s is not None
    if use_ages:
        ages_s = np.asarray(ages_s, dtype=float)
        if ages_s.shape != (n,):
            raise ValueError(f"ages_s must have shape ({n},), got {ages_s.shape}")
    if feedforward or (params.extrapolate and use_ages):
        if v_ne_m_s is None:
            raise ValueError("v_ne_m_s is needed for the velocity feed-forward and for extrapolation")
        v_ne_m_s = _points("v_ne_m_s", v_ne_m_s, n)
    else:
        v_ne_m_s = _NO_POINTS
    r_dot = _vector2("r_dot_ne_m_s", r_dot_ne_m_s) if feedforward else _NO_AGES
    use_rates = feedforward and bias_rates_ne_m_s is not None
    rates = _points("bias_rates_ne_m_s", bias_rates_ne_m_s, n) if use_rates else _NO_POINTS
    previous = previous_adjacency
    if previous is not None and previous.n != n:
        raise ValueError(f"previous_adjacency is for {previous.n} vehicles, positions for {n}")

    (dst, src, same, usable, count, p_target, v_target, has_target, errors, rms, max_error, separation,
     pair_i, pair_j, negative_age) = formation_kernel.fused_cycle(
        p_ne_m, v_ne_m_s, biases, leaders, r_ne_m, r_dot, ages_s if use_ages else _NO_AGES, use_ages, valid,
        previous.dst if previous is not None else _NO_PAIRS, previous.src if previous is not None else _NO_PAIRS,
        previous is not None, rates, use_rates, _MODE_CODES[params.neighbor_mode], float(params.sensing_range_m),
        float(params.hysteresis_margin_m), float(params.stale_after_s), bool(params.extrapolate), feedforward,
        bool(with_metrics))
    if negative_age:
        _ages(ages_s, n)  # raises, with the message of the k-d tree path
    adjacency = previous if same else Adjacency(n, dst, src)
    targets = Targets(p_target_ne_m=p_target, v_target_ne_m_s=v_target, has_target=has_target, n_neighbors=count)
    metrics = None
    if with_metrics:
        metrics = graph_metrics.assemble_cycle_metrics(
            errors, rms, max_error, adjacency, leaders, has_target, previous, separation,
            (pair_i, pair_j) if pair_i <= pair_j else (pair_j, pair_i), spectral_max_n)
    return FormationCycle(adjacency=adjacency, targets=targets, valid=usable, metrics=metrics, params=params)


_VALID_ALL = [np.ones(k, dtype=bool) for k in range(FUSED_MAX_N + 1)]
for _mask_all in _VALID_ALL:
    _mask_all.setflags(write=False)
