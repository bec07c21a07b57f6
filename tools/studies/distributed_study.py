"""Centralized vs distributed formation flight (issue 17): regenerate docs/distributed-study.md and its
figures under docs/study/distributed/.

    python -m tools.studies.distributed_study [--seeds 2] [--duration 120] [--jobs 2]   (~10 min on 2 cores)

Every run is a tools.batch.run_batch flight on the virtual clock (full MAVLink, simulated PX4
vehicles, seeded), flown once with the ground station running the law ("centralized") and once
with a formation companion on every vehicle hearing its neighbours over the mesh ("distributed"):
  paper:       the paper's four scenarios at their own length, both modes, against the goals
  gcs faults:  delay, loss and outage length on every ground-station link (links.default and the
               ground station's mesh radio, mesh.ground), both directions; the mesh between vehicles ideal
  mesh faults: the same faults on every vehicle-to-vehicle link (mesh.links.default), distributed
               only (the centralized mode has no such link), plus distance-dependent loss and a
               reduced comm_range_m
  gcs loss:    every ground-station link out for 30 s from t_formation = 60 s, both modes, against the
               same flight without the outage (and once with PX4's datalink-loss failsafe armed)
The formation error is measured from the TRUE vehicle states (the simulated fleet's positions, sampled
every 0.1 s of virtual time through run_batch's observe hook), not from the ground station's view,
which is stale or silent exactly when it matters here; the ground station's own number
(summary.json formation_rms_error_m) is kept beside it. Results are cached per run in
runs/distributed-study/ (same command: only missing runs fly); the document and figures are rewritten
from them.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import hashlib
import json
import multiprocessing
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "distributed-study.md"
FIGURES = ROOT / "docs" / "study" / "distributed"
CACHE = ROOT / "runs" / "distributed-study"
CACHE_FORMAT = 1  # bump when what fly() records changes: old cache entries are then ignored

MODES = ("centralized", "distributed")
PAPER_SCENARIOS = ("paper_4_circle", "paper_4_wide", "paper_4_bias_change", "paper_6_triangle")
GOAL_RMS_M = {4: 0.3, 6: 0.5}  # issue 17: the same thresholds as centralized
SWEEP_SCENARIO = "paper_4_circle"    # outages, distance loss and comm range (its geometry: 2.83 m spacing)
SWEEP_SCENARIOS = ("paper_4_circle", "paper_6_triangle")  # delay and loss, on the ground station's and the mesh's links
# The fault study's values (docs/fault-study.md), trimmed to what regenerates in minutes.
GCS_DELAYS_MS = (0, 50, 100, 150, 200, 300)
GCS_LOSSES = (0.0, 0.2, 0.4, 0.6)
OUTAGES_S = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
MESH_DELAYS_MS = (0, 50, 100, 200, 300)
MESH_LOSSES = (0.0, 0.2, 0.4, 0.6)
DISTANCE_LOSS_AT_RANGE = (0.0, 0.3, 0.6, 0.9)  # extra loss rising from 0 at 1 m to this at comm_range_m
COMM_RANGES_M = (4.0, 3.5, 3.0, 2.9, 2.5)  # 4.0: the default (d + the hysteresis margin); neighbours sit 2.83 m apart
MESH_RATES_HZ = (10.0, 20.0, 50.0)  # 10: the default broadcast rate; does hearing neighbours more often close the gap?
OUTAGE_AT_S = 60.0   # formation time at which the outages start
GCS_LOSS_S = 30.0
OUTAGE_WINDOW_S = 30.0  # outage sweeps: true RMS over this long from the outage's start (recovery included)
COM_OF_LOSS = "1 s (COM_OF_LOSS_T)"
SAMPLE_S = 0.1       # true-state sampling period (run_batch chunk_s), s of virtual time
# Real vehicles do not boot together and their crystals drift: every run is that messy (as the fault study).
VEHICLE_CLOCKS = {"clock_spread_s": 30.0, "clock_drift_ppm": 50.0}


# ------------------------------------------------------------------------------------ one flight
def _merge(base: dict, over: dict) -> dict:
    """base with over's keys on top, tables merged recursively (a TOML-shaped override)."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def scenario_data(task: dict) -> dict:
    """The raw TOML dict a task flies: the shipped scenario, the study's clocks, the task's overrides."""
    data = tomllib.loads((ROOT / "scenarios" / f"{task['scenario']}.toml").read_text())
    data = _merge(data, {"mission": dict(VEHICLE_CLOCKS), "architecture": {"mode": task["mode"]},
                         "seed": task["seed"]})
    if task.get("duration_s") is not None:
        data["duration_s"] = task["duration_s"]
    return _merge(data, task.get("overrides", {}))


def _mode_name(mode) -> str:
    from vehicle_sim.px4 import NAV_STATE_NAMES
    return NAV_STATE_NAMES.get(mode, str(mode))


class TrueStateSampler:
    """run_batch's observe hook: each vehicle's true planar error to r(t) + d_i0 and its autopilot's
    mode, every call during the formation phase (t_formation from the ground station's mission,
    which also fixes the time of r(t) and of the bias schedule, as the station's own metric does)."""

    def __init__(self, scenario) -> None:
        self.reference = scenario.reference()
        self.biases = scenario.bias_schedule()
        self.spawn_ne_m = scenario.spawns
        self.sysids = scenario.sysids
        self.t_formation_s: list[float] = []
        self.errors_m: list[np.ndarray] = []
        self.offboard: list[np.ndarray] = []
        self.mode_changes: dict[int, list] = {s: [] for s in self.sysids}  # sysid -> [(t_formation_s, mode)]
        self._last_mode: dict[int, Any] = {}

    def __call__(self, result) -> None:
        from vehicle_sim.px4 import OFFBOARD
        mission = result.station.mission
        start = mission.formation_start_s
        if start is None or mission.phase != "formation":
            return
        t_f = result.host.scheduler.time() - start
        p_ne = result.host.fleet.p_local_ned[:, :2] + self.spawn_ne_m  # the common frame: spawn offsets back on
        r_ne, _ = self.reference.at(t_f)
        d_ne, _ = self.biases.at(t_f)
        delta = p_ne - r_ne - d_ne
        self.t_formation_s.append(round(t_f, 4))
        self.errors_m.append(np.hypot(delta[:, 0], delta[:, 1]))
        modes = [ap.profile.mode for ap in result.host.autopilots]
        self.offboard.append(np.array([m == OFFBOARD for m in modes]))
        for sysid, mode in zip(self.sysids, modes):
            if self._last_mode.get(sysid) != mode:
                self._last_mode[sysid] = mode
                self.mode_changes[sysid].append([round(t_f, 2), _mode_name(mode)])

    def as_dict(self) -> dict:
        errors = np.array(self.errors_m) if self.errors_m else np.zeros((0, len(self.sysids)))
        off = np.array(self.offboard) if self.offboard else np.zeros((0, len(self.sysids)), bool)
        return {"t_formation_s": self.t_formation_s, "errors_m": np.round(errors, 4).tolist(),
                "offboard": off.astype(int).tolist(), "mode_changes": {str(k): v for k, v in self.mode_changes.items()}}


