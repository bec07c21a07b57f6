"""Benchmark: `formation batch` speed, the real-time factor of whole flights on the virtual clock.

    python -m tools.bench.batch [--sizes 4 100] [--formation-s 30] [--presets default delay_aware] [--json out.json]
    python -m tools.bench.batch --compare-architectures [--sizes 4 25 100] [--no-baseline]

Size 4 is the paper's scenario as shipped (scenarios/paper_4_circle.toml: 180 s of formation plus
take-off and landing); other sizes are grid fleets (tools/bench/fleet_scenario.py) with --formation-s of
formation. Every run is a full flight with MAVLink encoding and decoding of every message on the
in-memory network and the run directory written (tlog, metrics, summary), as `formation batch`
does it. Each run happens in a fresh process, twice: with the project's codec and with pymavlink
doing all packing and parsing (run_batch(codec="pymavlink")), the baseline in the same run.

Reported: simulated seconds, the wall time of the flight (setup, flight and logs, after imports),
the setup alone (fleet kernels loaded, links opened), and the real-time factor = simulated time /
wall time (RTF/CPU: per second of the process's CPU time, what an idle machine would give; RTF e2e:
per second of the whole `formation batch`-like process, interpreter start and imports included, what
a user waits for). Targets: 100x for the paper's 4 UAVs, 5x for 100. --presets flies each size with
each law preset too (ideal links): a preset's cost as its speed over the default law's, same run.
--compare-architectures flies each size distributed too ([architecture] mode = "distributed": a
formation companion per vehicle and the mesh relay, tools/onboard.py) and reports its wall and CPU
time over the centralized run's of the same size, same run (goal: within 2x for the paper's 4 UAVs).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TARGETS = {4: 100.0, 100: 5.0}
PRESETS = ("default", "paper", "delay_aware")
ARCHITECTURES = ("centralized", "distributed")
DISTRIBUTED_GOAL_RATIO = {4: 2.0}  # distributed wall time / centralized, at most (issue 17)

_CHILD = r"""
import json, sys, time
t_import = time.perf_counter()
from gcs.scenario import from_dict, load, locate
from tools.batch import run_batch
from tools.bench.fleet_scenario import grid_scenario
from gcs.formation import LawParams
from gcs.scenario import ArchitectureSpec
n, formation_s, out, codec, preset = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5]
architecture = sys.argv[6]
scenario = load(locate("paper_4_circle")) if n == 4 else from_dict(grid_scenario(n, duration_s=formation_s))
if preset != "default":
    scenario = scenario.with_overrides(law=LawParams.of_preset(preset, scenario.law.sensing_range_m))
if architecture != scenario.architecture.mode:
    scenario = scenario.with_overrides(architecture=ArchitectureSpec(architecture))
t0, cpu0 = time.perf_counter(), time.process_time()
result = run_batch(scenario, out, codec=codec)
wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
s = result.summary
sim_s = result.station.scheduler.time()
print(json.dumps({"n": n, "sim_s": sim_s, "wall_s": wall, "rtf": sim_s / wall, "cpu_s": cpu, "rtf_cpu": sim_s / cpu,
                  "setup_s": result.setup_s, "architecture": scenario.architecture.mode,
                  "phase": s["mission"]["phase"], "formation_rms_error_m": s["formation_rms_error_m"],
                  "datagrams": sum(path.stats.sent for path in result.network.paths.values())}))
