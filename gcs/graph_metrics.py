"""Per-cycle metrics of the formation and its neighbour graph. Pure functions of arrays.

A graph argument is anything with `.n`, `.dst`, `.src` (directed pairs i <- j, as
`gcs.formation.Adjacency`); spectral quantities use the undirected graph (i ~ j if either direction
is present).

Spectral sizes: up to DENSE_MAX_N (64) vehicles the Laplacian's spectrum comes from numpy's dense
`eigvalsh`; above that from scipy.sparse.linalg.eigsh (ARPACK with a deterministic start vector;
shift-invert for λ_2) up to SPECTRAL_MAX_N (5000, about 40 ms per cycle there on a 2-core machine);
above SPECTRAL_MAX_N the spectral metrics are NaN (skipped).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _csgraph_components
from scipy.sparse.linalg import eigsh
from scipy.spatial import cKDTree

from gcs import formation_kernel

DENSE_MAX_N = 64
"""Largest fleet whose Laplacian spectrum is computed densely (numpy eigvalsh). Above about this size
OpenBLAS goes multi-threaded and on a busy 2-core machine eigvalsh(100 x 100) took 0.4-30 ms
(median 4 ms), against a steady 2 ms for the sparse path."""

SPECTRAL_MAX_N = 5000
"""Largest fleet for which algebraic connectivity and lambda_max are computed; NaN above."""

_NAIVE_SEPARATION_MAX_N = 64
_NO_EDGES = np.empty((0, 2), np.int64)
_NO_EDGES.setflags(write=False)


# --------------------------------------------------------------------------- formation error


def formation_errors(p_ne_m: np.ndarray, r_ne_m: np.ndarray, biases: np.ndarray) -> np.ndarray:
    """(N,) ||x_i - r(t) - d_i0||, metres: each vehicle's distance from its place in the formation."""
    p_ne_m = np.asarray(p_ne_m, dtype=float)
    delta = p_ne_m - np.asarray(r_ne_m, dtype=float) - np.asarray(biases, dtype=float)
    return np.hypot(delta[:, 0], delta[:, 1])


def rms_error(errors_m: np.ndarray) -> float:
    """Root mean square of the finite errors (vehicles with no known position are left out); NaN if none."""
    errors_m = np.asarray(errors_m, dtype=float)
    finite = errors_m[np.isfinite(errors_m)]
    return float(np.sqrt(np.mean(finite * finite))) if len(finite) else math.nan


# --------------------------------------------------------------------------- graph structure


def _undirected_keys(graph: Any) -> np.ndarray:
    keys = getattr(graph, "undirected_keys", None)  # gcs.formation.Adjacency caches them
    if keys is not None:
        return keys
    lo = np.minimum(graph.dst, graph.src)
    hi = np.maximum(graph.dst, graph.src)
    return np.unique(lo.astype(np.int64) * graph.n + hi)


def _undirected_edges(graph: Any) -> tuple[np.ndarray, np.ndarray]:
    keys = _undirected_keys(graph)
    return keys // graph.n, keys % graph.n


def _adjacency_csr(graph: Any) -> sp.csr_matrix:
    """Symmetric 0/1 adjacency matrix, built straight into CSR (cheaper than COO conversions)."""
    n = graph.n
    i, j = _undirected_edges(graph)
    rows = np.concatenate([i, j])
    cols = np.concatenate([j, i])
    order = np.argsort(rows * n + cols, kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])
    return sp.csr_matrix((np.ones(len(rows)), cols[order], indptr), shape=(n, n))


def connected_components(graph: Any) -> tuple[int, np.ndarray]:
    """(count, labels (N,) int) of the undirected graph; an isolated vehicle is a component."""
    if graph.n == 0:
        return 0, np.empty(0, dtype=np.int32)
    count, labels = _csgraph_components(_adjacency_csr(graph), directed=False)
    return int(count), labels


def leaderless_components(labels: np.ndarray, leaders: np.ndarray, n_components: int | None = None) -> int:
    """Number of components with no leader in them (nothing anchors them to r(t): they drift).

    labels: (N,) component of each vehicle (connected_components); n_components: their count (default
    labels.max() + 1). Counted by the compiled formation_kernel.leaderless_count: this runs every cycle."""
    labels = np.asarray(labels, dtype=np.int32)
    leaders = np.asarray(leaders, dtype=bool)
    if labels.shape != leaders.shape:
        raise ValueError(f"leaderless_components: {len(labels)} labels but {len(leaders)} leader flags")
    if n_components is None:
        n_components = int(labels.max()) + 1 if len(labels) else 0
    return int(formation_kernel.leaderless_count(labels, leaders, n_components))


