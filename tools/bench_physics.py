"""Benchmark: the vectorised fleet engine against a per-vehicle Python loop of the same model.

    python -m tools.bench_physics [--sizes 1 10 100 250] [--seconds 1.0] [--repeats 3] [--json out.json]

For each fleet size N the same flight (every vehicle hovering at 10 m, then given a 2 m position
step in a seeded random direction and yaw) is run twice in the same process:

  fleet:     vehicle_sim.fleet.Fleet(N).step(): numpy over the whole fleet, physics (RK4 at 500 Hz)
             plus the position loop (100 Hz) and the attitude/rate loop and mixer (500 Hz);
  baseline:  N vehicle_sim.fleet.ReferenceVehicle objects stepped one after another: the same
             model, tick order and controller in plain scalar Python, one vehicle at a time.

Reported: vehicle-steps per second of each, their ratio (fleet / baseline; ratios are what to
compare across machines, the machine is shared and noisy), and the fleet's real-time factor at
500 Hz physics (simulated seconds per wall-clock second). Each figure is the best of `--repeats`.
Before timing, both engines are run side by side and must agree to 1e-9 (same model).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from vehicle_sim.fleet import Fleet, ReferenceVehicle

PHYSICS_RATE_HZ = 500.0


def make_fleet(n: int, seed: int = 0) -> Fleet:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.array([[5.0 * (i // side), 5.0 * (i % side), -10.0] for i in range(n)])
    fleet = Fleet(n, spawn_ned=grid, physics_rate_hz=PHYSICS_RATE_HZ)
    fleet.set_hover(slice(None))
    fleet.armed[:] = True
    heading = rng.uniform(-np.pi, np.pi, n)
    fleet.sp_pos_ned[:] = np.column_stack([2.0 * np.cos(heading), 2.0 * np.sin(heading), rng.uniform(-1, 1, n)])
    fleet.sp_yaw_rad[:] = heading
    return fleet


def best_of(repeats: int, fn) -> float:
    """Best wall time of `repeats` calls (the least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def check_same_model(n: int = 10, steps: int = 500) -> float:
    fleet = make_fleet(n)
    refs = [ReferenceVehicle.from_fleet(fleet, i) for i in range(n)]
    fleet.step(steps)
    for r in refs:
        r.step(steps)
    diff = float(np.abs(fleet.state - np.array([r.state for r in refs])).max())
    if diff > 1e-9:
        raise SystemExit(f"fleet and per-vehicle reference disagree by {diff:g}: not the same model")
    return diff


def bench_size(n: int, fleet_steps: int, baseline_vehicle_steps: int, repeats: int) -> dict:
    def run_fleet():
        make_fleet(n).step(fleet_steps)

    base_steps = max(10, baseline_vehicle_steps // n)

    def run_baseline():
        vehicles = [ReferenceVehicle.from_fleet(fleet0, i) for i in range(n)]
        for _ in range(base_steps):
            for v in vehicles:
                v.step()

    fleet0 = make_fleet(n)
    t_setup = best_of(repeats, lambda: make_fleet(n))
    t_fleet = max(best_of(repeats, run_fleet) - t_setup, 1e-9)
    t_base = best_of(repeats, run_baseline)
    fleet_rate = n * fleet_steps / t_fleet
    base_rate = n * base_steps / t_base
    return {
        "n": n, "fleet_steps": fleet_steps, "baseline_steps": base_steps,
        "fleet_vehicle_steps_per_s": fleet_rate, "baseline_vehicle_steps_per_s": base_rate,
        "ratio": fleet_rate / base_rate,
        "fleet_real_time_factor": fleet_steps / t_fleet / PHYSICS_RATE_HZ,
        "baseline_real_time_factor": base_steps / t_base / PHYSICS_RATE_HZ,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 250], help="fleet sizes N")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per fleet run (default 1)")
    ap.add_argument("--baseline-vehicle-steps", type=int, default=20000,
                    help="vehicle-steps per baseline run, split over the N vehicles (default 20000)")
    ap.add_argument("--repeats", type=int, default=3, help="take the best of this many runs (default 3)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    diff = check_same_model()
    steps = int(round(args.seconds * PHYSICS_RATE_HZ))
    rows = [bench_size(n, steps, args.baseline_vehicle_steps, args.repeats) for n in args.sizes]

    print(f"fleet engine vs per-vehicle scalar loop, physics {PHYSICS_RATE_HZ:.0f} Hz + position 100 Hz + "
          f"attitude/rate 500 Hz, best of {args.repeats} (same model: max state difference {diff:.1e})")
    print(f"{'N':>5}{'fleet veh-steps/s':>19}{'loop veh-steps/s':>18}{'ratio':>8}"
          f"{'fleet RTF':>11}{'loop RTF':>10}")
    for r in rows:
        print(f"{r['n']:>5}{r['fleet_vehicle_steps_per_s']:>19,.0f}{r['baseline_vehicle_steps_per_s']:>18,.0f}"
              f"{r['ratio']:>8.2f}{r['fleet_real_time_factor']:>11.2f}{r['baseline_real_time_factor']:>10.2f}")
    print("RTF: simulated seconds per wall second at 500 Hz physics (> 1 is faster than real time)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"physics_rate_hz": PHYSICS_RATE_HZ, "repeats": args.repeats,
                       "same_model_max_state_difference": diff, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
