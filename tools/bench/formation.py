"""Benchmark: one cycle of the formation law as production runs it, against the plain reference.

    python -m tools.bench.formation [--sizes 10 100 250 1000] [--repeats 5] [--json out.json]
    python -m tools.bench.formation --station [--sizes 4 30 100 250]

Fleet: biases on a square grid with 3 m spacing, positions = r(t) + bias + 0.4 m (1 sigma) seeded
jitter, random velocities, one leader per ~100 vehicles; the default law (hysteresis, neighbours'
velocity feed-forward) with d = 4 m, so each vehicle has about four neighbours (the diagonals at
4.24 m are mostly out). Every cycle starts from the previous cycle's adjacency, as in flight.

Timed per cycle:

  cycle:      gcs.formation.formation_step with per-cycle metrics (errors, components, algebraic
              connectivity, lambda_max, edge changes, minimum separation), as flights run it: one
              compiled call up to FUSED_MAX_N vehicles, the k-d tree path above;
  law:        the same without metrics (neighbour sets, eq. 4, feed-forward);
  reference:  gcs.formation_reference.formation_step, the plain-Python law (the baseline);
  search:     gcs.formation.neighbor_sets alone, against an O(N^2) numpy distance matrix written
              here (the baseline for the neighbour search: what the k-d tree saves).

--station times the ground station's whole formation step instead, GroundStation._formation as a
flight runs it every setpoint cycle: r(t) and the biases at t, leader failover, the participating
mask, formation_step with metrics, and the target latching. The station is fed a flight-like
sequence of snapshots (the fleet drifting a few cm around its places, data 0-60 ms old, the neighbour
graph steady as in the shipped scenarios' flights); N = 4 is scenarios/paper_4_circle.toml, other
sizes are tools/bench/fleet_scenario.py grids. Reported in microseconds of CPU time per cycle (the
machine is shared: CPU time is what other load disturbs least), next to the law alone
(formation_step with r(t) on the same snapshots) and the plain reference on them (the baseline).

Each figure is the best of --repeats batches (the least disturbed by other load; the machine is
shared, compare ratios rather than absolute times across machines). Before timing, production
and the reference must give the same neighbour sets and targets.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from gcs import formation_reference
from gcs.fleet import PX4, Fleet, VehicleTrack
from gcs.formation import FUSED_MAX_N, LawParams, formation_step, neighbor_sets
from gcs.mission import READY
from gcs.references import Circle
from gcs.scenario import from_dict, load, locate
from gcs.station import GroundStation
from protocol import modes
from protocol.codec import mavlink
from tools.bench.fleet_scenario import grid_scenario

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


def best_ms_per_cycle(fn, cycles: int, repeats: int, clock=time.perf_counter) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = clock()
        for _ in range(cycles):
            fn()
        best = min(best, (clock() - t0) / cycles)
    return best * 1e3


def search_all_pairs(p_ne_m: np.ndarray, params: LawParams, previous) -> list[list[int]]:
    """Eq. 3 with hysteresis from the full (N, N) distance matrix: the O(N^2) search, the baseline
    for the neighbour search (every vehicle usable, as in these fleets)."""
    dx = p_ne_m[:, None, 0] - p_ne_m[None, :, 0]
    dy = p_ne_m[:, None, 1] - p_ne_m[None, :, 1]
    dist = np.sqrt(dx * dx + dy * dy)
    linked = dist <= params.sensing_range_m
    if previous is not None and params.neighbor_mode == "hysteresis":
        before = np.zeros_like(linked)
        before[previous.dst, previous.src] = True
        linked |= (dist <= params.sensing_range_m + params.hysteresis_margin_m) & (before | before.T)
    np.fill_diagonal(linked, False)
    return [np.flatnonzero(row).tolist() for row in linked]


def _check_against_reference(cycle, ref, where: str) -> None:
    n = len(ref.has_target)
    if (cycle.adjacency.to_lists() != ref.neighbor_lists
            or cycle.targets.p_target_ne_m.tobytes() != np.array(ref.p_target_ne_m, dtype=float).reshape(n, 2).tobytes()
            or cycle.targets.v_target_ne_m_s.tobytes() != np.array(ref.v_target_ne_m_s, dtype=float).reshape(n, 2).tobytes()):
        raise SystemExit(f"{where}: production and the plain reference differ")


def _timed(fn, repeats: int, budget_s: float, clock=time.perf_counter, max_cycles: int = 2000) -> float:
    t0 = time.perf_counter()
    fn()  # warm-up, and sizing of the batch
    once = time.perf_counter() - t0
    cycles = max(1, min(max_cycles, int(budget_s / max(once, 1e-6))))
    return best_ms_per_cycle(fn, cycles, repeats, clock)


def bench_size(n: int, repeats: int, budget_s: float = 0.2) -> dict:
    p, v, biases, leaders, r, r_dot = make_fleet(n)
    params = LawParams.default(SENSING_RANGE_M)
    previous = neighbor_sets(p, biases, params)
    args = (p, v, biases, leaders, r, r_dot, params)
    cycle = formation_step(*args, previous_adjacency=previous)
    previous_lists = previous.to_lists()
    _check_against_reference(cycle, formation_reference.formation_step(*args, previous_lists=previous_lists),
                             f"N={n}")
    if search_all_pairs(p, params, previous) != cycle.adjacency.to_lists():
        raise SystemExit(f"N={n}: the O(N^2) search and neighbor_sets differ")

    timings = {
        "cycle_ms": lambda: formation_step(*args, previous_adjacency=previous),
        "law_ms": lambda: formation_step(*args, previous_adjacency=previous, with_metrics=False),
        "reference_ms": lambda: formation_reference.formation_step(*args, previous_lists=previous_lists),
        "search_ms": lambda: neighbor_sets(p, biases, params, previous),
        "search_all_pairs_ms": lambda: search_all_pairs(p, params, previous),
    }
    row: dict = {"n": n, "path": "compiled" if n <= FUSED_MAX_N else "kdtree",
                 "mean_neighbors": float(cycle.adjacency.degree.mean()), "edges": cycle.adjacency.n_edges}
    for name, fn in timings.items():
        # The reference takes up to seconds per cycle at N = 1000: fewer batches of it.
        reps = min(repeats, 2) if name == "reference_ms" and n > 250 else repeats
        row[name] = _timed(fn, reps, budget_s)
    row["reference_ratio"] = row["reference_ms"] / row["cycle_ms"]
    row["search_ratio"] = row["search_all_pairs_ms"] / row["search_ms"]
    return row


# --------------------------------------------------------------------------- the station's step


SNAPSHOTS = 200  # distinct cycles fed to the station, in a loop


class _SetClock:
    """The station only reads the time; the benchmark sets it."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def time(self) -> float:
        return self.now_s