def _laplacian_parts(graph: Any, kind: str):
    if kind not in ("combinatorial", "normalized"):
        raise ValueError(f"kind must be 'combinatorial' or 'normalized', got {kind!r}")
    n = graph.n
    i, j = _undirected_edges(graph)
    deg = np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
    if kind == "combinatorial":
        weights = np.ones(len(i))
        diag = deg.astype(float)
    else:
        inv_sqrt = np.zeros(n)
        inv_sqrt[deg > 0] = 1.0 / np.sqrt(deg[deg > 0])
        weights = inv_sqrt[i] * inv_sqrt[j]
        diag = (deg > 0).astype(float)
    return i, j, weights, diag


def laplacian(graph: Any, kind: str = "combinatorial") -> sp.csr_matrix:
    """Undirected Laplacian, sparse. kind "combinatorial": L = D - A. "normalized": I - D^-1/2 A D^-1/2
    (same spectrum as the random-walk D^-1 L, the matrix of an averaging law such as eq. 4; an
    isolated vehicle has a zero row)."""
    n = graph.n
    i, j, w, diag = _laplacian_parts(graph, kind)
    rows = np.concatenate([i, j, np.arange(n)])
    cols = np.concatenate([j, i, np.arange(n)])
    return sp.csr_matrix((np.concatenate([-w, -w, diag]), (rows, cols)), shape=(n, n))


def _dense_laplacian(graph: Any, kind: str) -> np.ndarray:
    i, j, w, diag = _laplacian_parts(graph, kind)
    lap = np.diag(diag)
    lap[i, j] = -w
    lap[j, i] = -w
    return lap


def _start_vector(n: int) -> np.ndarray:
    # ARPACK otherwise draws its own random start; a fixed, non-degenerate vector keeps runs identical.
    return np.cos(np.arange(n) * 0.7548776662466927) + 1.5


# Shift-invert about a small negative sigma: L - sigma I is positive definite, and the eigenvalues
# nearest sigma (0 and λ_2) are well separated after inversion even when λ_2 is small (large sparse
# fleets); sigma = -1 would make ARPACK crawl.
_SHIFT = -1e-3


def laplacian_extremes(graph: Any, kind: str = "combinatorial", spectral_max_n: int = SPECTRAL_MAX_N,
                       n_components: int | None = None) -> tuple[float, float]:
    """(λ_2, λ_max) of the undirected Laplacian in one go. λ_2, the algebraic connectivity, is 0 when
    the graph is disconnected and NaN for fewer than 2 vehicles; λ_max is 0 with no edges; both are
    NaN above spectral_max_n."""
    n = graph.n
    if n == 0 or n > spectral_max_n:
        return math.nan, math.nan
    if n_components is None:
        n_components = connected_components(graph)[0]
    if len(_undirected_keys(graph)) == 0:
        return (math.nan if n < 2 else 0.0), 0.0
    if n <= DENSE_MAX_N:
        vals = np.linalg.eigvalsh(_dense_laplacian(graph, kind))
        lambda_2 = float(vals[1]) if n >= 2 else math.nan
        return (0.0 if n_components > 1 else lambda_2), float(vals[-1])
    lap = laplacian(graph, kind)
    v0 = _start_vector(n)
    lambda_max = float(eigsh(lap, k=1, which="LA", v0=v0, tol=1e-10, return_eigenvectors=False)[0])
    if n_components > 1:
        return 0.0, lambda_max
    vals = eigsh(lap.tocsc(), k=2, sigma=_SHIFT, which="LM", v0=v0, return_eigenvectors=False)
    return float(np.sort(vals)[1]), lambda_max


def laplacian_lambda_max(graph: Any, kind: str = "combinatorial", spectral_max_n: int = SPECTRAL_MAX_N) -> float:
    """Largest eigenvalue λ_max of the undirected Laplacian (0 with no edges; NaN above spectral_max_n).

    Enters the delay margin of consensus, τ* = π / (2 k λ_max) (see `delay_margin_s`)."""
    return laplacian_extremes(graph, kind, spectral_max_n)[1]