"""


def run_one(n: int, formation_s: float, codec: str, preset: str = "default",
            architecture: str = "centralized") -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        t0 = time.perf_counter()
        child = [sys.executable, "-c", _CHILD, str(n), str(formation_s), str(Path(tmp) / "run"), codec, preset,
                 architecture]
        proc = subprocess.run(child, cwd=ROOT, capture_output=True, text=True, timeout=1800)
        process_wall_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"batch run N={n} ({codec}, {architecture}) failed: {proc.stderr.strip()[-800:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    # What a user waits for: interpreter start, imports (numba, pymavlink, numpy), setup, flight, logs.
    result["process_wall_s"] = process_wall_s
    result["rtf_end_to_end"] = result["sim_s"] / process_wall_s
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 100])
    ap.add_argument("--formation-s", type=float, default=30.0, help="formation phase of the grid fleets")
    ap.add_argument("--no-baseline", action="store_true", help="skip the pymavlink-codec runs")
    ap.add_argument("--presets", nargs="+", default=["default"], choices=PRESETS,
                    help="law presets to fly each size with (default: default only)")
    ap.add_argument("--compare-architectures", action="store_true",
                    help="also fly each size distributed; report its time over the centralized run's")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    print("    N   sim s   wall s  setup s     RTF  RTF/CPU  RTF e2e  target   pymavlink RTF  speed-up  phase  formation RMS")
    for n in args.sizes:
        ours = run_one(n, args.formation_s, "fast")
        base = None if args.no_baseline else run_one(n, args.formation_s, "pymavlink")
        row = {"n": n, "ours": ours, "pymavlink_codec": base, "target_rtf": TARGETS.get(n)}
        rows.append(row)
        target = TARGETS.get(n)
        print(f"{n:5} {ours['sim_s']:7.1f} {ours['wall_s']:8.2f} {ours['setup_s']:8.2f} {ours['rtf']:7.1f}"
              f" {ours['rtf_cpu']:8.1f} {ours['rtf_end_to_end']:8.1f}"
              f"  {target if target else '-':>6}  {base['rtf'] if base else float('nan'):14.1f}"
              f"  {ours['rtf'] / base['rtf'] if base else float('nan'):8.2f}  {ours['phase']:>5}"
              f"  {ours['formation_rms_error_m']}", flush=True)
    others = [p for p in args.presets if p != "default"]
    if others:
        print("\n    N  preset        RTF  default RTF  speed vs default  formation RMS")
    for n in args.sizes if others else ():
        plain = next(r["ours"] for r in rows if r["n"] == n)
        for preset in others:
            res = run_one(n, args.formation_s, "fast", preset)
            rows.append({"n": n, "preset": preset, "ours": res, "default_law_rtf": plain["rtf"]})
            print(f"{n:5}  {preset:11} {res['rtf']:6.1f}  {plain['rtf']:11.1f}  {res['rtf'] / plain['rtf']:16.2f}"
                  f"  {res['formation_rms_error_m']}", flush=True)
    if args.compare_architectures:
        print("\n    N  distributed: wall s  CPU s  RTF   centralized: wall s  CPU s  RTF   wall ratio  CPU ratio"
              "  goal  formation RMS (d / c)")
    for n in args.sizes if args.compare_architectures else ():
        plain = next(r["ours"] for r in rows if r["n"] == n)
        res = run_one(n, args.formation_s, "fast", architecture="distributed")
        wall_ratio, cpu_ratio = res["wall_s"] / plain["wall_s"], res["cpu_s"] / plain["cpu_s"]
        goal = DISTRIBUTED_GOAL_RATIO.get(n)
        rows.append({"n": n, "architecture": "distributed", "ours": res, "centralized": plain,
                     "wall_ratio": wall_ratio, "cpu_ratio": cpu_ratio, "goal_ratio": goal})
        verdict = "-" if goal is None else (f"<={goal:g} ok" if wall_ratio <= goal else f">{goal:g} MISS")
        print(f"{n:5}  {res['wall_s']:19.2f} {res['cpu_s']:6.2f} {res['rtf']:5.1f}  {plain['wall_s']:19.2f}"
              f" {plain['cpu_s']:6.2f} {plain['rtf']:5.1f}  {wall_ratio:10.2f} {cpu_ratio:10.2f}  {verdict:>8}"
              f"  {res['formation_rms_error_m']} / {plain['formation_rms_error_m']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
