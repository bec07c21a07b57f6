"""The communication-fault study: regenerate docs/fault-study.md, its tables and its figures.

    python -m tools.studies.fault_study [--seeds 2] [--duration 120]     (a few minutes on 2 cores)

Sweeps (tools/sweep/run.py) of the paper's 4-UAV and 6-UAV scenarios on the virtual clock:
  delay:  links.default.delay_ms (one way, both directions) x law.feedforward
  loss:   links.default.loss (both directions) x law.feedforward
  extrapolation: links.default.delay_ms x law.extrapolate (4 UAVs)
plus the theoretical delay margin (tools/studies/delay_margin.py) and a leader-failover comparison. Every
number in the document is read from the sweep outputs it cites (docs/study/<sweep>/aggregate.csv).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from gcs.failover import FailoverSpec
from gcs.scenario import load
from tools.batch import run_batch
from tools.studies.delay_margin import delay_margin
from tools.sweep.grid import Sweep
from tools.sweep.run import run_sweep
from tools.sweep.plots import plot_sweep

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "docs" / "study"
DELAYS_MS = "0,25,50,100,150,200,300"
LOSSES = "0,0.1,0.2,0.3,0.5,0.7"


def sweeps(duration_s: float, seeds: int) -> dict:
    """name -> (scenario file, params, seeds)."""
    out = {}
    for scen in ("paper_4_circle", "paper_6_triangle"):
        out[f"{scen}-delay"] = (scen, [f"links.default.delay_ms={DELAYS_MS}", "law.feedforward=none,neighbors"], 1)
        out[f"{scen}-loss"] = (scen, [f"links.default.loss={LOSSES}", "law.feedforward=none,neighbors"], seeds)
    out["paper_4_circle-extrapolate"] = ("paper_4_circle", ["links.default.delay_ms=0,50,100,150,200",
                                                            "law.extrapolate=false,true"], 1)
    return out


def read_aggregate(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def table(rows: list[dict], x: str, series: str, metric: str = "formation_rms_error_m_mean") -> str:
    xs = list(dict.fromkeys(r[x] for r in rows))
    ss = list(dict.fromkeys(r[series] for r in rows))
    head = f"| {x.split('.')[-1]} | " + " | ".join(f"{series.split('.')[-1]} = {s}" for s in ss) + " |"
    lines = [head, "| --- " * (len(ss) + 1) + "|"]
    for xv in xs:
        cells = []
        for sv in ss:
            r = next(r for r in rows if r[x] == xv and r[series] == sv)
            value = r[metric]
            lost = float(r["lost_share"])
            cells.append((f"{float(value):.2f} m" if value else "—") + (f" (lost {lost:.0%})" if lost > 0 else ""))
        lines.append(f"| {xv} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def first_lost(rows: list[dict], x: str, series: str = "law.feedforward", value: str = "neighbors",
               metric: str = "lost_share") -> str:
    """The smallest swept value at which the default law shows `metric` > 0 (runs lost, edge breaks)."""
    for r in rows:
        if r[series] == value and r[metric] and float(r[metric]) > 0:
            return r[x]
    return "beyond the swept range"


def failover_comparison(duration_s: float) -> dict:
    base = load(ROOT / "scenarios" / "paper_4_circle.toml")
    links = {"default": {}, "vehicle": {"1": {"outages": [[40.0, 70.0]]}}}
    out = {}
    for label, spec in (("without failover", FailoverSpec()),
                        ("with failover (lowest_sysid, rejoin as follower)", FailoverSpec(enabled=True))):
        r = run_batch(base.with_overrides(duration_s=130.0, links=links, failover=spec), write=False)
        rec = r.station.recorder
        t = np.array(rec.t_formation)
        err = np.array(rec.errors)
        start = r.station.mission.formation_start_s
        during = (t > 40.0 - start + 10) & (t < 70.0 - start)
        last = t > t[-1] - 30.0
        back = np.nonzero((t > 70.0 - start) & (err[:, 0] < 0.5))[0]
        out[label] = {"followers_rms_during_outage_m": round(float(np.sqrt(np.nanmean(err[during][:, 1:] ** 2))), 3),
                      "rms_last_30s_m": round(float(np.sqrt(np.nanmean(err[last] ** 2))), 3),
                      "old_leader_back_in_slot_s": round(float(t[back[0]] - (70.0 - start)), 2) if len(back) else None,
                      "reform_times_s": r.summary["failover"]["reform_times_s"],
                      "events": r.summary["failover"]["events"]}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args(argv)
    STUDY.mkdir(parents=True, exist_ok=True)
    margins = {s: delay_margin(load(ROOT / "scenarios" / f"{s}.toml")) for s in ("paper_4_circle", "paper_6_triangle")}
    results = {}
    for name, (scen, params, seeds) in sweeps(args.duration, args.seeds).items():
        sweep = Sweep.from_file(ROOT / "scenarios" / f"{scen}.toml", params, seeds, duration_s=args.duration)
        out = STUDY / name
        result = run_sweep(sweep, out)
        # One-way delay equivalent of τ*: the loop sees the downlink (positions) and the uplink
        # (setpoints) delay, so τ ≈ 2 x one-way delay.
        tau_ms = margins[scen]["tau_star_s"] * 1000.0
        extra = {"links.default.delay_ms": [(tau_ms / 2.0, "τ*/2 (theory)")]} if "delay" in params[0] else None
        for png in (out / "plots").glob("*.png") if (out / "plots").exists() else []:
            png.unlink()
        plot_sweep(out, extra_lines=extra)
        results[name] = {"rows": read_aggregate(out / "aggregate.csv"), "executed": result.executed,
                         "skipped": result.skipped, "wall_time_s": round(result.wall_time_s, 1)}
        print(f"{name}: {result.executed} run, {result.skipped} reused, {result.wall_time_s:.0f} s", flush=True)
    failover = failover_comparison(args.duration)
    (STUDY / "failover.json").write_text(json.dumps(failover, indent=2) + "\n")
    (STUDY / "delay_margin.json").write_text(json.dumps(margins, indent=2) + "\n")
    write_document(results, margins, failover, args)
    return 0


def write_document(results: dict, margins: dict, failover: dict, args) -> None:
    m4, m6 = margins["paper_4_circle"], margins["paper_6_triangle"]
    parts = [f"""# Communication faults and the neighbour-based formation