def delay_margin_s(lambda_max: float, gain_per_s: float) -> float:
    """τ* = π / (2 k λ_max), seconds (Olfati-Saber & Murray 2004: consensus with gain k and uniform
    delay τ is stable for τ < τ*); inf with no edges."""
    if lambda_max == 0:
        return math.inf
    return math.pi / (2.0 * gain_per_s * lambda_max)


@dataclass(frozen=True, eq=False)
class EdgeChanges:
    """Undirected edges that appeared and disappeared between two cycles, each (k, 2) with i < j."""

    added: np.ndarray
    broken: np.ndarray

    @property
    def n_added(self) -> int:
        return len(self.added)

    @property
    def n_broken(self) -> int:
        return len(self.broken)


def edge_changes(previous: Any, current: Any) -> EdgeChanges:
    """Edges added and broken from `previous` to `current` (same N)."""
    if previous.n != current.n:
        raise ValueError(f"edge_changes: graphs for {previous.n} and {current.n} vehicles")
    n = current.n
    old, new = _undirected_keys(previous), _undirected_keys(current)
    if len(old) == len(new) and np.array_equal(old, new):
        return EdgeChanges(added=_NO_EDGES, broken=_NO_EDGES)  # the usual cycle: nothing changed
    added = np.setdiff1d(new, old, assume_unique=True)
    broken = np.setdiff1d(old, new, assume_unique=True)
    return EdgeChanges(added=np.column_stack([added // n, added % n]),
                       broken=np.column_stack([broken // n, broken % n]))


# --------------------------------------------------------------------------- separation


def min_separation(p_ne_m: np.ndarray, valid: np.ndarray | None = None) -> tuple[float, tuple[int, int]]:
    """Smallest distance between any two (valid, finite) vehicles and the pair (i, j), i < j.

    (inf, (-1, -1)) with fewer than two. O(N^2) for small fleets, cKDTree nearest neighbour above."""
    p_ne_m = np.asarray(p_ne_m, dtype=float)
    usable = np.isfinite(p_ne_m).all(axis=1)
    if valid is not None:
        usable &= np.asarray(valid, dtype=bool)
    idx = np.flatnonzero(usable)
    if len(idx) < 2:
        return math.inf, (-1, -1)
    pts = p_ne_m[idx]
    if len(idx) <= _NAIVE_SEPARATION_MAX_N:
        diff = pts[:, None, :] - pts[None, :, :]
        dist = np.hypot(diff[..., 0], diff[..., 1])
        dist[np.diag_indices(len(idx))] = np.inf
        a, b = np.unravel_index(np.argmin(dist), dist.shape)
        best = float(dist[a, b])
    else:
        dist, nearest = cKDTree(pts).query(pts, k=2)
        a = int(np.argmin(dist[:, 1]))
        b = int(nearest[a, 1])
        best = float(dist[a, 1])
    i, j = sorted((int(idx[a]), int(idx[b])))
    return best, (i, j)


# --------------------------------------------------------------------------- one cycle


@dataclass(frozen=True, eq=False)
class CycleMetrics:
    """What a run reports every cycle (see DESIGN 5: which law, edge breaks, connectivity)."""

    errors_m: np.ndarray
    """(N,) ||x_i - r(t) - d_i0||."""
    rms_error_m: float
    """RMS of errors_m over vehicles with a known position."""
    max_error_m: float
    n_edges: int
    n_components: int
    """Connected components of the neighbour graph (an isolated or invalid vehicle counts as one)."""
    component_labels: np.ndarray
    n_leaderless_components: int
    """Components without a leader: nothing ties them to r(t)."""
    n_without_target: int
    """Followers with no neighbours (holding)."""
    algebraic_connectivity: float
    """λ_2 of the undirected Laplacian (0 if disconnected, NaN if skipped)."""
    lambda_max: float
    """λ_max of the undirected Laplacian (NaN if skipped)."""
    edges_added: np.ndarray
    edges_broken: np.ndarray
    min_separation_m: float
    min_separation_pair: tuple[int, int]


def cycle_metrics(p_ne_m: np.ndarray, biases: np.ndarray, leaders: np.ndarray, r_ne_m: np.ndarray,
                  adjacency: Any, has_target: np.ndarray, *, previous_adjacency: Any = None,
                  valid: np.ndarray | None = None, spectral_max_n: int = SPECTRAL_MAX_N) -> CycleMetrics:
    """All per-cycle metrics. Edge changes are empty when previous_adjacency is None."""
    errors = formation_errors(p_ne_m, r_ne_m, biases)
    if valid is not None:
        errors = np.where(valid, errors, np.nan)
    finite = errors[np.isfinite(errors)]
    sep, pair = min_separation(p_ne_m, valid)
    return assemble_cycle_metrics(errors, rms_error(errors), float(finite.max()) if len(finite) else math.nan,
                                  adjacency, leaders, has_target, previous_adjacency, sep, pair, spectral_max_n)


def assemble_cycle_metrics(errors_m: np.ndarray, rms_error_m: float, max_error_m: float, adjacency: Any,
                           leaders: np.ndarray, has_target: np.ndarray, previous_adjacency: Any,
                           min_separation_m: float, min_separation_pair: tuple[int, int],
                           spectral_max_n: int = SPECTRAL_MAX_N) -> CycleMetrics:
    """CycleMetrics from the per-vehicle figures (computed by `cycle_metrics` or by the compiled
    formation kernel) plus the graph's own: structure, spectrum, leaderless components, edge changes."""
    count, labels, lambda_2, lambda_max = graph_structure(adjacency, spectral_max_n)
    if previous_adjacency is None:
        changes = EdgeChanges(np.empty((0, 2), np.int64), np.empty((0, 2), np.int64))
    elif previous_adjacency is adjacency:
        changes = EdgeChanges(added=_NO_EDGES, broken=_NO_EDGES)
    else:
        changes = edge_changes(previous_adjacency, adjacency)
    has_target = np.asarray(has_target, dtype=bool)
    return CycleMetrics(
        errors_m=errors_m, rms_error_m=float(rms_error_m), max_error_m=float(max_error_m),
        n_edges=len(_undirected_keys(adjacency)), n_components=count, component_labels=labels,
        n_leaderless_components=leaderless_components(labels, leaders, count),
        n_without_target=len(has_target) - int(np.count_nonzero(has_target)),
        algebraic_connectivity=lambda_2, lambda_max=lambda_max,
        edges_added=changes.added, edges_broken=changes.broken,
        min_separation_m=float(min_separation_m), min_separation_pair=(int(min_separation_pair[0]),
                                                                       int(min_separation_pair[1])),
    )


def graph_structure(graph: Any, spectral_max_n: int = SPECTRAL_MAX_N) -> tuple[int, np.ndarray, float, float]:
    """(components, labels, λ_2, λ_max) of the undirected graph, computed once per distinct edge set
    (and remembered in the graph's `memo` dict when it has one, as gcs.formation.Adjacency does)."""
    memo = getattr(graph, "memo", None)
    key = ("structure", spectral_max_n)
    if memo is not None and key in memo:
        return memo[key]
    keys = _undirected_keys(graph)
    result = _graph_structure(graph.n, np.ascontiguousarray(keys, dtype=np.int64).tobytes(), spectral_max_n)
    if memo is not None:
        memo[key] = result
    return result


@dataclass(frozen=True)
class _EdgeSet:
    """The undirected graph rebuilt from its edge keys (what the structure functions read)."""

    n: int
    undirected_keys: np.ndarray


@lru_cache(maxsize=64)
def _graph_structure(n: int, keys_bytes: bytes, spectral_max_n: int) -> tuple[int, np.ndarray, float, float]:
    """(components, labels, λ_2, λ_max) of one undirected edge set. In steady flight the neighbour
    graph stays the same for many cycles, and these are the costly metrics (scipy sparse, an
    eigen-decomposition), so they are computed once per distinct graph. Labels come back read-only:
    the array is shared by every cycle with this graph."""
    graph = _EdgeSet(n, np.frombuffer(keys_bytes, dtype=np.int64))
    count, labels = connected_components(graph)
    lambda_2, lambda_max = laplacian_extremes(graph, spectral_max_n=spectral_max_n, n_components=count)
    if n < 2:
        lambda_2 = math.nan
    labels.setflags(write=False)
    return count, labels, lambda_2, lambda_max
