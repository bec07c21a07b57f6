"""Benchmark: the fleet's two engines against a per-vehicle Python loop of the same model.

    python -m tools.bench.physics [--sizes 1 4 10 100 250] [--seconds 1.0] [--steps-per-call 5]
                                  [--repeats 3] [--json out.json]

For each fleet size N the same flight (every vehicle hovering at 10 m, then given a 2 m position
step in a seeded random direction and yaw) is run three ways in the same process:

  numba:     Fleet(N, engine="numba").step(): the compiled per-vehicle kernels (vehicle_sim.kernels),
             physics (RK4 at 500 Hz) plus the position loop (100 Hz) and attitude/rate loop and
             mixer (500 Hz), all vehicles and steps of a call in one compiled function;
  numpy:     Fleet(N, engine="numpy").step(): the same, numpy-vectorised over the fleet;
  loop:      N vehicle_sim.fleet.ReferenceVehicle objects stepped one after another: the same
             model, tick order and controller in plain scalar Python, one vehicle at a time.

The fleets are stepped `--steps-per-call` physics steps per Fleet.step call (default 5: what
vehicle_sim.host does at its 100 Hz tick with 500 Hz physics), so per-call overhead is included.

Reported: vehicle-steps per second of each, their ratios (ratios are what to compare across
machines: the machine is shared and noisy), and real-time factors at 500 Hz physics (simulated
seconds per wall-clock second for the whole fleet). Each figure is the best of `--repeats`.
Before timing, the three are run side by side and must agree (engines to 1e-12, loop to 1e-9).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

PHYSICS_RATE_HZ = 500.0


def load_kernels() -> dict:
    """Import (compile or load from cache) the numba kernels; how long it took and from where."""
    t0 = time.perf_counter()
    import numba

    t1 = time.perf_counter()
    from vehicle_sim import kernels
    t2 = time.perf_counter()
    stats = kernels.fleet_step.stats
    return {"numba_version": numba.__version__, "numba_import_s": t1 - t0, "kernels_ready_s": t2 - t1,
            "from_cache": sum(stats.cache_hits.values()) > 0, "caching": kernels.CACHING,
            "cache_path": stats.cache_path}


def make_fleet(n: int, engine: str, seed: int = 0):
    from vehicle_sim.fleet import Fleet

    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.array([[5.0 * (i // side), 5.0 * (i % side), -10.0] for i in range(n)])
    fleet = Fleet(n, spawn_ned=grid, physics_rate_hz=PHYSICS_RATE_HZ, engine=engine)
    fleet.set_hover(slice(None))
    fleet.armed[:] = True
    heading = rng.uniform(-np.pi, np.pi, n)
    fleet.sp_pos_ned[:] = np.column_stack([2.0 * np.cos(heading), 2.0 * np.sin(heading), rng.uniform(-1, 1, n)])
    fleet.sp_yaw_rad[:] = heading
    return fleet


def best_of(repeats: int, fn, setup=lambda: None) -> float:
    """Best wall time of `repeats` calls fn(setup()) (the least disturbed by other load); the
    setup is not timed."""
    times = []
    for _ in range(repeats):
        arg = setup()
        t0 = time.perf_counter()
        fn(arg)
        times.append(time.perf_counter() - t0)
    return min(times)


def run_steps(fleet, steps: int, per_call: int) -> None:
    for _ in range(steps // per_call):
        fleet.step(per_call)
    if steps % per_call:
        fleet.step(steps % per_call)


def check_same_model(n: int = 10, steps: int = 500) -> dict:
    from vehicle_sim.fleet import ReferenceVehicle

    fast, slow = make_fleet(n, "numba"), make_fleet(n, "numpy")
    refs = [ReferenceVehicle.from_fleet(slow, i) for i in range(n)]
    fast.step(steps)
    slow.step(steps)
    for r in refs:
        r.step(steps)
    engines = float(np.abs(fast.state - slow.state).max())
    loop = float(np.abs(slow.state - np.array([r.state for r in refs])).max())
    if engines > 1e-12 or loop > 1e-9:
        raise SystemExit(f"engines differ by {engines:g}, numpy vs loop by {loop:g}: not the same model")
    return {"numba_vs_numpy": engines, "numpy_vs_loop": loop}


def bench_size(n: int, fleet_steps: int, per_call: int, baseline_vehicle_steps: int, repeats: int) -> dict:
    from vehicle_sim.fleet import ReferenceVehicle

    out = {"n": n, "fleet_steps": fleet_steps, "steps_per_call": per_call}
    for engine in ("numba", "numpy"):
        t = best_of(repeats, lambda fleet: run_steps(fleet, fleet_steps, per_call), lambda: make_fleet(n, engine))
        out[f"{engine}_vehicle_steps_per_s"] = n * fleet_steps / t
        out[f"{engine}_us_per_step"] = t / fleet_steps * 1e6
        out[f"{engine}_real_time_factor"] = fleet_steps / t / PHYSICS_RATE_HZ

    base_steps = max(10, baseline_vehicle_steps // n)
    fleet0 = make_fleet(n, "numpy")

    def run_baseline(vehicles):
        for _ in range(base_steps):
            for v in vehicles:
                v.step()

    t_base = best_of(repeats, run_baseline, lambda: [ReferenceVehicle.from_fleet(fleet0, i) for i in range(n)])
    out["baseline_steps"] = base_steps
    out["loop_vehicle_steps_per_s"] = n * base_steps / t_base
    out["loop_real_time_factor"] = base_steps / t_base / PHYSICS_RATE_HZ
    out["numba_over_numpy"] = out["numba_vehicle_steps_per_s"] / out["numpy_vehicle_steps_per_s"]
    out["numba_over_loop"] = out["numba_vehicle_steps_per_s"] / out["loop_vehicle_steps_per_s"]
    out["numpy_over_loop"] = out["numpy_vehicle_steps_per_s"] / out["loop_vehicle_steps_per_s"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 10, 100, 250], help="fleet sizes N")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per fleet run (default 1)")
    ap.add_argument("--steps-per-call", type=int, default=5,
                    help="physics steps per Fleet.step call (default 5, as the host's 100 Hz tick)")
    ap.add_argument("--baseline-vehicle-steps", type=int, default=20000,
                    help="vehicle-steps per loop run, split over the N vehicles (default 20000)")
    ap.add_argument("--repeats", type=int, default=3, help="take the best of this many runs (default 3)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    load = load_kernels()
    diff = check_same_model()
    steps = int(round(args.seconds * PHYSICS_RATE_HZ))
    rows = [bench_size(n, steps, max(1, args.steps_per_call), args.baseline_vehicle_steps, args.repeats)
            for n in args.sizes]

    print(f"numba {load['numba_version']}: kernels {'loaded from cache' if load['from_cache'] else 'compiled'} "
          f"in {load['kernels_ready_s']:.2f} s (+ {load['numba_import_s']:.2f} s importing numba); "
          f"cache {load['cache_path'] if load['caching'] else 'disabled (no writable location)'}")
    print(f"physics {PHYSICS_RATE_HZ:.0f} Hz + position 100 Hz + attitude/rate 500 Hz, {args.steps_per_call} steps "
          f"per call, best of {args.repeats}; max state difference numba-numpy {diff['numba_vs_numpy']:.1e}, "
          f"numpy-loop {diff['numpy_vs_loop']:.1e}")
    print(f"{'':>5}{'vehicle-steps/s':^36}{'ratios':^27}{'real-time factor':^30}{'us/step':^18}")
    print(f"{'N':>5}{'numba':>12}{'numpy':>12}{'loop':>12}{'nb/np':>9}{'nb/loop':>9}{'np/loop':>9}"
          f"{'numba':>10}{'numpy':>10}{'loop':>10}{'numba':>9}{'numpy':>9}")
    for r in rows:
        print(f"{r['n']:>5}{r['numba_vehicle_steps_per_s']:>12,.0f}{r['numpy_vehicle_steps_per_s']:>12,.0f}"
              f"{r['loop_vehicle_steps_per_s']:>12,.0f}{r['numba_over_numpy']:>9.1f}{r['numba_over_loop']:>9.1f}"
              f"{r['numpy_over_loop']:>9.2f}{r['numba_real_time_factor']:>10.1f}{r['numpy_real_time_factor']:>10.2f}"
              f"{r['loop_real_time_factor']:>10.2f}{r['numba_us_per_step']:>9.1f}{r['numpy_us_per_step']:>9.1f}")
    print("real-time factor: simulated seconds per wall second for the whole fleet at 500 Hz physics")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"physics_rate_hz": PHYSICS_RATE_HZ, "repeats": args.repeats, "kernels": load,
                       "same_model_max_state_difference": diff, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