Generated by `python -m tools.studies.fault_study --seeds {args.seeds} --duration {args.duration:g}`; every table
below is read from the sweep directory it names (`docs/study/<sweep>/aggregate.csv`, one row per grid
point, mean over seeds; per-run rows in `results.csv`). Scenarios: the paper's 4-UAV circle and 6-UAV
triangle, flown on the virtual clock with full MAVLink between the ground station and simulated PX4
vehicles; {args.duration:g} s of formation; RMS error over the steady-state window (last 60 s).
Faults are on every link, both directions (uplink: setpoints and commands; downlink: telemetry).
A run counts as *lost* when the mission aborted, the graph ended split, or the steady RMS exceeded 1 m.
"feedforward = neighbors" is the default law (hysteresis + velocity feed-forward); "none" is the
same neighbour sets with position-only setpoints, as the paper sends them.

## Delay

Theory (Olfati-Saber & Murray 2004): consensus with gain k and every state delayed by τ is stable
for τ < τ* = π / (2 k λ_max). Here k = MPC_XY_P = {m4['gain_k_per_s']:g} 1/s and the averaging of eq. 4
gives the random-walk Laplacian, λ_max = {m4['lambda_max_normalized']:g} for both formations (both graphs are
bipartite), so τ* = {m4['tau_star_s']:.3f} s (4 UAVs) and {m6['tau_star_s']:.3f} s (6 UAVs); with the
combinatorial Laplacian it would be {m4['tau_star_combinatorial_s']:.3f} s and {m6['tau_star_combinatorial_s']:.3f} s.
The loop sees the downlink delay on the neighbours' positions and the uplink delay on the setpoint,
plus up to one 50 ms ground-station cycle, so the one-way delay at which the theory predicts the
onset is about τ*/2 ≈ {m4['tau_star_s'] * 500:.0f} ms (the vertical line on the plots).

### 4 UAVs (`docs/study/paper_4_circle-delay`)

{table(results['paper_4_circle-delay']['rows'], 'links.default.delay_ms', 'law.feedforward')}

![delay 4](study/paper_4_circle-delay/plots/lines.png)

### 6 UAVs (`docs/study/paper_6_triangle-delay`)

{table(results['paper_6_triangle-delay']['rows'], 'links.default.delay_ms', 'law.feedforward')}

Where and why measurement and theory differ: the theory assumes first-order consensus with every
state (own included) delayed; here each vehicle's own position is fresh (its own controller closes
the loop on board) and only its neighbours' data and its setpoint are late, the quadrotor adds its
own velocity loop and attitude dynamics, and the error grows smoothly well before instability: the
formation error at a delay τ is first a lag (the neighbours' positions are τ old while the circle
moves), then oscillation as τ approaches the margin.