def fly(task: dict) -> dict:
    """Fly one task (in a worker process or here) and return its record: the ground station's summary
    numbers, the true-state series and the autopilots' modes and failsafe counters.
    Module-level and argument-only, so it pickles by reference under spawn."""
    from gcs.scenario import from_dict
    from tools.batch import run_batch

    t0 = time.perf_counter()
    scenario = from_dict(scenario_data(task), default_name=task["scenario"], base_dir=str(ROOT / "scenarios"))
    sampler = TrueStateSampler(scenario)
    result = run_batch(scenario, write=False, history=False, observe=sampler, chunk_s=SAMPLE_S)
    s = result.summary
    counters = {}
    for sysid, ap in zip(scenario.sysids, result.host.autopilots):
        fired = {k: v for k, v in ap.counters.items() if k.startswith("failsafe")}
        if fired:
            counters[str(sysid)] = fired
    return {"format": CACHE_FORMAT, "task": task,
            "summary": {"formation_rms_error_m": s.get("formation_rms_error_m"), "steady_window_s": s.get("steady_window_s"),
                        "convergence_time_s": s.get("convergence_time_s"), "ended": s.get("ended"),
                        "edge_breaks": s.get("edge_breaks"), "max_components": s.get("max_components"),
                        "failsafes": s.get("failsafes"), "abort_reason": s["mission"].get("abort_reason"),
                        "phase": s["mission"].get("phase"), "duration_s": s.get("duration_s"),
                        "formation_held_share": (s.get("formation") or {}).get("held_share"),
                        "vehicle_rms_error_m": [v.get("rms_error_m") for v in s.get("vehicles", [])],
                        "wall_time_s": s.get("wall_time_s")},
            "formation_start_s": result.station.mission.formation_start_s,
            "autopilot_failsafes": counters, "true": sampler.as_dict(),
            "task_wall_s": round(time.perf_counter() - t0, 2)}


FLIGHT_KEYS = ("scenario", "mode", "seed", "duration_s", "overrides")  # what a flight is; the rest is labels


def task_key(task: dict) -> str:
    """The flight's identity: two tasks that fly the same thing (a sweep's zero point and the baseline) share it."""
    flight = {k: task[k] for k in FLIGHT_KEYS}
    text = json.dumps({"format": CACHE_FORMAT, **flight}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fly_all(tasks: list[dict], jobs: int, cache: Path | None = CACHE, log=print) -> dict[str, dict]:
    """key -> record for every task: from the cache where there, else flown (jobs processes)."""
    records, todo = {}, {}
    for task in tasks:
        key = task_key(task)
        path = cache / f"{key}.json" if cache is not None else None
        if path is not None and path.exists():
            records[key] = json.loads(path.read_text())
        elif key not in todo:
            todo[key] = task
    if not todo:
        return records
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)

    def keep(key: str, record: dict) -> None:
        records[key] = record
        if cache is not None:
            (cache / f"{key}.json").write_text(json.dumps(record))
        t = record["task"]
        log(f"  {len(records)}/{len(tasks)} {t['label']} [{t['mode']}, seed {t['seed']}]: "
            f"{record['task_wall_s']:.1f} s", flush=True)

    if jobs <= 1:
        for key, task in todo.items():
            keep(key, fly(task))
    else:
        with cf.ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(fly, task): key for key, task in todo.items()}
            for fut in cf.as_completed(futures):
                keep(futures[fut], fut.result())
    return records


# ------------------------------------------------------------------------------------ the plan
def _gcs_links(fault: dict) -> dict:
    """`fault` on every ground-station link, both directions: its MAVLink links to the autopilots
    (links.default) and its mesh radio (mesh.ground; unused in centralized mode)."""
    return {"links": {"default": dict(fault)}, "mesh": {"ground": dict(fault)}} if fault else {}


def _task(group: str, x, mode: str, seed: int, overrides: dict, duration_s: float | None,
          scenario: str = SWEEP_SCENARIO, label: str | None = None) -> dict:
    return {"group": group, "x": x, "mode": mode, "seed": seed, "scenario": scenario, "duration_s": duration_s,
            "overrides": overrides, "label": label or f"{scenario} {group} {x}"}


def _outage(start_s: float, length_s: float) -> list:
    return [[round(start_s, 3), round(start_s + length_s, 3)]]


@dataclass
class Plan:
    duration_s: float
    seeds: int
    paper_duration_s: float | None = None
    """None: each paper scenario flies its own duration_s."""
    scenarios: tuple = PAPER_SCENARIOS
    first_seed: int = 1
    sweep_scenarios: tuple = SWEEP_SCENARIOS
    gcs_delays_ms: tuple = GCS_DELAYS_MS
    gcs_losses: tuple = GCS_LOSSES
    outages_s: tuple = OUTAGES_S
    mesh_delays_ms: tuple = MESH_DELAYS_MS
    mesh_losses: tuple = MESH_LOSSES
    distance_loss_at_range: tuple = DISTANCE_LOSS_AT_RANGE
    comm_ranges_m: tuple = COMM_RANGES_M
    mesh_rates_hz: tuple = MESH_RATES_HZ
    formation_start_s: dict = field(default_factory=dict)
    """mode -> run time of the formation start in the fault-free sweep flight (outage windows are in run time)."""

    def seeds_list(self, n: int | None = None) -> list[int]:
        return list(range(self.first_seed, self.first_seed + (n or self.seeds)))

    def first_tasks(self) -> list[dict]:
        """Everything whose fault windows do not depend on when the formation starts."""
        out = []
        # Fault-free flights and outages are deterministic (the seed only draws the fault models' randomness
        # and the vehicles' clocks, which do not change the error): one seed; the loss sweeps get them all.
        for scen in self.scenarios:
            for mode in MODES:
                for seed in self.seeds_list(1):
                    out.append(_task("paper", scen, mode, seed, {}, self.paper_duration_s, scen, f"paper {scen}"))
        d = self.duration_s
        for scen in self.sweep_scenarios:
            for mode in MODES:
                for seed in self.seeds_list(1):
                    out.append(_task("baseline", 0, mode, seed, {}, d, scen))
                for ms in self.gcs_delays_ms:
                    out.append(_task("gcs_delay", ms, mode, self.first_seed,
                                     _gcs_links({"delay_ms": ms} if ms else {}), d, scen))
                for p in self.gcs_losses:
                    for seed in self.seeds_list():
                        out.append(_task("gcs_loss", p, mode, seed, _gcs_links({"loss": p} if p else {}), d, scen))
            for ms in self.mesh_delays_ms:
                out.append(_task("mesh_delay", ms, "distributed", self.first_seed,
                                 {"mesh": {"links": {"default": {"delay_ms": ms}}}} if ms else {}, d, scen))
            for p in self.mesh_losses:
                for seed in self.seeds_list():
                    out.append(_task("mesh_loss", p, "distributed", seed,
                                     {"mesh": {"links": {"default": {"loss": p}}}} if p else {}, d, scen))
        for p in self.distance_loss_at_range:
            for seed in self.seeds_list():
                out.append(_task("distance_loss", p, "distributed", seed,
                                 {"mesh": {"distance_loss": {"from_m": 1.0, "at_range": p}}} if p else {}, d))
        for r in self.comm_ranges_m:
            out.append(_task("comm_range", r, "distributed", self.first_seed,
                             {"mesh": {"comm_range_m": r}} if r != COMM_RANGES_M[0] else {}, d))
        for hz in self.mesh_rates_hz:
            out.append(_task("mesh_rate", hz, "distributed", self.first_seed,
                             {"mesh": {"rate_hz": hz}} if hz != MESH_RATES_HZ[0] else {}, d))
        return out

    def outage_tasks(self) -> list[dict]:
        """The outages, placed in run time from the fault-free flights' formation start."""
        out, d = [], self.duration_s
        at = min(OUTAGE_AT_S, d / 2.0)
        gcs_loss_s = min(GCS_LOSS_S, d / 4.0)
        for mode in MODES:
            start = self.formation_start_s[mode] + at
            for length in self.outages_s:
                fault = {"outages": _outage(start, length)} if length else {}
                out.append({**_task("gcs_outage", length, mode, self.first_seed, _gcs_links(fault), d),
                            "outage_run_s": _outage(start, length)[0]})
            for seed in self.seeds_list(1):
                fault = {"outages": _outage(start, gcs_loss_s)}
                out.append({**_task("gcs_loss_30s", gcs_loss_s, mode, seed, _gcs_links(fault), d),
                            "outage_run_s": fault["outages"][0]})
            # PX4's datalink-loss failsafe armed (NAV_DLL_ACT 1 = hold after COM_DL_LOSS_T): it watches
            # for a GCS heartbeat, which a companion does not send.
            fault = {"outages": _outage(start, gcs_loss_s)}
            out.append({**_task("gcs_loss_30s_dll", gcs_loss_s, mode, self.first_seed,
                                {**_gcs_links(fault), "vehicle_params": {"NAV_DLL_ACT": 1}}, d),
                        "outage_run_s": fault["outages"][0]})
        start = self.formation_start_s["distributed"] + at
        for length in self.outages_s:
            fault = {"outages": _outage(start, length)} if length else {}
            out.append({**_task("mesh_outage", length, "distributed", self.first_seed,
                                {"mesh": {"links": {"default": fault}}} if fault else {}, d),
                        "outage_run_s": _outage(start, length)[0]})
        return out


