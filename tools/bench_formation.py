"""Benchmark: one cycle of the formation law with the spatial index against the O(N^2) computation.

    python -m tools.bench_formation [--sizes 10 100 250 1000] [--repeats 5] [--json out.json]

Fleet: biases on a square grid with 3 m spacing, positions = r(t) + bias + 0.4 m (1 sigma) seeded
jitter, random velocities, one leader per ~100 vehicles; the default law (hysteresis, neighbours'
velocity feed-forward) with d = 4 m, so each vehicle has about four neighbours (the diagonals at
4.24 m are mostly out). Every cycle starts from the previous cycle's adjacency, as in flight.

Timed per cycle, both variants in the same run:

  law:          neighbour sets (eq. 3 with hysteresis) + eq. 4 + velocity feed-forward;
  law+metrics:  gcs.formation.formation_step with per-cycle metrics (errors, components, algebraic
                connectivity, lambda_max, edge changes, minimum separation);

  index: scipy cKDTree neighbour search;  naive: the (N, N) distance matrix.

Each figure is the best of --repeats batches (the least disturbed by other load; the machine is
shared, compare ratios rather than absolute times across machines). Before timing, both neighbour
searches must give identical adjacency.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from gcs.formation import LawParams, formation_step, generate, neighbor_sets
from gcs.references import Circle

SPACING_M = 3.0
JITTER_M = 0.4
SENSING_RANGE_M = 4.0
TARGET_MS_AT_1000 = 1.5


def make_fleet(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = int(math.ceil(math.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(-1, 2)[:n]
    biases = grid * SPACING_M - (side - 1) * SPACING_M / 2
    r, r_dot = Circle().at(12.0)
    p = r + biases + rng.normal(0.0, JITTER_M, (n, 2))
    v = r_dot + rng.normal(0.0, 0.2, (n, 2))
    leaders = np.zeros(n, dtype=bool)
    leaders[:: max(1, n // max(1, n // 100))] = True
    return p, v, biases, leaders, r, r_dot


def best_ms_per_cycle(fn, cycles: int, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(cycles):
            fn()
        best = min(best, (time.perf_counter() - t0) / cycles)
    return best * 1e3


def bench_size(n: int, repeats: int, budget_s: float = 0.2) -> dict:
    p, v, biases, leaders, r, r_dot = make_fleet(n)
    params = LawParams.default(SENSING_RANGE_M)
    previous = neighbor_sets(p, biases, params, method="kdtree")
    kd = neighbor_sets(p, biases, params, previous, method="kdtree")
    naive = neighbor_sets(p, biases, params, previous, method="naive")
    if kd != naive:
        raise SystemExit(f"N={n}: cKDTree and naive neighbour sets differ")

    def law(method: str):
        def run():
            adj = neighbor_sets(p, biases, params, previous, method=method)
            generate(p, v, biases, leaders, r, r_dot, adj, params)
        return run

    def law_with_metrics(method: str):
        def run():
            formation_step(p, v, biases, leaders, r, r_dot, params, previous_adjacency=previous, method=method)
        return run

    row: dict = {"n": n, "mean_neighbors": float(kd.degree.mean()), "edges": kd.n_edges}
    for name, make in (("law", law), ("law_metrics", law_with_metrics)):
        for method in ("kdtree", "naive"):
            fn = make(method)
            t0 = time.perf_counter()
            fn()  # warm-up, and sizing of the batch
            once = time.perf_counter() - t0
            cycles = max(1, min(2000, int(budget_s / max(once, 1e-6))))
            row[f"{name}_{method}_ms"] = best_ms_per_cycle(fn, cycles, repeats)
        row[f"{name}_ratio"] = row[f"{name}_naive_ms"] / row[f"{name}_kdtree_ms"]
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 250, 1000], help="fleet sizes N")
    ap.add_argument("--repeats", type=int, default=5, help="best of this many batches (default 5)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    rows = [bench_size(n, args.repeats) for n in args.sizes]
    print(f"formation cycle, default law (hysteresis + feed-forward), d = {SENSING_RANGE_M:g} m, grid "
          f"{SPACING_M:g} m + {JITTER_M:g} m jitter, best of {args.repeats}; ms per cycle")
    print(f"{'N':>6}{'nbrs':>6}{'law index':>11}{'law naive':>11}{'ratio':>8}"
          f"{'+metrics index':>16}{'+metrics naive':>16}{'ratio':>8}")
    for r in rows:
        print(f"{r['n']:>6}{r['mean_neighbors']:>6.1f}{r['law_kdtree_ms']:>11.3f}{r['law_naive_ms']:>11.3f}"
              f"{r['law_ratio']:>8.1f}{r['law_metrics_kdtree_ms']:>16.3f}{r['law_metrics_naive_ms']:>16.3f}"
              f"{r['law_metrics_ratio']:>8.1f}")
    print("law: neighbour sets + eq. 4 + feed-forward; +metrics: formation_step with per-cycle metrics;"
          " ratio = naive / index")
    verdict = ""
    at_1000 = [r for r in rows if r["n"] == 1000]
    if at_1000:
        ok = at_1000[0]["law_kdtree_ms"] <= TARGET_MS_AT_1000
        verdict = "met" if ok else "MISSED"
        print(f"target: law with the index <= {TARGET_MS_AT_1000} ms at N = 1000: {verdict} "
              f"({at_1000[0]['law_kdtree_ms']:.3f} ms)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sensing_range_m": SENSING_RANGE_M, "spacing_m": SPACING_M, "jitter_m": JITTER_M,
                       "repeats": args.repeats, "target_ms_at_1000": TARGET_MS_AT_1000,
                       "target": verdict or None, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