def make_station(n: int, seed: int = 0):
    """A GroundStation in its formation phase with n armed OFFBOARD tracks, and SNAPSHOTS
    (t, p, v, age) cycles to feed it."""
    scenario = load(locate()) if n == 4 else from_dict(grid_scenario(n))  # 4: the shipped paper circle
    clock = _SetClock()
    fleet = Fleet(clock)
    station = GroundStation(scenario, clock, fleet, lambda track: None)
    for sysid in scenario.sysids:
        fleet.vehicles[sysid] = VehicleTrack(sysid, profile=PX4, base_mode=mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                             custom_mode=modes.px4_custom_mode(modes.PX4_OFFBOARD))
        station.mission.vehicles[sysid].state = READY
    station.mission.phase = "formation"
    station.mission.formation_start_s = 0.0
    rng = np.random.default_rng(seed)
    biases, reference = scenario.biases, scenario.reference()
    drift = np.zeros((n, 2))
    cycles = []
    for k in range(SNAPSHOTS):
        t = (k + 1) * station.period_s
        r, r_dot = reference.at(t)
        drift = 0.98 * drift + rng.normal(0.0, 0.01, (n, 2))  # wanders ~5 cm, as flights hold formation
        p = r + biases + drift
        v = r_dot + rng.normal(0.0, 0.1, (n, 2))
        age = rng.uniform(0.0, 0.06, n)
        cycles.append((t, p, v, age))
    return station, clock, cycles