def run_plan(plan: Plan, jobs: int, cache: Path | None = CACHE, log=print) -> list[dict]:
    """Fly the whole plan (outages after the fault-free flights that place them); the records, in plan order."""
    first = plan.first_tasks()
    got = fly_all(first, jobs, cache, log)
    for mode in MODES:
        base = next(t for t in first if t["group"] == "baseline" and t["mode"] == mode
                    and t["scenario"] == SWEEP_SCENARIO)
        start = got[task_key(base)]["formation_start_s"]
        if start is None:
            raise RuntimeError(f"the fault-free {mode} flight never reached the formation phase")
        plan.formation_start_s[mode] = start
    second = plan.outage_tasks()
    got.update(fly_all(second, jobs, cache, log))
    return [{**got[task_key(t)], "task": t} for t in first + second]


# ------------------------------------------------------------------------------------ measures
def _rms(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return round(float(np.sqrt(np.mean(finite * finite))), 4) if finite.size else None


def window_rms(record: dict, t0: float, t1: float) -> float | None:
    """True formation RMS error over t0 <= t_formation < t1 (all vehicles, all samples)."""
    t = np.asarray(record["true"]["t_formation_s"], float)
    e = np.asarray(record["true"]["errors_m"], float)
    return _rms(e[(t >= t0) & (t < t1)]) if len(t) else None


def true_steady_rms(record: dict) -> float | None:
    """True RMS over the ground station's steady window (the last steady_window_s of the formation)."""
    t = record["true"]["t_formation_s"]
    window = record["summary"]["steady_window_s"]
    if not t or window is None:
        return None
    return window_rms(record, t[-1] - window, t[-1] + 1.0)


def true_vehicle_rms(record: dict) -> list[float | None]:
    t = np.asarray(record["true"]["t_formation_s"], float)
    e = np.asarray(record["true"]["errors_m"], float)
    window = record["summary"]["steady_window_s"]
    if not len(t) or window is None:
        return []
    steady = e[t >= t[-1] - window]
    return [_rms(steady[:, k]) for k in range(steady.shape[1])]


def true_convergence_s(record: dict, band_m: float = 0.5) -> float | None:
    """The first formation time after which the true RMS error stays below band_m (None: never)."""
    t = np.asarray(record["true"]["t_formation_s"], float)
    e = np.asarray(record["true"]["errors_m"], float)
    if not len(t):
        return None
    rms = np.sqrt(np.nanmean(e * e, axis=1))
    above = np.flatnonzero(~(rms < band_m))
    if not len(above):
        return 0.0
    return None if above[-1] == len(t) - 1 else round(float(t[above[-1] + 1]), 2)


def left_offboard(record: dict) -> dict:
    """sysid -> the modes it flew during the formation phase besides OFFBOARD, with when it entered them."""
    out = {}
    for sysid, changes in record["true"]["mode_changes"].items():
        other = [c for c in changes if c[1] != "Offboard"]
        if other:
            out[sysid] = changes
    return out


def offboard_share(record: dict, t0: float | None = None, t1: float | None = None) -> float | None:
    t = np.asarray(record["true"]["t_formation_s"], float)
    off = np.asarray(record["true"]["offboard"], float)
    if not len(t):
        return None
    mask = np.ones(len(t), bool) if t0 is None else (t >= t0) & (t < t1)
    return round(float(off[mask].mean()), 4) if mask.any() else None


def summarize(records: list[dict]) -> dict:
    """The study's numbers, JSON-safe: per group, per mode, per x, the mean over seeds of each measure."""
    groups: dict = {}
    for rec in records:
        t = rec["task"]
        group = t["group"] if t["group"] == "paper" else f"{t['scenario']}:{t['group']}"
        entry = groups.setdefault(group, {}).setdefault(t["mode"], {}).setdefault(str(t["x"]), [])
        entry.append(rec)
    out: dict = {}
    for group, modes in groups.items():
        out[group] = {}
        for mode, xs in modes.items():
            out[group][mode] = {}
            for x, recs in xs.items():
                out[group][mode][x] = point(recs)
    return out


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(float(np.mean(values)), 4) if values else None


def point(recs: list[dict]) -> dict:
    """One grid point over its seeds."""
    task = recs[0]["task"]
    p = {"x": task["x"], "scenario": task["scenario"], "n_runs": len(recs), "seeds": [r["task"]["seed"] for r in recs],
         "true_rms_m": _mean(true_steady_rms(r) for r in recs),
         "true_rms_m_runs": [true_steady_rms(r) for r in recs],
         "gcs_rms_m": _mean(r["summary"]["formation_rms_error_m"] for r in recs),
         "true_convergence_s": _mean(true_convergence_s(r) for r in recs),
         "gcs_convergence_s": _mean(r["summary"]["convergence_time_s"] for r in recs),
         "ended": sorted({r["summary"]["ended"] for r in recs}),
         "phase": sorted({str(r["summary"]["phase"]) for r in recs}),
         "edge_breaks": _mean(r["summary"]["edge_breaks"] for r in recs),
         "offboard_share": _mean(offboard_share(r) for r in recs),
         "left_offboard": [left_offboard(r) for r in recs],
         "autopilot_failsafes": [r["autopilot_failsafes"] for r in recs],
         "gcs_failsafes": [r["summary"]["failsafes"] for r in recs],
         "wall_s": _mean(r["task_wall_s"] for r in recs)}
    if "outage_run_s" in task:  # the outage's effect, recovery included: OUTAGE_WINDOW_S from its start
        windows = [outage_window(r, r["task"]["outage_run_s"][0], 0.0, OUTAGE_WINDOW_S) for r in recs]
        p["true_rms_outage_window_m"] = _mean(window_rms(r, *w) for r, w in zip(recs, windows))
        p["offboard_share_outage_window"] = _mean(offboard_share(r, *w) for r, w in zip(recs, windows))
    vehicles = [true_vehicle_rms(r) for r in recs]
    if vehicles and all(vehicles):
        p["true_vehicle_rms_m"] = [round(float(np.mean(col)), 4) for col in zip(*vehicles)]
    return p


def outage_window(record: dict, start_run_s: float, length_s: float, after_s: float) -> tuple[float, float]:
    """The formation-time window [outage start, outage end + after_s) of a run-time outage."""
    t0 = start_run_s - record["formation_start_s"]
    return t0, t0 + length_s + after_s


def gcs_loss_analysis(records: list[dict], plan: Plan) -> dict:
    """The 30 s ground-station loss against the same flights without it, per mode: true RMS over the
    outage window, in the 30 s after it, modes left, failsafes."""
    out = {}
    for group in ("gcs_loss_30s", "gcs_loss_30s_dll"):
        out[group] = {}
        for mode in MODES:
            runs = [r for r in records if r["task"]["group"] == group and r["task"]["mode"] == mode]
            rows = []
            for r in runs:
                base = next(b for b in records if b["task"]["group"] == "baseline" and b["task"]["mode"] == mode
                            and b["task"]["seed"] == r["task"]["seed"] and b["task"]["scenario"] == SWEEP_SCENARIO)
                outage = r["task"]["outage_run_s"]
                length = outage[1] - outage[0]
                t0, t1 = outage_window(r, outage[0], length, 0.0)
                b0, b1 = outage_window(base, outage[0], length, 0.0)
                during, during_base = window_rms(r, t0, t1), window_rms(base, b0, b1)
                rows.append({"seed": r["task"]["seed"], "outage_run_s": outage, "window_t_formation_s": [round(t0, 2), round(t1, 2)],
                             "true_rms_during_m": during, "true_rms_during_without_m": during_base,
                             "change": round(during / during_base - 1.0, 4) if during and during_base else None,
                             "true_rms_after_m": window_rms(r, t1, t1 + length),
                             "true_rms_after_without_m": window_rms(base, b1, b1 + length),
                             "offboard_share_during": offboard_share(r, t0, t1),
                             "left_offboard": left_offboard(r), "autopilot_failsafes": r["autopilot_failsafes"],
                             "gcs_failsafes": r["summary"]["failsafes"], "ended": r["summary"]["ended"],
                             "phase": r["summary"]["phase"], "abort_reason": r["summary"]["abort_reason"],
                             "gcs_rms_m": r["summary"]["formation_rms_error_m"],
                             "gcs_rms_without_m": base["summary"]["formation_rms_error_m"]})
            out[group][mode] = rows
    return out


# ------------------------------------------------------------------------------------ figures
COLOURS = {"centralized": "tab:blue", "distributed": "tab:orange"}
SCENARIO_LABEL = {"paper_4_circle": "4 UAVs", "paper_6_triangle": "6 UAVs", "paper_4_wide": "4 UAVs wide",
                  "paper_4_bias_change": "4 UAVs bias change"}


def _figure(rows: int, cols: int, width: float = 5.0, height: float = 3.6):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def _series(results: dict, group: str, mode: str, key: str = "true_rms_m"):
    points = results.get(group, {}).get(mode, {})
    xs = sorted(points, key=float)
    return [float(x) for x in xs], [points[x][key] if points[x][key] is not None else np.nan for x in xs]


def _line_panel(ax, results: dict, groups: list[tuple[str, str, str]], xlabel: str, title: str, key: str,
                gcs_view: bool = True) -> None:
    """groups: (group, mode, label suffix); solid = true state, dashed = the ground station's view."""
    for group, mode, suffix in groups:
        xs, ys = _series(results, group, mode, key)
        if not xs:
            continue
        style = {"color": COLOURS[mode], "marker": "o", "ms": 4}
        if "6_triangle" in group:
            style.update(marker="s", ls="-.")
        ax.plot(xs, ys, label=f"{mode}{suffix}", **style)
        if gcs_view and key == "true_rms_m":
            xs, ys = _series(results, group, mode, "gcs_rms_m")
            ax.plot(xs, ys, color=COLOURS[mode], ls=":", lw=1, alpha=0.8, label=f"{mode}{suffix}, ground station's view")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("formation RMS error [m]")
    ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)


