"""Soak: a long flight of many vehicles under link faults, on the virtual clock, watched for what
only shows over time: memory growth, tables that never stop growing, telemetry and setpoint rates
that drift, errors.

    python -m tools soak                                  # 20 vehicles, 3600 s of formation, bursts + loss + jitter
    python -m tools soak --vehicles 8 --duration 600 --json soak.json
    python -m tools soak --faults scenarios/faults/reorder.toml --extra loss=0.05

Every --sample-s of simulated time it records the process's resident memory (/proc/self/statm),
the memory Python allocated (tracemalloc, unless --no-tracemalloc), the message rates per type
received at the ground station, the setpoint rate, error and drop counters and the sizes of the
tables a long run could grow (endpoint peer/parser/command tables, scheduler heap, event lists,
the recorder's buffers). The report compares the end with the first sample after the warm-up:

    memory_growth_pct   {rss, traced}: growth from the warm-up sample to the last one (traced: Python's
                        allocations when tracemalloc started with the soak, less the samples' own;
                        memory_grown_bytes gives the bytes)
    rate_drift_pct      per message type and for setpoints: last quarter's mean rate against the
                        first quarter's (of the post-warm-up formation flight); max_abs_drift_pct
                        over the streams with enough messages to tell (drift_judged_on)
    tables              {name: [after warm-up, max, last]}; grown = those whose last > after warm-up
    errors              malformed datagrams, refused packets, failed vehicles, an aborted mission
    top_growth          tracemalloc's top allocation sites by growth since the warm-up (snapshots
                        make RSS grow by themselves: judge RSS on a run with --no-tracemalloc)

Exit status 0 when within the limits (--max-growth-pct, --max-drift-pct, no errors), 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np

from gcs.scenario import Scenario, ScenarioError, from_dict, load, locate
from protocol.codec import mavlink
from protocol.faults import FaultConfigError, parse_shorthand

DEFAULT_FAULTS = "faults/bursts"  # a shipped scenario (fault_links locates it); the report names it so
DEFAULT_EXTRA = "loss=0.02,delay_ms=5,jitter_ms=10"
SPACING_M = 3.0
# A stream's drift is judged only with this many messages in each compared quarter: below, the
# counting noise of lossy links (a few %) would be taken for drift.
JUDGE_MIN_MESSAGES = 1000
_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    """This process's resident set size, from /proc (no dependency; Linux)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE_BYTES


# --light: lower telemetry/setpoint rates and a 50 Hz autopilot tick, for short soaks in CI (what a
# soak looks for, growth and drift, does not depend on them; the cost per simulated second does).
LIGHT_RATES = {"setpoint_hz": 10.0, "position_hz": 10.0, "attitude_hz": 5.0}
LIGHT_HOST = {"control_rate_hz": 50.0}


