"""`formation bench`: every benchmark of the project in one command, each against its baseline.

    formation bench [--quick] [--json bench.json] [--fleet-sizes 50 100 175 250] [--shards 1] [--links shared]

  1. real-time fleet  (tools/bench/fleet.py)      vehicle-sim + gcs processes over real UDP at full rates;
                                                   the largest N that keeps them (baseline: the smallest N)
  2. batch            (tools/bench/batch.py)      `formation batch` real-time factor, 4 UAVs and N = 100
                                                   (baseline: the same flights with pymavlink's codec)
  3. formation cycle  (tools/bench/formation.py)  the law per cycle against N as production runs it
                                                   (baseline: the plain-Python reference law); the
                                                   station's whole step as flights run it
  4. endpoint         (tools/bench/endpoint.py)   our MAVLink endpoint (baseline: raw pymavlink)
     UDP receive      (tools/bench/udp.py)        ground-station CPU per datagram over real UDP, shared
                                                   and per-vehicle sockets (baseline: a raw pymavlink loop)
  5. fleet physics    (tools/bench/physics.py)    compiled fleet kernel (baseline: the per-vehicle reference loop)

Each part prints its own table; a summary with the targets follows, and --json writes everything.
Default: about 4 minutes on a 2-core machine (200 s measured); --quick: about 2 (smaller fleets, shorter flights).
The machine is shared and noisy: the ratios are the figures to compare between machines.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from tools.bench import batch as bench_batch, endpoint as bench_endpoint, fleet as bench_fleet, formation as bench_formation
from tools.bench import physics as bench_physics, udp as bench_udp


def _part(title: str, fn, argv: list[str], tmp: Path, name: str):
    print(f"\n== {title}", flush=True)
    t0 = time.perf_counter()
    out = tmp / f"{name}.json"
    fn([*argv, "--json", str(out)])
    print(f"   ({time.perf_counter() - t0:.0f} s)", flush=True)
    return json.loads(out.read_text())


def summarise(results: dict) -> list[tuple[str, str, str]]:
    """(figure, value, target) rows for the closing table."""
    rows = []
    fleet_part = results.get("fleet", {})
    fleet, floor = fleet_part.get("sizes", []), fleet_part.get("empty_timer_baseline")
    if floor:
        rows.append(("empty 100 Hz timer: slots missed (baseline)", f"{100 * floor['late_fraction']:.2f}%", "-"))
    passing = [r["n"] for r in fleet if r.get("ok")]
    rows.append(("real-time fleet: largest N held", str(max(passing)) if passing else "none", "250"))
    for r in fleet:
        cyc = r.get("gcs_cycle", {})
        cpu = r.get("cpu_share_of_one_core", {})
        rows.append((f"  N={r['n']}: late ticks / cycles, GCS p95, CPU gcs+sim",
                     f"{100 * (r.get('host_ticks', {}).get('late_fraction') or 0):.2f}% / "
                     f"{100 * cyc.get('late_fraction', 0):.2f}%, {cyc.get('duration_ms', {}).get('p95', '-')} ms, "
                     f"{cpu.get('gcs', '-')}+{'+'.join(str(s) for s in cpu.get('vehicle_sim', []))}",
                     "<1%, <=10 ms"))
    for r in results.get("batch", []):
        if r.get("architecture") == "distributed":  # --compare-architectures rows
            goal = r.get("goal_ratio")
            rows.append((f"batch distributed / centralized wall time, N={r['n']}", f"{r['wall_ratio']:.2f}",
                         f"<= {goal:g}" if goal else "-"))
            continue
        base = r.get("pymavlink_codec")
        rows.append((f"batch RTF, N={r['n']} (x pymavlink codec)",
                     f"{r['ours']['rtf']:.1f}x" + (f" ({r['ours']['rtf'] / base['rtf']:.2f})" if base else ""),
                     f"{r['target_rtf']:g}x" if r.get("target_rtf") else "-"))
    for r in results.get("formation", {}).get("results", []):
        rows.append((f"formation cycle N={r['n']}, ms (x reference)",
                     f"{r['cycle_ms']:.3f} ({r['reference_ratio']:.0f})", "-"))
    for r in results.get("station", {}).get("results", []):
        rows.append((f"formation step N={r['n']}: station us per cycle (law x reference)",
                     f"{r['station_us']:.0f} ({r['reference_ratio']:.1f})", "-"))
    proto = results.get("protocol")
    if proto:
        rows.append(("endpoint round trip / raw pymavlink", f"{proto['round_trip']['ratio']:.2f}", ">= 0.65"))
    udp = results.get("udp", {}).get("rows", [])
    if udp:
        raw = udp[0]["cpu_us_per_datagram"]
        rows.append((f"UDP receive, {results['udp']['senders']} senders: us/datagram (x raw pymavlink)",
                     ", ".join(f"{r['mode']} {r['cpu_us_per_datagram']:.1f} ({r['cpu_us_per_datagram'] / raw:.2f})"
                               for r in udp[1:]), "-"))
    for r in results.get("physics", {}).get("results", []):
        rows.append((f"fleet physics N={r['n']}: vehicle-steps/s (x loop)",
                     f"{r['engine_vehicle_steps_per_s']:,.0f} ({r['engine_over_loop']:.1f})",
                     "-"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="formation bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller fleets and shorter flights (~3 min)")
    ap.add_argument("--fleet-sizes", type=int, nargs="+", help="real-time fleet sizes (default 50 100 175 250)")
    ap.add_argument("--shards", type=int, default=1, help="vehicle-sim processes in the real-time fleet")
    ap.add_argument("--links", choices=("per-vehicle", "shared"), default="per-vehicle",
                    help="real-time fleet's links: a port per vehicle (PX4 layout) or one shared link per host")
    ap.add_argument("--event-loop", choices=("asyncio", "uvloop"), default="asyncio",
                    help="event loop of the real-time fleet's processes (uvloop: optional extra)")
    ap.add_argument("--skip", nargs="+", default=[], choices=["fleet", "batch", "formation", "protocol", "physics"])
    ap.add_argument("--json", type=Path, help="write every figure here")
    args = ap.parse_args(argv)
    sizes = args.fleet_sizes or ([25, 100] if args.quick else [50, 100, 175, 250])
    t0 = time.perf_counter()
    results: dict = {"started_unix_s": time.time(), "quick": args.quick}
    with tempfile.TemporaryDirectory(prefix="formation-bench-") as tmp_name:
        tmp = Path(tmp_name)
        if "fleet" not in args.skip:
            results["fleet"] = _part("real-time fleet (separate processes, real UDP)", bench_fleet.main,
                                     ["--sizes", *map(str, sizes), "--shards", str(args.shards), "--links", args.links,
                                      "--event-loop", args.event_loop,
                                      "--formation-s", "8" if args.quick else "15"], tmp, "fleet")
        if "batch" not in args.skip:
            results["batch"] = _part("batch (virtual clock, full MAVLink)", bench_batch.main,
                                     ["--sizes", "4", "100", "--formation-s", "10" if args.quick else "30"],
                                     tmp, "batch")
        if "formation" not in args.skip:
            results["formation"] = _part("formation cycle against N", bench_formation.main,
                                         ["--sizes", "10", "100", "250", "1000", "--repeats", "3"], tmp, "formation")
            results["station"] = _part("ground station's formation step per cycle (as flights run it)",
                                       bench_formation.main,
                                       ["--station", "--sizes", "4", "30", "100", "250", "--repeats", "3"],
                                       tmp, "station")
        if "protocol" not in args.skip:
            results["protocol"] = _part("endpoint against raw pymavlink", bench_endpoint.main,
                                        ["--messages", "10000" if args.quick else "20000", "--repeats", "3"],
                                        tmp, "protocol")
            results["udp"] = _part("ground-station receive over real UDP", bench_udp.main,
                                   ["--seconds", "3" if args.quick else "5"], tmp, "udp")
        if "physics" not in args.skip:
            results["physics"] = _part("fleet physics against a per-vehicle loop", bench_physics.main,
                                       ["--sizes", "1", "4", "100", "250", "--repeats", "3"], tmp, "physics")
    results["wall_s"] = time.perf_counter() - t0
    rows = summarise(results)
    width = max(len(r[0]) for r in rows)
    print(f"\n== summary ({results['wall_s']:.0f} s)")
    print(f"{'figure':<{width}}  {'measured':<40}  target")
    for name, value, target in rows:
        print(f"{name:<{width}}  {value:<40}  {target}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