def write_figures(results: dict, gcs_loss: dict, records: list[dict], out: Path = FIGURES) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    # 1. the paper's scenarios
    fig, axes = _figure(1, 1, 7.0, 3.8)
    ax = axes[0, 0]
    paper = results.get("paper", {})
    scenarios = [s for s in PAPER_SCENARIOS if s in paper.get("centralized", {})]
    for k, mode in enumerate(MODES):
        values = [paper.get(mode, {}).get(s, {}).get("true_rms_m") or np.nan for s in scenarios]
        ax.bar(np.arange(len(scenarios)) + (k - 0.5) * 0.38, values, 0.36, color=COLOURS[mode], label=mode)
    for i, s in enumerate(scenarios):
        goal = GOAL_RMS_M[6 if "6" in s else 4]
        ax.hlines(goal, i - 0.45, i + 0.45, colors="tab:red", linestyles="--", label="goal" if i == 0 else None)
    ax.set_xticks(np.arange(len(scenarios)), [s.replace("paper_", "") for s in scenarios])
    ax.set_ylabel("steady-state formation RMS error [m]")
    ax.set_title("The paper's scenarios, true vehicle states (mean over seeds)", fontsize=10)
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "paper.png"))
    # 2. ground-station link faults
    fig, axes = _figure(1, 3)
    both = [(f"{s}:{g}", m, f" ({SCENARIO_LABEL[s]})") for s in SWEEP_SCENARIOS for m in MODES for g in ("gcs_delay",)]
    _line_panel(axes[0, 0], results, both, "one-way delay on every ground-station link [ms]", "ground-station link delay",
                "true_rms_m", gcs_view=False)
    both = [(f"{s}:gcs_loss", m, f" ({SCENARIO_LABEL[s]})") for s in SWEEP_SCENARIOS for m in MODES]
    _line_panel(axes[0, 1], results, both, "loss on every ground-station datagram", "ground-station link loss",
                "true_rms_m", gcs_view=False)
    _line_panel(axes[0, 2], results, [(f"{SWEEP_SCENARIO}:gcs_outage", m, "") for m in MODES],
                "outage of every ground-station link [s]",
                f"ground-station outage at t = {OUTAGE_AT_S:g} s: RMS over the {OUTAGE_WINDOW_S:g} s from it (4 UAVs)",
                "true_rms_outage_window_m")
    paths.append(_save(fig, out / "gcs_faults.png"))
    # 2b. what the ground station believes: its own steady RMS against the true one (delay)
    fig, axes = _figure(1, 2)
    for ax, scen in zip(axes[0], SWEEP_SCENARIOS):
        _line_panel(ax, results, [(f"{scen}:gcs_delay", m, "") for m in MODES],
                    "one-way delay on every ground-station link [ms]",
                    f"{SCENARIO_LABEL[scen]}: true (solid) vs the ground station's view (dotted)", "true_rms_m")
    paths.append(_save(fig, out / "gcs_delay_view.png"))
    # 3. mesh faults (distributed only), the centralized ideal flight as the reference
    fig, axes = _figure(2, 3)
    panels = [("mesh_delay", "one-way delay on every vehicle-to-vehicle link [ms]", "mesh delay", SWEEP_SCENARIOS, "true_rms_m"),
              ("mesh_loss", "loss on every vehicle-to-vehicle datagram", "mesh loss", SWEEP_SCENARIOS, "true_rms_m"),
              ("mesh_outage", "outage of every vehicle-to-vehicle link [s]",
               f"mesh outage at t = {OUTAGE_AT_S:g} s: RMS over the {OUTAGE_WINDOW_S:g} s from it", (SWEEP_SCENARIO,),
               "true_rms_outage_window_m"),
              ("distance_loss", "extra loss at comm_range_m (0 up to 1 m)", "distance-dependent loss", (SWEEP_SCENARIO,),
               "true_rms_m"),
              ("comm_range", "comm_range_m [m] (neighbours 2.83 m apart)", "radio range", (SWEEP_SCENARIO,), "true_rms_m")]
    for ax, (group, xlabel, title, scens, key) in zip(axes.ravel(), panels):
        _line_panel(ax, results, [(f"{s}:{group}", "distributed", f" ({SCENARIO_LABEL[s]})") for s in scens],
                    xlabel, title, key, gcs_view=False)
        for s in scens:
            base = results.get(f"{s}:baseline", {}).get("centralized", {}).get("0", {}).get("true_rms_m")
            if base:
                ax.axhline(base, color=COLOURS["centralized"], ls="--", lw=1,
                           label=f"centralized, ideal links ({SCENARIO_LABEL[s]})")
        ax.legend(fontsize=7)
    if group == "comm_range":
        axes[1, 1].invert_xaxis()
    axes[1, 2].axis("off")
    paths.append(_save(fig, out / "mesh_faults.png"))
    # 4. the ground station lost for 30 s: true RMS over time and vehicles in OFFBOARD
    fig, axes = _figure(2, 1, 10.0, 3.4)
    shown = [("baseline", "centralized", "centralized, no outage", ":"), ("gcs_loss_30s", "centralized", "centralized, ground station lost", "-"),
             ("baseline", "distributed", "distributed, no outage", ":"), ("gcs_loss_30s", "distributed", "distributed, ground station lost", "-"),
             ("gcs_loss_30s_dll", "distributed", "distributed, ground station lost, NAV_DLL_ACT = 1", "--")]
    window = None
    for group, mode, label, ls in shown:
        rec = next((r for r in records if r["task"]["group"] == group and r["task"]["mode"] == mode
                    and r["task"]["scenario"] == SWEEP_SCENARIO and r["task"]["seed"] == records[0]["task"]["seed"]), None)
        if rec is None:
            continue
        t = np.asarray(rec["true"]["t_formation_s"], float)
        e = np.asarray(rec["true"]["errors_m"], float)
        axes[0, 0].plot(t, np.sqrt(np.nanmean(e * e, axis=1)), color=COLOURS[mode], ls=ls, lw=1.2, label=label)
        axes[1, 0].plot(t, np.asarray(rec["true"]["offboard"]).sum(axis=1), color=COLOURS[mode], ls=ls, lw=1.2, label=label)
        if "outage_run_s" in rec["task"] and window is None:
            a, b = rec["task"]["outage_run_s"]
            window = (a - rec["formation_start_s"], b - rec["formation_start_s"])
    for ax in axes[:, 0]:
        if window is not None:
            ax.axvspan(*window, color="grey", alpha=0.2, label="every ground-station link out")
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("formation time [s]")
    axes[0, 0].set_yscale("log")
    axes[0, 0].set_ylabel("true formation RMS error [m]")
    axes[0, 0].set_title("Ground station lost for 30 s (4 UAVs): true vehicle states", fontsize=10)
    axes[0, 0].legend(fontsize=7, ncol=2)
    axes[1, 0].set_ylabel("vehicles in OFFBOARD")
    axes[1, 0].legend(fontsize=7, ncol=2)
    paths.append(_save(fig, out / "gcs_loss.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path


# ------------------------------------------------------------------------------------ the document
def _m(value, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}f} m"


def _ended(p: dict) -> str:
    """A point's outcome, if not a plain completed flight."""
    bad = [e for e in p["ended"] if e != "completed"] + [ph for ph in p["phase"] if ph != "done"]
    return f" ({', '.join(bad)})" if bad else ""


def _left(p: dict) -> str:
    """How many runs of a point had a vehicle leave OFFBOARD during the formation, and into what."""
    modes = sorted({c[1] for run in p["left_offboard"] for changes in run.values() for c in changes if c[1] != "Offboard"})
    n = sum(1 for run in p["left_offboard"] if run)
    return f"{n}/{p['n_runs']} runs: {', '.join(modes)}" if n else "never"


def sweep_table(results: dict, groups: list[tuple[str, str]], x_label: str, key: str = "true_rms_m",
                fmt=lambda x: x) -> str:
    """groups: (column title, group/mode) ; one row per x value, true RMS (ground station's view)."""
    cols = [(title, *gm.split("/")) for title, gm in groups]
    xs = sorted({x for _, g, m in cols for x in results.get(g, {}).get(m, {})}, key=float)
    lines = [f"| {x_label} | " + " | ".join(t for t, _, _ in cols) + " |", "| --- " * (len(cols) + 1) + "|"]
    for x in xs:
        cells = []
        for _, g, m in cols:
            p = results.get(g, {}).get(m, {}).get(x)
            if p is None:
                cells.append("")
                continue
            cell = _m(p[key])
            if key == "true_rms_m" and p["gcs_rms_m"] is not None:
                cell += f" ({p['gcs_rms_m']:.2f})"
            if any(p["left_offboard"]):
                cell += " ⚠"
            cells.append(cell + _ended(p))
        lines.append(f"| {fmt(x)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table(results: dict) -> str:
    paper = results["paper"]
    lines = ["| scenario | mode | true RMS (ground station's) | per vehicle, true | convergence (< 0.5 m), true | goal | met |",
             "| --- " * 7 + "|"]
    for scen in PAPER_SCENARIOS:
        for mode in MODES:
            p = paper.get(mode, {}).get(scen)
            if p is None:
                continue
            goal = GOAL_RMS_M[6 if "6" in scen else 4]
            per = ", ".join(f"{v:.2f}" for v in p.get("true_vehicle_rms_m", []))
            conv = "—" if p["true_convergence_s"] is None else f"{p['true_convergence_s']:.1f} s"
            met = "yes" if p["true_rms_m"] is not None and p["true_rms_m"] <= goal else "**no**"
            lines.append(f"| {scen} | {mode} | {_m(p['true_rms_m'])} ({p['gcs_rms_m']:.3f} m) | {per} | {conv} | "
                         f"<= {goal} m | {met}{_ended(p)} |")
    return "\n".join(lines)


def gcs_loss_table(gcs_loss: dict) -> str:
    lines = ["| flight | seed | true RMS during the outage | same window, no outage | change | true RMS, 30 s after | "
             "vehicles in OFFBOARD during it | modes flown (t_formation) | ground station's RMS (without) |",
             "| --- " * 9 + "|"]
    for group, title in (("gcs_loss_30s", ""), ("gcs_loss_30s_dll", ", NAV_DLL_ACT = 1")):
        for mode in MODES:
            for r in gcs_loss.get(group, {}).get(mode, []):
                change = "—" if r["change"] is None else f"{r['change']:+.1%}"
                modes = "; ".join(f"{s}: " + " → ".join(f"{m} {t:g} s" for t, m in changes)
                                  for s, changes in r["left_offboard"].items()) or "OFFBOARD throughout"
                if len(r["left_offboard"]) > 1 and len({json.dumps(c) for c in r["left_offboard"].values()}) == 1:
                    first = next(iter(r["left_offboard"].values()))
                    modes = "every vehicle: " + " → ".join(f"{m} {t:g} s" for t, m in first)
                share = "—" if r["offboard_share_during"] is None else f"{r['offboard_share_during']:.0%}"
                lines.append(f"| {mode}{title} | {r['seed']} | {_m(r['true_rms_during_m'])} | {_m(r['true_rms_during_without_m'])} | "
                             f"{change} | {_m(r['true_rms_after_m'])} ({_m(r['true_rms_after_without_m'])} without) | "
                             f"{share} | {modes} | {_m(r['gcs_rms_m'])} ({_m(r['gcs_rms_without_m'])}) |")
    return "\n".join(lines)


def _wall(records: list[dict], scenario: str, group: str = "baseline") -> dict:
    out = {}
    for mode in MODES:
        walls = [r["task_wall_s"] for r in records if r["task"]["group"] == group and r["task"]["mode"] == mode
                 and r["task"]["scenario"] == scenario]
        out[mode] = round(float(np.mean(walls)), 1) if walls else None
    return out


def write_document(results: dict, gcs_loss: dict, records: list[dict], args, wall_s: float, flown: int,
                   path: Path = DOC) -> None:
    rel = FIGURES.relative_to(DOC.parent)
    cmd = f"python -m tools.studies.distributed_study --seeds {args.seeds} --duration {args.duration:g} --jobs {args.jobs}"
    walls = _wall(records, SWEEP_SCENARIO)
    n_flights = len({task_key(r["task"]) for r in records})
    unique = {task_key(r["task"]): r["task_wall_s"] for r in records}
    flights_s = sum(unique.values())
    parts = [f"""# Centralized vs distributed formation flight

Generated by `{cmd}`: {n_flights} distinct flights, {flights_s / 60:.1f} min of worker time in all, so about
{flights_s / 60 / max(args.jobs, 1):.0f} min of wall time from an empty cache with {args.jobs} jobs on this 2-core machine
(shared with other work while it ran). The call that wrote this file flew {flown} of them and read the rest from the cache
`runs/distributed-study/` ({wall_s / 60:.1f} min); delete it to fly everything again. Numbers: `docs/study/distributed/results.json`; figures beside it.

## Setup

- Every flight is a `tools.batch.run_batch` run on the virtual clock: simulated PX4 quadrotors, full
  MAVLink between every component, the in-memory network applying the fault models, seeded. Every
  vehicle keeps its own clock, booted up to 30 s apart and drifting up to 50 ppm (as in
  docs/fault-study.md). Law: the scenario's (`preset = "default"`: hysteresis and velocity feed-forward).
- **centralized**: the ground station computes eq. 3-4 for every vehicle from the telemetry it hears
  and streams SET_POSITION_TARGET_LOCAL_NED to each autopilot (20 Hz).
- **distributed**: each vehicle's formation companion (compid 191) runs the same law on what it hears
  over the inter-vehicle mesh (GLOBAL_POSITION_INT at 10 Hz, `comm_range_m` 4 m = d + the hysteresis
  margin by default for the 4-UAV circle) and streams setpoints to its own autopilot over an ideal local
  link; the ground station uploads the formation over its mesh radio, starts it and supervises.
- **Formation error from the true states.** The simulated fleet's positions (its local positions plus
  the spawn offsets, in the common frame) are sampled every {SAMPLE_S:g} s of virtual time through
  run_batch's `observe` hook and compared with r(t) + d_i0 at the ground station's formation time. The
  "true RMS" is over the same steady-state window as the ground station's summary (the last 60 s of a
  {args.duration:g} s formation). The ground station's own `formation_rms_error_m` is shown in
  parentheses: it is computed from the positions *it* holds, which a delayed or lost link makes stale,
  so under ground-station faults it reports an error the vehicles do not have (or hides one).
- **Ground-station faults** are applied to every link of the ground station, both directions: its
  MAVLink links to the autopilots (`links.default`) and, in distributed mode, its mesh radio
  (`[mesh.ground]`). The mesh between vehicles is ideal. **Mesh faults** are on every vehicle-to-vehicle
  link (`[mesh.links.default]`), distributed only: the centralized mode has no such link.
- Outages start at t_formation = {OUTAGE_AT_S:g} s (run time placed from the fault-free flight's formation
  start); their effect is the true RMS over the {OUTAGE_WINDOW_S:g} s from the outage's start (recovery included).
- Seeds: {args.seeds} for the loss sweeps (mean shown); one for everything else, which is deterministic
  (fault-free flights, delays, outages: the seed only draws the fault models' randomness and the
  vehicles' clocks, which do not change the error; two seeds of a fault-free flight agree to the millimetre). ⚠ marks a point where some vehicle left OFFBOARD during the formation.
- Wall time of one {args.duration:g} s 4-UAV flight (fault-free, mean over seeds, two flights in parallel):
  centralized {walls['centralized']} s, distributed {walls['distributed']} s.

## 1. The paper's four scenarios

Each at its own length (180 s of formation); goals of issue 17: 4 UAVs <= 0.3 m,
6 UAVs <= 0.5 m RMS.

{paper_table(results)}

![paper](study/distributed/paper.png)

## 2. Faults on the ground station's links, both modes

True RMS (the ground station's view in parentheses), steady-state window.

### Delay

{sweep_table(results, [(f"{SCENARIO_LABEL[s]} {m}", f"{s}:gcs_delay/{m}") for s in SWEEP_SCENARIOS for m in MODES], "one-way delay, ms")}

### Loss

{sweep_table(results, [(f"{SCENARIO_LABEL[s]} {m}", f"{s}:gcs_loss/{m}") for s in SWEEP_SCENARIOS for m in MODES], "loss")}

### Outage (4 UAVs)

True RMS over the {OUTAGE_WINDOW_S:g} s from the outage's start, and where vehicles went:

{outage_table(results, f"{SWEEP_SCENARIO}:gcs_outage", MODES)}

![gcs faults]({rel}/gcs_faults.png)

What the ground station believes under delay, against the truth:

![gcs view]({rel}/gcs_delay_view.png)

## 3. Faults between the vehicles (distributed only)

The centralized mode cannot express these: its only links are the ground station's.

### Mesh delay and loss

{sweep_table(results, [(f"{SCENARIO_LABEL[s]} {g.split('_')[1]}", f"{s}:{g}/distributed") for s in SWEEP_SCENARIOS for g in ("mesh_delay",)], "one-way delay, ms")}

{sweep_table(results, [(f"{SCENARIO_LABEL[s]} loss", f"{s}:mesh_loss/distributed") for s in SWEEP_SCENARIOS], "loss")}

### Mesh outage (4 UAVs)

{outage_table(results, f"{SWEEP_SCENARIO}:mesh_outage", ("distributed",))}

### Distance-dependent loss and radio range (4 UAVs)

`[mesh] distance_loss = {{from_m = 1, at_range = p}}`: extra loss 0 up to 1 m apart, rising linearly to p at
comm_range_m (4 m). Neighbours fly 2.83 m apart (the diagonal pair 4 m).

{sweep_table(results, [("4 UAVs distributed", f"{SWEEP_SCENARIO}:distance_loss/distributed")], "at_range")}

`[mesh] comm_range_m` (the law's sensing range d stays 3 m):

{sweep_table(results, [("4 UAVs distributed", f"{SWEEP_SCENARIO}:comm_range/distributed")], "comm_range_m")}

`[mesh] rate_hz` (each companion's GLOBAL_POSITION_INT broadcast rate; 10 Hz by default):

{sweep_table(results, [("4 UAVs distributed", f"{SWEEP_SCENARIO}:mesh_rate/distributed")], "rate_hz")}

![mesh faults]({rel}/mesh_faults.png)

## 4. The ground station lost for 30 s

Every ground-station link out (links.default and mesh.ground, both directions) for 30 s from
t_formation = {OUTAGE_AT_S:g} s, 4 UAVs: the vehicles hear nothing from the ground station. True RMS over the
outage window against the same window of the same seed without the outage. The last row arms PX4's
datalink-loss failsafe (`NAV_DLL_ACT = 1`, hold after `COM_DL_LOSS_T` = 10 s without a GCS heartbeat);
the study's vehicles otherwise keep PX4's default `NAV_DLL_ACT = 0`.

{gcs_loss_table(gcs_loss)}

![gcs loss]({rel}/gcs_loss.png)

"""]
    parts.append(findings(results, gcs_loss, records))
    parts.append(f"""
## Regenerate

    {cmd}

(`--jobs` worker processes, spawn; the cache in runs/distributed-study/ makes a re-run only fly what is
missing; `--no-cache` flies everything.) The core is `tools.studies.distributed_study.run_plan(Plan(...))`;
tests/tools/test_distributed_study.py runs it on a tiny case.
""")
    path.write_text("".join(parts))


def outage_table(results: dict, group: str, modes) -> str:
    lines = ["| outage, s | " + " | ".join(f"{m}: true RMS | {m}: left OFFBOARD" for m in modes) + " |",
             "| --- " * (2 * len(modes) + 1) + "|"]
    xs = sorted({x for m in modes for x in results.get(group, {}).get(m, {})}, key=float)
    for x in xs:
        cells = []
        for m in modes:
            p = results.get(group, {}).get(m, {}).get(x)
            cells += ["", ""] if p is None else [_m(p["true_rms_outage_window_m"]) + _ended(p), _left(p)]
        lines.append(f"| {float(x):g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ the command
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=120.0, help="formation phase of the sweeps, s")
    ap.add_argument("--paper-duration", type=float, default=None,
                    help="formation phase of the paper's scenarios, s (default: each scenario's own)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--no-cache", action="store_true", help="fly everything again (and do not keep the results)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    plan = Plan(args.duration, args.seeds, args.paper_duration)
    cache = None if args.no_cache else CACHE
    before = len(list(cache.glob("*.json"))) if cache is not None and cache.exists() else 0
    records = run_plan(plan, args.jobs, cache)
    after = len(list(cache.glob("*.json"))) if cache is not None else len({task_key(r["task"]) for r in records})
    results = summarize(records)
    gcs_loss = gcs_loss_analysis(records, plan)
    FIGURES.mkdir(parents=True, exist_ok=True)
    (FIGURES / "results.json").write_text(json.dumps({"plan": {"duration_s": args.duration, "seeds": args.seeds,
                                                               "formation_start_s": plan.formation_start_s},
                                                      "points": results, "gcs_loss": gcs_loss}, indent=1) + "\n")
    write_figures(results, gcs_loss, records)
    write_document(results, gcs_loss, records, args, time.perf_counter() - t0, after - before)
    print(f"wrote {DOC.relative_to(ROOT)} and {FIGURES.relative_to(ROOT)}/ in {time.perf_counter() - t0:.0f} s")
    return 0



def _get(results: dict, group: str, mode: str, x, key: str = "true_rms_m"):
    p = results.get(group, {}).get(mode, {}).get(str(x))
    return None if p is None else p.get(key)


def _pct(a, b) -> str:
    return "—" if a is None or b is None or b == 0 else f"{a / b - 1.0:+.0%}"


def findings(results: dict, gcs_loss: dict, records: list[dict]) -> str:
    """What the numbers show, in words: every figure quoted is read from `results` / `gcs_loss`."""
    s4, s6 = SWEEP_SCENARIOS
    paper = results["paper"]
    worse = {s: _pct(paper["distributed"][s]["true_rms_m"], paper["centralized"][s]["true_rms_m"])
             for s in PAPER_SCENARIOS if s in paper.get("distributed", {})}
    met = all(paper[m][s]["true_rms_m"] <= GOAL_RMS_M[6 if "6" in s else 4] for m in MODES for s in paper.get(m, {}))
    d_max = max(GCS_DELAYS_MS)
    g = lambda scen, group, mode, x, key="true_rms_m": _get(results, f"{scen}:{group}", mode, x, key)  # noqa: E731
    central_lost = next((ms for ms in GCS_DELAYS_MS if (g(s4, "gcs_delay", "centralized", ms) or 0) > 1.0), None)
    loss_max = max(GCS_LOSSES)
    mesh_lost = next((ms for ms in MESH_DELAYS_MS if (g(s4, "mesh_delay", "distributed", ms) or 0) > 1.0), None)
    rows = {m: gcs_loss.get("gcs_loss_30s", {}).get(m, []) for m in MODES}
    dist_changes = [r["change"] for r in rows["distributed"] if r["change"] is not None]
    dist_ok = bool(dist_changes) and all(abs(c) <= 0.10 for c in dist_changes) and \
        all(not r["left_offboard"] for r in rows["distributed"])
    central_modes = sorted({c[1] for r in rows["centralized"] for ch in r["left_offboard"].values() for c in ch})
    dll = gcs_loss.get("gcs_loss_30s_dll", {}).get("distributed", [])
    dll_modes = sorted({c[1] for r in dll for ch in r["left_offboard"].values() for c in ch if c[1] != "Offboard"})
    walls = _wall(records, s4)
    ratio = walls["distributed"] / walls["centralized"] if walls["centralized"] and walls["distributed"] else None
    ranges = {r: g(s4, "comm_range", "distributed", r) for r in COMM_RANGES_M}
    rng_txt = ", ".join(f"{r:g} m: {_m(v, 2)}" for r, v in ranges.items())
    return f"""## What it shows

- **The paper's scenarios: both modes meet the goals{'' if met else ' — NOT everywhere (table 1)'}.**
  Distributed is slightly worse in every scenario ({", ".join(f"{k.replace('paper_', '')} {v}" for k, v in worse.items())}).
  Why: a companion hears its neighbours over the mesh at 10 Hz (the ground station hears 50 Hz
  telemetry) and moves that data forward by its age, so its neighbours are a little older on average
  than the ground station's copy. The mesh-rate table confirms it: at 50 Hz the distributed 4-UAV
  error is {_m(g(s4, "mesh_rate", "distributed", 50.0))} (centralized {_m(g(s4, "baseline", "centralized", 0))}),
  at 20 Hz {_m(g(s4, "mesh_rate", "distributed", 20.0))}. It is centimetres, well inside the goals; the
  distributed 6-UAV formation also takes longer to converge ({paper["distributed"][s6]["true_convergence_s"]} s
  against {paper["centralized"][s6]["true_convergence_s"]} s). The fault-free flights are deterministic: the
  seed changes only the fault models' draws (and the vehicles' clocks, which do not change the error).
- **Ground-station link delay is the centralized mode's weakness and does not touch the distributed
  formation.** Centralized: {_m(g(s4, "gcs_delay", "centralized", 50), 2)} at 50 ms one way and
  {_m(g(s4, "gcs_delay", "centralized", 100), 2)} at 100 ms (4 UAVs), lost (> 1 m) from
  {central_lost} ms, as docs/fault-study.md found for the default law. Distributed: {_m(g(s4, "gcs_delay", "distributed", 0))}
  at 0 ms and {_m(g(s4, "gcs_delay", "distributed", d_max))} at {d_max} ms (4 UAVs),
  {_m(g(s6, "gcs_delay", "distributed", 0))} and {_m(g(s6, "gcs_delay", "distributed", d_max))} (6 UAVs): the
  ground station's links carry no part of the control loop. What grows is the ground station's own
  number ({_m(g(s4, "gcs_delay", "distributed", d_max, "gcs_rms_m"), 2)} at {d_max} ms): it compares stale
  positions with the current r(t). Anyone reading only summary.json would think the formation degraded.
- **Ground-station link loss** degrades the centralized formation gradually
  ({_m(g(s4, "gcs_loss", "centralized", loss_max), 2)} at {loss_max:.0%} loss, 4 UAVs;
  {_m(g(s6, "gcs_loss", "centralized", loss_max), 2)}, 6 UAVs) and leaves the distributed one where it was
  ({_m(g(s4, "gcs_loss", "distributed", loss_max), 2)}; {_m(g(s6, "gcs_loss", "distributed", loss_max), 2)}).
  In distributed mode it slows the start: the formation upload and the start command cross the faulty
  links and are retried (true convergence {g(s4, "gcs_loss", "distributed", 0.0, "true_convergence_s")} s without loss,
  {g(s4, "gcs_loss", "distributed", loss_max, "true_convergence_s")} s at {loss_max:.0%}, 4 UAVs).
- **The same faults between the vehicles hurt the distributed formation the way ground-station faults
  hurt the centralized one; for delay at about half the size.** Mesh delay: {_m(g(s4, "mesh_delay", "distributed", 50), 2)} at 50 ms,
  {_m(g(s4, "mesh_delay", "distributed", 100), 2)} at 100 ms (4 UAVs; centralized with that delay on its
  links: {_m(g(s4, "gcs_delay", "centralized", 50), 2)} and {_m(g(s4, "gcs_delay", "centralized", 100), 2)}), lost
  from {mesh_lost if mesh_lost is not None else 'beyond'} ms. Only the neighbours' data is late (a
  companion's own position and its setpoint path to its autopilot are local), which is why it is about
  half the centralized error at the same delay. Distributed mode moves the weak link; it does not
  remove it. Mesh loss is mostly benign ({_m(g(s4, "mesh_loss", "distributed", max(MESH_LOSSES)), 2)} at
  {max(MESH_LOSSES):.0%}, 4 UAVs), as ground-station loss is centrally: a lost broadcast leaves the
  neighbour's last position, extrapolated, in place. Not for 6 UAVs at {max(MESH_LOSSES):.0%}: the seeds gave
  {" and ".join(_m(v, 2) for v in results[f"{s6}:mesh_loss"]["distributed"][str(max(MESH_LOSSES))]["true_rms_m_runs"])}
  ({results[f"{s6}:mesh_loss"]["distributed"][str(max(MESH_LOSSES))]["edge_breaks"]:g} edge breaks on average): at
  10 Hz, 60 % loss leaves gaps of several broadcasts, and the 6-UAV graph (chains of neighbours 8.49 m apart with
  little slack) can tear where the centralized ground station, with 50 Hz telemetry on a link of its own per
  vehicle, held at the same loss ({_m(g(s6, "gcs_loss", "centralized", loss_max), 2)}).
  A mesh outage of every vehicle-to-vehicle link (all at once) costs {_m(g(s4, "mesh_outage", "distributed", 2.0, "true_rms_outage_window_m"), 2)}
  (2 s), {_m(g(s4, "mesh_outage", "distributed", 5.0, "true_rms_outage_window_m"), 2)} (5 s) and
  {_m(g(s4, "mesh_outage", "distributed", 10.0, "true_rms_outage_window_m"), 2)} (10 s) over the 30 s from its start
  (centralized under the same ground-station outage: {_m(g(s4, "gcs_outage", "centralized", 2.0, "true_rms_outage_window_m"), 2)},
  {_m(g(s4, "gcs_outage", "centralized", 5.0, "true_rms_outage_window_m"), 2)}, {_m(g(s4, "gcs_outage", "centralized", 10.0, "true_rms_outage_window_m"), 2)}),
  but no vehicle leaves OFFBOARD: the companions keep streaming setpoints from their stale neighbour data.
- **Range is physical now.** comm_range_m: {rng_txt}. The neighbours sit 2.83 m apart: any range above that
  keeps the edges the law needs (the hysteresis margin up to 4 m is not needed in steady flight); at 2.5 m the
  vehicles cannot hear their neighbours and the formation is lost. Distance-dependent loss acts like
  loss on the longer links: {_m(g(s4, "distance_loss", "distributed", max(DISTANCE_LOSS_AT_RANGE)), 2)} with
  {max(DISTANCE_LOSS_AT_RANGE):.0%} at range.
- **Ground station lost for 30 s.** Distributed: {"the formation RMS is unchanged within 10 % (" + ", ".join(f"{c:+.1%}" for c in dist_changes) + ") and no vehicle left OFFBOARD: the goal holds" if dist_ok else "the goal (unchanged within 10 %, never leaving OFFBOARD) is NOT met: see the table"}.
  Centralized: every vehicle falls out of OFFBOARD {COM_OF_LOSS} after its setpoint stream stops
  (PX4's offboard-loss failsafe, COM_OBL_RC_ACT = 0: {", ".join(m for m in central_modes if m != "Offboard")}, a
  position hold), hovers where it was while the reference moves on, and goes back to OFFBOARD when the
  setpoints return; the true RMS during the outage is {", ".join(_m(r["true_rms_during_m"], 2) for r in rows["centralized"])}.
  **But with PX4's datalink-loss failsafe armed (NAV_DLL_ACT = 1) the distributed vehicles fail safe too**
  ({", ".join(dll_modes) or "none"} after COM_DL_LOSS_T = 10 s): PX4 watches for a *GCS* heartbeat
  (MAV_TYPE_GCS), and the companion's is MAV_TYPE_ONBOARD_CONTROLLER. A distributed fleet that must
  outlive its ground station needs NAV_DLL_ACT = 0 (PX4's default, used everywhere else here) or a
  companion that speaks for the link; the study flags it rather than hiding it.
- **Cost.** A fault-free {s4} flight took {walls['centralized']} s centralized and {walls['distributed']} s distributed
  ({f"{ratio:.1f}x" if ratio else "—"}) of wall time in this study (history off, two flights in parallel, the
  machine shared with other work; not profiled here): every companion and the mesh relay decode and route
  every mesh frame, and there are n of each. Issue 17's goal of "within 2x" is {"met" if ratio is not None and ratio <= 2.0 else "**not met**"} in this measurement.
"""


if __name__ == "__main__":
    sys.exit(main())