def soak_scenario(n: int, duration_s: float, links: dict, seed: int = 1, rates: dict | None = None,
                  steady_window_s: float = 60.0) -> Scenario:
    """n vehicles in a square grid formation (3 m apart) around a slow 3 m circle; the vehicle
    nearest the centre leads. Each spawns at its place in the formation at t = 0."""
    side = math.ceil(math.sqrt(n))
    cells = np.array([(k // side, k % side) for k in range(n)], float)
    biases = (cells - cells.mean(axis=0)) * SPACING_M
    leader = int(np.argmin(np.linalg.norm(biases, axis=1)))
    r0 = np.array([0.0, 3.0])  # the circle's r(0)
    vehicles = [{"spawn_ne_m": (r0 + b).tolist(), "bias_ne_m": b.tolist(), "leader": k == leader}
                for k, b in enumerate(biases)]
    return from_dict({
        "name": f"soak_{n}", "description": f"soak: {n} vehicles in a grid on a 3 m circle",
        "duration_s": duration_s, "altitude_m": 5.0, "seed": seed,
        "law": {"preset": "default", "sensing_range_m": 4.5},
        "reference": {"type": "circle", "radius_m": 3.0, "rate_rad_s": 0.05},
        "vehicles": vehicles, "links": links,
        "mission": {"takeoff_timeout_s": 60.0},
        "metrics": {"steady_window_s": steady_window_s},
        **({"rates": rates} if rates else {}),
    })


def fault_links(preset: str | Path, extra: str) -> dict:
    """A preset's [links] with the --extra shorthand merged into links.default."""
    links = load(locate(preset)).links
    default = {**links.get("default", {}), **parse_shorthand(extra, "--extra")}
    return {"default": default, "vehicle": links.get("vehicle", {})}


def _msg_name(msg_id: int) -> str:
    cls = mavlink.mavlink_map.get(msg_id)
    return getattr(cls, "msgname", None) or str(msg_id)


class Sampler:
    """Called after every chunk of virtual time by run_batch; keeps one sample per sample_s."""

    def __init__(self, sample_s: float, trace: bool) -> None:
        self.sample_s = sample_s
        self.trace = trace
        self.samples: list[dict] = []
        self.own_bytes = 0
        self._next_s = 0.0
        self._wall0 = time.perf_counter()

    def __call__(self, result) -> None:
        station = result.station
        now = station.scheduler.time()
        if now + 1e-9 < self._next_s:
            return
        self._next_s = now + self.sample_s
        before = tracemalloc.get_traced_memory()[0] if self.trace else 0
        sample = self.sample(result)
        sample["sampler_bytes"] = self.own_bytes  # what the samples so far hold (not the run's growth)
        self.samples.append(sample)
        if self.trace:
            self.own_bytes += tracemalloc.get_traced_memory()[0] - before

    def sample(self, result) -> dict:
        station, host, net = result.station, result.host, result.network
        mission = station.mission
        gcs_endpoints = [track.runner.endpoint for track in station.fleet.vehicles.values() if track.runner]
        by_type: Counter = Counter()
        for ep in gcs_endpoints:
            for peer in ep.peers.values():
                by_type.update(peer.by_type)
        vehicle_endpoints = host.endpoints
        everyone = gcs_endpoints + list(vehicle_endpoints)
        recorder = station.recorder
        tables = {
            "gcs_peers": sum(len(ep.peers) for ep in gcs_endpoints),
            "gcs_parsers": sum(len(ep.addresses) for ep in gcs_endpoints),
            "gcs_pending_commands": sum(len(ep.commands) for ep in gcs_endpoints),
            "vehicle_peers": sum(len(ep.peers) for ep in vehicle_endpoints),
            "vehicle_parsers": sum(len(ep.addresses) for ep in vehicle_endpoints),
            "vehicle_pending_commands": sum(len(ep.commands) for ep in vehicle_endpoints),
            "scheduler_heap": len(station.scheduler._heap),
            "network_paths": len(net.paths),
            "fleet_tracks": len(station.fleet.vehicles),
            "mission_events": len(mission.events) + sum(len(vm.events) for vm in mission.vehicles.values()),
            "failsafes": len(mission.failsafes),
            "vehicle_statustexts": sum(len(ap.statustexts) for ap in host.autopilots),
            "recorder_window": len(recorder._recent) if recorder is not None else 0,
            "recorder_history": len(recorder.t_formation) if recorder is not None else 0,
        }
        malformed = sum(sum(ep.malformed.values()) for ep in everyone)
        refused = sum(sum(ep.drops.values()) for ep in everyone)
        lost = sum(p.stats.lost for p in net.paths.values())
        sample = {
            "t_s": round(station.scheduler.time() - (mission.started_s or 0.0), 3),
            "phase": mission.phase,
            "wall_s": round(time.perf_counter() - self._wall0, 3),
            "rss_bytes": rss_bytes(),
            "traced_bytes": tracemalloc.get_traced_memory()[0] if self.trace else None,
            "received": {_msg_name(k): v for k, v in sorted(by_type.items())},
            "setpoints_sent": station.setpoints_sent,
            "errors": {"malformed": malformed, "refused": refused,
                       "failed_vehicles": sum(vm.state == "failed" for vm in mission.vehicles.values()),
                       "setpoints_refused": sum(ap.counters["setpoint_refused"] for ap in host.autopilots)},
            "drops": {"link_lost": lost,
                      "lost_by_sequence": sum(p.lost for ep in gcs_endpoints for p in ep.peers.values()),
                      "commands_timed_out": _timed_out(mission)},
            "tables": tables,
        }
        return sample


def _timed_out(mission) -> int:
    return sum(1 for vm in mission.vehicles.values() for _, text in vm.events if "no ACK" in text)


def report(samples: list[dict], n: int, warmup_s: float, top_growth: list[str],
           judge_min_messages: int = JUDGE_MIN_MESSAGES) -> dict:
    """Growth, drift and table sizes from the samples of the formation phase after warm-up."""
    formation = [s for s in samples if s["phase"] == "formation"]
    if len(formation) < 3:
        raise ValueError(f"only {len(formation)} samples in the formation phase: fly longer or sample more often")
    t0 = formation[0]["t_s"]
    steady = [s for s in formation if s["t_s"] - t0 >= warmup_s] or formation[-3:]
    if len(steady) < 3:
        steady = formation[-3:]
    base, last = steady[0], steady[-1]

    def growth(key):
        if base[key] is None:
            return None
        return round(grown_bytes[key] / base[key] * 100.0, 3)

    grown_bytes = {"rss_bytes": last["rss_bytes"] - base["rss_bytes"], "traced_bytes": None}
    if base["traced_bytes"] is not None:  # the soak's own samples are not the run's growth
        grown_bytes["traced_bytes"] = ((last["traced_bytes"] - last["sampler_bytes"])
                                       - (base["traced_bytes"] - base["sampler_bytes"]))

    # Rates per interval between consecutive samples, then first vs last quarter of the span.
    intervals = []
    for a, b in zip(steady, steady[1:]):
        dt = b["t_s"] - a["t_s"]
        rates = {k: (b["received"].get(k, 0) - a["received"].get(k, 0)) / dt / n for k in b["received"]}
        rates["SETPOINTS_SENT"] = (b["setpoints_sent"] - a["setpoints_sent"]) / dt / n
        intervals.append(rates)
    quarter = max(1, len(intervals) // 4)
    first, final = intervals[:quarter], intervals[-quarter:]
    quarter_s = steady[quarter]["t_s"] - steady[0]["t_s"]
    drift, mean_rates, judged = {}, {}, []
    for key in intervals[-1]:
        r0 = float(np.mean([r.get(key, 0.0) for r in first]))
        r1 = float(np.mean([r.get(key, 0.0) for r in final]))
        mean_rates[key] = round(float(np.mean([r.get(key, 0.0) for r in intervals])), 4)
        if r0 >= 0.5:  # per-vehicle Hz: streams, not the odd command or status text
            drift[key] = round((r1 - r0) / r0 * 100.0, 3)
            if min(r0, r1) * quarter_s * n >= judge_min_messages:
                judged.append(key)
    tables = {k: [base["tables"][k], max(s["tables"][k] for s in steady), last["tables"][k]] for k in last["tables"]}
    errors = {k: last["errors"][k] for k in last["errors"]}
    return {
        "samples_used": len(steady), "from_t_s": base["t_s"], "to_t_s": last["t_s"],
        "memory_growth_pct": {"rss": growth("rss_bytes"), "traced": growth("traced_bytes")},
        "memory_bytes": {"rss": [base["rss_bytes"], last["rss_bytes"]],
                         "traced": [base["traced_bytes"], last["traced_bytes"]]},
        "memory_grown_bytes": {"rss": grown_bytes["rss_bytes"], "traced": grown_bytes["traced_bytes"]},
        "rate_hz_per_vehicle": mean_rates,
        "rate_drift_pct": drift,
        "drift_judged_on": judged,
        "max_abs_drift_pct": max((abs(drift[k]) for k in judged), default=0.0),
        "tables": tables,
        "tables_grown": sorted(k for k, (b, _, e) in tables.items() if e > b),
        "errors": errors,
        "drops": last["drops"],
        "top_growth": top_growth,
    }


def run_soak(n: int = 20, duration_s: float = 3600.0, *, faults: str | Path = DEFAULT_FAULTS,
             extra: str = DEFAULT_EXTRA, sample_s: float = 60.0, warmup_s: float = 300.0, seed: int = 1,
             trace: bool = True, top: int = 10, light: bool = False,
             judge_min_messages: int = JUDGE_MIN_MESSAGES) -> dict:
    from tools.batch import run_batch

    # The recorder keeps the last steady window of errors: the warm-up must fill it (it is then bounded).
    scenario = soak_scenario(n, duration_s, fault_links(faults, extra), seed, LIGHT_RATES if light else None,
                             steady_window_s=min(60.0, max(1.0, warmup_s / 2)))
    sampler = Sampler(sample_s, trace)
    snapshots: list[tracemalloc.Snapshot] = []  # [after warm-up, latest]
    warm = {"at": None}
    snapshot_every_s = sample_s  # snapshots are slow (a walk of every traced block): one per sample

    def observe(result) -> None:
        before = len(sampler.samples)
        sampler(result)
        if len(sampler.samples) == before or not trace:
            return
        s = sampler.samples[-1]
        ft = result.station.formation_time_s
        if s["phase"] != "formation" or ft is None or ft < warmup_s:
            return
        if top <= 0:
            return
        if warm["at"] is None:
            warm["at"] = s["t_s"]
            snapshots.append(tracemalloc.take_snapshot())
        elif s["t_s"] - warm["at"] >= (len(snapshots)) * snapshot_every_s:
            # The latest in formation flight (not after the landing, which allocates its own events).
            snapshots[1:] = [tracemalloc.take_snapshot()]

    started = False
    if trace and not tracemalloc.is_tracing():
        tracemalloc.start()
        started = True
    wall0 = time.perf_counter()
    try:
        result = run_batch(scenario, write=False, history=False, observe=observe, chunk_s=min(1.0, sample_s),
                           host_config=LIGHT_HOST if light else None)
        top_growth = []
        if trace and len(snapshots) == 2:
            filters = [tracemalloc.Filter(False, tracemalloc.__file__)]
            stats = snapshots[1].filter_traces(filters).compare_to(snapshots[0].filter_traces(filters), "lineno")
            top_growth = [str(st) for st in stats[:top]]
    finally:
        if started:
            tracemalloc.stop()
    wall_s = time.perf_counter() - wall0
    summary = result.summary
    out = report(sampler.samples, n, warmup_s, top_growth, judge_min_messages)
    if summary["mission"]["phase"] != "done":
        out["errors"]["mission"] = f"{summary['mission']['phase']}: {summary['mission']['abort_reason']}"
    out.update({
        "n_vehicles": n, "duration_s": duration_s, "faults": {"preset": str(faults), "extra": extra,
                                                               "links": scenario.links},
        "seed": seed, "sample_s": sample_s, "warmup_s": warmup_s, "tracemalloc": trace,
        "wall_time_s": round(wall_s, 1), "simulated_s": round(result.station.scheduler.time(), 1),
        "mission_phase": summary["mission"]["phase"], "formation_rms_error_m": summary["formation_rms_error_m"],
        "failsafes": len(summary["failsafes"]), "samples": sampler.samples,
    })
    return out


def verdict(rep: dict, max_growth_pct: float, max_drift_pct: float) -> list[str]:
    """What is out of bounds (empty: the soak passed)."""
    problems = []
    for kind, pct in rep["memory_growth_pct"].items():
        if pct is not None and pct > max_growth_pct:
            problems.append(f"{kind} memory grew {pct:.1f} % (limit {max_growth_pct:g} %)")
    if rep["max_abs_drift_pct"] > max_drift_pct:
        problems.append(f"rate drift {rep['max_abs_drift_pct']:.1f} % (limit {max_drift_pct:g} %): "
                        f"{rep['rate_drift_pct']}")
    bad = {k: v for k, v in rep["errors"].items() if v}
    if bad:
        problems.append(f"errors: {bad}")
    return problems


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=20, help="fleet size (default 20)")
    p.add_argument("--duration", type=float, default=3600.0, help="formation flight, simulated s (default 3600)")
    p.add_argument("--faults", default=str(DEFAULT_FAULTS), help="fault preset whose [links] to use "
                   "(a file or shipped name; default faults/bursts)")
    p.add_argument("--extra", default=DEFAULT_EXTRA, help=f"link shorthand added to links.default "
                   f"(default {DEFAULT_EXTRA!r}; '' for none)")
    p.add_argument("--sample-s", type=float, default=60.0, help="sample every this many simulated s (default 60)")
    p.add_argument("--warmup-s", type=float, default=300.0, help="formation time before the baseline (default 300)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-tracemalloc", action="store_true", help="RSS only (faster)")
    p.add_argument("--light", action="store_true", help="10 Hz telemetry and setpoints, 50 Hz autopilot tick (CI)")
    p.add_argument("--max-growth-pct", type=float, default=10.0)
    p.add_argument("--max-drift-pct", type=float, default=5.0)
    p.add_argument("--json", help="write the report here (default: stdout)")
    p.set_defaults(fn=cmd_soak)


def cmd_soak(args) -> int:
    if args.vehicles < 1 or args.duration <= 0 or args.sample_s <= 0 or args.warmup_s < 0:
        print("soak: --vehicles >= 1, --duration > 0, --sample-s > 0 and --warmup-s >= 0 please", file=sys.stderr)
        return 2
    if args.warmup_s + 3 * args.sample_s > args.duration:
        print(f"soak: --duration {args.duration:g} s leaves fewer than 3 samples after the {args.warmup_s:g} s "
              f"warm-up at --sample-s {args.sample_s:g}", file=sys.stderr)
        return 2
    try:
        rep = run_soak(args.vehicles, args.duration, faults=args.faults, extra=args.extra, sample_s=args.sample_s,
                       warmup_s=args.warmup_s, seed=args.seed, trace=not args.no_tracemalloc, light=args.light)
    except (ScenarioError, FaultConfigError) as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 2
    problems = verdict(rep, args.max_growth_pct, args.max_drift_pct)
    rep["problems"] = problems
    text = json.dumps(rep, indent=2) + "\n"
    if args.json:
        Path(args.json).write_text(text)
    else:
        sys.stdout.write(text)
    g = rep["memory_growth_pct"]
    print(f"soak: {args.vehicles} vehicles, {rep['simulated_s']:g} s simulated in {rep['wall_time_s']:g} s wall; "
          f"memory growth rss {g['rss']} %, traced {g['traced']} %; max rate drift {rep['max_abs_drift_pct']} %; "
          f"tables grown {rep['tables_grown'] or 'none'}; {'PASS' if not problems else 'FAIL: ' + '; '.join(problems)}",
          file=sys.stderr)
    return 0 if not problems else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="soak", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(ap)
    args = ap.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