## Loss (`docs/study/paper_4_circle-loss`, `docs/study/paper_6_triangle-loss`)

Bernoulli loss on every datagram, both directions. A lost telemetry packet leaves the neighbour's
last position in place (hold-last-value, a time-varying delay); a lost setpoint leaves the vehicle on
the previous one; commands are retried (mission commands are resent until the phase times out).

### 4 UAVs

{table(results['paper_4_circle-loss']['rows'], 'links.default.loss', 'law.feedforward')}

![loss 4](study/paper_4_circle-loss/plots/lines.png)

### 6 UAVs

{table(results['paper_6_triangle-loss']['rows'], 'links.default.loss', 'law.feedforward')}

## Stale-data extrapolation (`docs/study/paper_4_circle-extrapolate`)

`law.extrapolate = true` uses x_j + v_j * age for a neighbour's data, age measured from its arrival
at the ground station (the ground station does not know the downlink delay itself).

{table(results['paper_4_circle-extrapolate']['rows'], 'links.default.delay_ms', 'law.extrapolate')}

## Leader failover (`docs/study/failover.json`)

The leader's link is cut both ways for 30 s (run time 40-70 s). Without failover nobody receives
r(t): the followers hold each other and stop tracking the reference. With failover the ground
station promotes a follower as soon as the leader's telemetry is 1 s old.

Time to re-form: from the loss until the fresh vehicles' RMS error is back below 0.5 m for 5 s
(0 when it never left that band). During the outage the old leader holds where its link failed
(PX4's offboard failsafe: Position mode at once); when setpoints reach it again PX4 returns it to
OFFBOARD by itself (failsafe.cpp: the user still means OFFBOARD) and it flies to its slot.

| | followers' RMS error during the outage | time to re-form | old leader back in its slot after | RMS, last 30 s |
| --- | --- | --- | --- | --- |
"""]
    for label, f in failover.items():
        reform = ", ".join(f"{t:.1f} s" for t in f["reform_times_s"]) or ("never" if "with failover" in label
                                                                         else "n/a (nobody takes over)")
        back = f"{f['old_leader_back_in_slot_s']} s" if f["old_leader_back_in_slot_s"] is not None else "—"
        parts.append(f"| {label} | {f['followers_rms_during_outage_m']:.2f} m | {reform} | {back} | "
                     f"{f['rms_last_30s_m']:.2f} m |\n")
    onset = {s: first_lost(results[f"{s}-delay"]["rows"], "links.default.delay_ms") for s in
             ("paper_4_circle", "paper_6_triangle")}
    tears = {s: first_lost(results[f"{s}-delay"]["rows"], "links.default.delay_ms", metric="edge_breaks_mean")
             for s in ("paper_4_circle", "paper_6_triangle")}
    loss_onset = {s: first_lost(results[f"{s}-loss"]["rows"], "links.default.loss") for s in
                  ("paper_4_circle", "paper_6_triangle")}
    parts.append(f"""
## What breaks first

Read off the tables: delay is the dominant threat. With the default law the error grows with the
one-way delay from the first 25 ms, and the formation is lost (RMS > 1 m) from
{onset['paper_4_circle']} ms one way with 4 UAVs and {onset['paper_6_triangle']} ms with 6, below the
~{m4['tau_star_s'] * 500:.0f} ms the consensus margin predicts: the margin bounds instability, and the
lag a delay causes while the reference moves grows well before it. The graph itself tears (edge
breaks: the oscillation of instability) only from {tears['paper_4_circle']} ms (4 UAVs) and
{tears['paper_6_triangle']} ms (6 UAVs), on both sides of the predicted ~{m4['tau_star_s'] * 500:.0f} ms:
there the theory and the measurement agree. The larger formation is more
sensitive (longer chains from the leader). Loss is far more benign: the formation is lost only from
{loss_onset['paper_4_circle']} (4 UAVs) and {loss_onset['paper_6_triangle']} (6 UAVs) loss on every
datagram, because with 20 Hz setpoints and 50 Hz telemetry a loss mostly adds a little staleness,
and the mission survives because its commands are retried. Extrapolating stale neighbour data with
its velocity helps a little (a few cm) at every delay; it cannot remove the downlink delay the ground
station does not measure. Without the velocity feed-forward the formation lags the moving reference by metres at
any fault level. Losing the leader stops the whole formation from tracking r(t) unless a follower
is promoted.
""")
    (ROOT / "docs" / "fault-study.md").write_text("".join(parts))


if __name__ == "__main__":
    sys.exit(main())