def bench_station(n: int, repeats: int, budget_s: float = 0.3) -> dict:
    station, clock, cycles = make_station(n)
    scenario = station.scenario
    biases, leaders, params, reference = scenario.biases, scenario.leaders, scenario.law, scenario.reference()
    state = {"k": 0, "adjacency": None, "lists": None}

    def station_step():
        t, p, v, age = cycles[state["k"] % SNAPSHOTS]
        state["k"] += 1
        clock.now_s = t
        station._formation(p, v, age)

    def law():
        t, p, v, age = cycles[state["k"] % SNAPSHOTS]
        state["k"] += 1
        r, r_dot = reference.at(t)
        state["adjacency"] = formation_step(p, v, biases, leaders, r, r_dot, params,
                                            previous_adjacency=state["adjacency"], ages_s=age).adjacency

    def law_reference():
        t, p, v, age = cycles[state["k"] % SNAPSHOTS]
        state["k"] += 1
        r, r_dot = reference.at(t)
        state["lists"] = formation_reference.formation_step(p, v, biases, leaders, r, r_dot, params,
                                                            previous_lists=state["lists"], ages_s=age).neighbor_lists

    # Both laws over every snapshot from the same start, hysteresis carried: the same cycles throughout.
    adjacency, lists = None, None
    for k, (t, p, v, age) in enumerate(cycles):
        r, r_dot = reference.at(t)
        cycle = formation_step(p, v, biases, leaders, r, r_dot, params, previous_adjacency=adjacency, ages_s=age)
        ref = formation_reference.formation_step(p, v, biases, leaders, r, r_dot, params, previous_lists=lists,
                                                 ages_s=age)
        _check_against_reference(cycle, ref, f"station N={n}, cycle {k}")
        adjacency, lists = cycle.adjacency, ref.neighbor_lists

    row: dict = {"n": n}
    for name, fn in (("law_reference_us", law_reference), ("law_us", law), ("station_us", station_step)):
        state.update(k=0, adjacency=None, lists=None)
        warm_up = 20 if fn is law_reference else SNAPSHOTS  # one pass over the snapshots (caches, first calls)
        for _ in range(warm_up):
            fn()
        t0 = time.perf_counter()
        fn()
        once = time.perf_counter() - t0
        low = 10 if fn is law_reference else SNAPSHOTS  # the reference is slow: short batches of it
        batch = max(low, min(20 * SNAPSHOTS, int(budget_s / max(once, 1e-7))))
        row[name] = best_ms_per_cycle(fn, batch, repeats, time.process_time) * 1e3
    row["reference_ratio"] = row["law_reference_us"] / row["law_us"]
    row["edges"] = station.adjacency.n_edges
    return row


def main_station(sizes: list[int], repeats: int, json_path: str | None) -> int:
    rows = [bench_station(n, repeats) for n in sizes]
    print(f"ground station formation step (GroundStation._formation), {SNAPSHOTS} drifting snapshots, "
          f"best of {repeats}; CPU us per cycle")
    print(f"{'N':>6}{'edges':>7}{'reference':>11}{'law':>9}{'ratio':>8}{'station step':>14}")
    for r in rows:
        print(f"{r['n']:>6}{r['edges']:>7}{r['law_reference_us']:>11.1f}{r['law_us']:>9.1f}"
              f"{r['reference_ratio']:>8.1f}{r['station_us']:>14.1f}")
    print(f"law: formation_step with metrics and r(t) as flights run it (compiled up to {FUSED_MAX_N} vehicles, "
          "k-d tree above); reference: the plain-Python law (no metrics), the baseline; ratio = reference / law; "
          "station step: all of _formation")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"snapshots": SNAPSHOTS, "repeats": repeats, "results": rows}, f, indent=2)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", help="fleet sizes N (default 10 100 250 1000; "
                    "with --station 4 30 100 250)")
    ap.add_argument("--station", action="store_true", help="time the ground station's whole formation step")
    ap.add_argument("--repeats", type=int, default=5, help="best of this many batches (default 5)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.station:
        return main_station(args.sizes or [4, 30, 100, 250], args.repeats, args.json)

    rows = [bench_size(n, args.repeats) for n in args.sizes or [10, 100, 250, 1000]]
    print(f"formation cycle, default law (hysteresis + feed-forward), d = {SENSING_RANGE_M:g} m, grid "
          f"{SPACING_M:g} m + {JITTER_M:g} m jitter, best of {args.repeats}; ms per cycle")
    print(f"{'N':>6}{'path':>10}{'nbrs':>6}{'cycle':>9}{'law':>9}{'reference':>11}{'ratio':>8}"
          f"{'search':>9}{'O(N^2)':>9}{'ratio':>8}")
    for r in rows:
        print(f"{r['n']:>6}{r['path']:>10}{r['mean_neighbors']:>6.1f}{r['cycle_ms']:>9.3f}{r['law_ms']:>9.3f}"
              f"{r['reference_ms']:>11.3f}{r['reference_ratio']:>8.0f}{r['search_ms']:>9.3f}"
              f"{r['search_all_pairs_ms']:>9.3f}{r['search_ratio']:>8.1f}")
    print("cycle: formation_step with metrics (production); law: without metrics; reference: the plain-Python "
          "law, ratio = reference / cycle;\nsearch: neighbor_sets; O(N^2): the all-pairs numpy search, "
          "ratio = O(N^2) / search")
    verdict = ""
    at_1000 = [r for r in rows if r["n"] == 1000]
    if at_1000:
        ok = at_1000[0]["law_ms"] <= TARGET_MS_AT_1000
        verdict = "met" if ok else "MISSED"
        print(f"target: the law (no metrics) <= {TARGET_MS_AT_1000} ms at N = 1000: {verdict} "
              f"({at_1000[0]['law_ms']:.3f} ms)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"sensing_range_m": SENSING_RANGE_M, "spacing_m": SPACING_M, "jitter_m": JITTER_M,
                       "repeats": args.repeats, "target_ms_at_1000": TARGET_MS_AT_1000,
                       "target": verdict or None, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
