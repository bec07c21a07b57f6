"""Parameter sweeps: one scenario flown on the virtual clock for every combination of swept values and
seeds, in parallel worker processes (or on a Dask cluster), resumable, with tables and plots.

    formation sweep SCENARIO --param links.default.loss=0,0.1,0.3,0.5 \\
                             --param links.default.delay_ms=0,100,200,400 --seeds 3 --out DIR

Parameters
    --param PATH=V1,V2,...   PATH is a dotted path into the scenario's TOML shape: `duration_s`,
                             `law.feedforward`, `links.default.delay_ms`, `links.vehicle.2.loss`,
                             `vehicles.1.bias_ne_m` (a list is indexed by number, from 0). Values are
                             read as bool (true/false), int, float, else string; quote a value to keep
                             it a string ("1"); [..] or {..} is JSON (a list or a table). Commas inside
                             brackets or quotes do not split. Several --param form the full grid
                             (itertools.product, in the order given). Missing tables on the path are
                             created (links.vehicle.3 need not exist in the file).
    --seeds K                every grid point runs with seed = S .. S+K-1, S the scenario's seed (or --seed).
    --duration S             formation phase length for every run (cannot also be swept).

Every variant is built from the scenario file's raw TOML dict and re-validated with
`gcs.scenario.from_dict` before anything runs: a bad value is an error naming the --param and the field
(`--param links.default.loss=1.5: links.default.loss: must be a number in [0, 1], got 1.5`).

Output directory (default runs/sweep-<scenario>-<hash of the sweep>, so the same command resumes)
    sweep.json          what was swept (written first)
    runs/<key>.json     one per run, written by the parent process as the run finishes: the swept
                        parameters, seed, the run's full summary.json (gcs/runlog.py) and a few extra
                        metrics. key = the first 16 hex digits of sha256 over the variant's complete
                        raw scenario dict (canonical JSON, integral floats written as ints, seed
                        included), so a result is reused by any sweep that asks for the same flight,
                        and an edited scenario file gives new keys. A re-run skips runs whose file exists.
    runs/<key>/         the run's batch directory (metrics.csv, flight.tlog, ...) only with --keep-runs
    results.csv/.json   one row per run (ROW_COLUMNS), in grid order; results.json also holds the
                        aggregate and the sweep description
    aggregate.csv       one row per grid point over the seeds: n_runs, n_lost, lost_share, and
                        mean/std/min/max of each AGG_METRICS column (std is the sample standard
                        deviation, ddof = 1, empty for one run; statistics skip runs without a value,
                        e.g. convergence_time_s of a run that never converged)
    plots/*.png         tools/sweep_plots.py (heat maps for two swept parameters, lines for one)

formation_lost (per run) is true when any of these holds, first match is `lost_reason`:
    1. the mission did not end in phase "done" (aborted, e.g. take-off failed under heavy loss);
    2. there is no steady-state formation RMS error (no formation phase was flown);
    3. the neighbour graph had more than one connected component at the last formation cycle
       (`final_components` > 1: the formation split and did not rejoin);
    4. the steady-state formation RMS error is above --lost-rms (default 1.0 m).
It is derived when the tables are written, from the stored summary, so changing --lost-rms needs no re-run.

Executors: "local" (default; concurrent.futures.ProcessPoolExecutor with the spawn start method, one
process per core unless --workers), "serial" (in this process, one after another: debugging, profiling),
"dask://HOST:PORT" (a dask.distributed scheduler; needs `pip install "dask[distributed]"`, and the
workers must be able to import this project; --keep-runs then writes on the workers' file systems).
The API also takes any concurrent.futures.Executor.

Exit status of `formation sweep`: 0 when every run has a result (aborted missions are results: they
count as formation lost), 1 when some run raised an error (re-run to retry it), 2 on bad input,
130 when interrupted (finished runs are kept; re-run to resume).
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import csv
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import socket
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from gcs.rundir import make_run_dir
from gcs.scenario import ScenarioError, from_dict, locate

KEY_FORMAT = 1
RECORD_FORMAT = 1
DEFAULT_LOST_RMS_M = 1.0

METRIC_COLUMNS = ["formation_rms_error_m", "max_vehicle_rms_error_m", "steady_max_error_m", "convergence_time_s",
                  "min_separation_m", "edge_breaks", "edge_additions", "max_components", "final_components",
                  "mission_phase", "abort_reason", "formation_lost", "lost_reason", "flown_s", "link_loss_ratio",
                  "link_mean_latency_ms", "wall_time_s"]
"""Per-run columns after the swept parameters and the seed (then `key`). max_vehicle_rms_error_m is the
largest per-vehicle steady-state RMS error; steady_max_error_m the largest instantaneous per-vehicle error
in the steady-state window; flown_s the formation phase flown; link_* over both directions and all vehicles;
edge_breaks/edge_additions are empty (None) for a run that flew no formation phase."""

AGG_METRICS = ["formation_rms_error_m", "max_vehicle_rms_error_m", "steady_max_error_m", "convergence_time_s",
               "min_separation_m", "edge_breaks", "max_components", "final_components", "link_loss_ratio",
               "wall_time_s"]

LOST_DEFINITION = ("formation_lost = mission phase != 'done' (aborted) OR no steady-state formation RMS error "
                   "OR more than one connected component at the last formation cycle OR steady-state formation "
                   "RMS error > {lost_rms_m:g} m")


class SweepError(ScenarioError):
    """Bad sweep input (a --param, the grid, the executor); the message names what is wrong.
    A ScenarioError, so `formation` reports it and exits 2."""


# ------------------------------------------------------------------------------------ parsing
_PATH_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+$")


def parse_value(text: str) -> Any:
    """One --param value: true/false -> bool, int, float, [..]/{..} -> JSON, "quoted" -> str, else str."""
    t = text.strip()
    if not t:
        raise SweepError("empty value")
    if t[0] in "[{":
        try:
            return json.loads(t)
        except json.JSONDecodeError as exc:
            raise SweepError(f"{t!r}: not valid JSON ({exc.msg})") from None
    if len(t) >= 2 and t[0] in "\"'" and t[-1] == t[0]:
        return t[1:-1]
    low = t.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        value = float(t)
    except ValueError:
        return t
    if math.isnan(value):
        raise SweepError(f"{t!r}: NaN is not a value")
    return value


def split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes."""
    out, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return out


def normalise_path(path: str) -> str:
    """`vehicles[1].bias_ne_m` -> `vehicles.1.bias_ne_m`; checks the segments."""
    p = re.sub(r"\[(\d+)\]", r".\1", path.strip())
    segments = p.split(".")
    if not p or not all(_PATH_SEGMENT.match(s) for s in segments):
        raise SweepError(f"{path!r}: expected a dotted path into the scenario, e.g. links.default.loss")
    return p


@dataclass(frozen=True)
class Param:
    path: str
    values: tuple

    @property
    def spec(self) -> str:
        return f"{self.path}=" + ",".join(_show(v) for v in self.values)


def parse_param(text: str) -> Param:
    """`PATH=V1,V2,...` -> Param (values typed by `parse_value`). Errors name the --param."""
    if "=" not in text:
        raise SweepError(f"--param {text}: expected PATH=V1,V2,... (e.g. links.default.loss=0,0.1)")
    path, _, rest = text.partition("=")
    try:
        path = normalise_path(path)
        values = tuple(parse_value(v) for v in split_values(rest))
    except SweepError as exc:
        raise SweepError(f"--param {text}: {exc}") from None
    seen = []
    for v in values:
        if any(_canonical(v) == _canonical(s) for s in seen):
            raise SweepError(f"--param {text}: value {_show(v)} is given twice")
        seen.append(v)
    return Param(path, values)


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def set_path(data: dict, path: str, value: Any) -> None:
    """Set `path` (dotted; numbers index lists) in the raw scenario dict, creating missing tables."""
    segments = path.split(".")
    node: Any = data
    for depth, seg in enumerate(segments):
        here = ".".join(segments[:depth + 1])
        last = depth == len(segments) - 1
        if isinstance(node, list):
            if not seg.isdigit():
                raise SweepError(f"{here}: {'.'.join(segments[:depth])} is a list, index it by number (0..{len(node) - 1})")
            idx = int(seg)
            if idx >= len(node):
                raise SweepError(f"{here}: index out of range ({'.'.join(segments[:depth])} has {len(node)} entries)")
            if last:
                node[idx] = copy.deepcopy(value)
            else:
                node = node[idx]
        elif isinstance(node, dict):
            if last:
                node[seg] = copy.deepcopy(value)
            else:
                node = node.setdefault(seg, {})
        else:
            parent = ".".join(segments[:depth])
            raise SweepError(f"{here}: {parent} is a value ({node!r}), not a table")


# ------------------------------------------------------------------------------------ variants
def _canonical(value: Any) -> Any:
    """JSON-ready, with integral floats as ints, so 60 and 60.0 hash alike."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return int(value) if value.is_integer() else value
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if hasattr(value, "isoformat"):  # TOML dates and times
        return value.isoformat()
    if hasattr(value, "item"):  # numpy scalars
        return _canonical(value.item())
    raise SweepError(f"cannot hash a {type(value).__name__} value ({value!r})")


def variant_key(data: Mapping) -> str:
    """Stable key of one flight: sha256 of the canonical JSON of its full raw scenario (seed included)."""
    blob = json.dumps({"key_format": KEY_FORMAT, "scenario": _canonical(data)}, sort_keys=True,
                      separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Variant:
    params: dict          # swept path -> value, in --param order
    seed: int
    data: dict            # the complete raw scenario dict of this run
    key: str

    @property
    def label(self) -> str:
        return " ".join(f"{p}={_show(v)}" for p, v in self.params.items()) + f" seed={self.seed}"


@dataclass
class Sweep:
    """A validated grid: the base scenario, the swept parameters, the seeds, one Variant per run."""
    name: str
    base_data: dict
    params: list[Param]
    seeds: list[int]
    variants: list[Variant]
    base_dir: str | None = None
    scenario_file: str | None = None
    duration_s: float | None = None
    default_name: str = "scenario"   # the scenario's name when its file sets none (the file's stem)

    @classmethod
    def from_file(cls, path: str | Path, params: Sequence[str | Param] = (), seeds: int = 1, *,
                  duration_s: float | None = None, base_seed: int | None = None) -> "Sweep":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise SweepError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
        except tomllib.TOMLDecodeError as exc:
            raise SweepError(f"{path}: not valid TOML ({exc})") from None
        sweep = cls.from_dict(data, params, seeds, duration_s=duration_s, base_seed=base_seed, name=path.stem,
                              base_dir=str(path.resolve().parent))
        sweep.scenario_file = str(path)
        return sweep

    @classmethod
    def from_dict(cls, data: Mapping, params: Sequence[str | Param] = (), seeds: int = 1, *,
                  duration_s: float | None = None, base_seed: int | None = None, name: str = "scenario",
                  base_dir: str | None = None) -> "Sweep":
        params = [p if isinstance(p, Param) else parse_param(p) for p in params]
        base = copy.deepcopy(dict(data))
        paths = [p.path for p in params]
        for p in params:
            if paths.count(p.path) > 1:
                raise SweepError(f"--param {p.path}: swept twice (give all its values in one --param)")
            if p.path == "seed":
                raise SweepError("--param seed: sweep seeds with --seeds K (seed .. seed+K-1) and --seed S")
            if not p.values:
                raise SweepError(f"--param {p.path}: no values")
        if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
            raise SweepError(f"--seeds: expected a whole number >= 1, got {seeds!r}")
        if duration_s is not None:
            if "duration_s" in paths:
                raise SweepError("--duration: duration_s is also swept with --param; give one or the other")
            if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)) or not duration_s > 0:
                raise SweepError(f"--duration: must be > 0, got {duration_s!r}")
            base["duration_s"] = duration_s
        if base_seed is not None:
            base["seed"] = base_seed
        resolved_name = _validate(base, name, base_dir, f"scenario {name}").name
        start = base.get("seed", 1)
        if isinstance(start, bool) or not isinstance(start, int):
            raise SweepError(f"seed: expected an integer, got {start!r}")
        seed_list = [start + k for k in range(seeds)]
        # each value alone on the base, so that an error names exactly one --param
        for p in params:
            for value in p.values:
                one = copy.deepcopy(base)
                where = f"--param {p.path}={_show(value)}"
                try:
                    set_path(one, p.path, value)
                except SweepError as exc:
                    raise SweepError(f"{where}: {exc}") from None
                _validate(one, name, base_dir, where)
        variants, keys = [], set()
        for combo in itertools.product(*(p.values for p in params)):
            point = copy.deepcopy(base)
            for p, value in zip(params, combo):
                set_path(point, p.path, value)
            if len(params) > 1:
                _validate(point, name, base_dir, "--param " + " ".join(f"{p.path}={_show(v)}"
                                                                        for p, v in zip(params, combo)))
            for seed in seed_list:
                run = copy.deepcopy(point)
                run["seed"] = seed
                key = variant_key(run)
                if key in keys:
                    raise SweepError("two grid points give the same scenario (a value equal to another "
                                     f"after normalising, e.g. 1 and 1.0): {dict(zip(paths, combo))}")
                keys.add(key)
                variants.append(Variant(dict(zip(paths, combo)), seed, run, key))
        return cls(name=resolved_name, base_data=base, params=params, seeds=seed_list, variants=variants,
                   base_dir=base_dir, duration_s=duration_s, default_name=name)

    @property
    def param_paths(self) -> list[str]:
        return [p.path for p in self.params]

    @property
    def grid_points(self) -> int:
        return math.prod(len(p.values) for p in self.params)

    def default_out(self, base: str | Path = "runs") -> Path:
        digest = hashlib.sha256(",".join(v.key for v in self.variants).encode()).hexdigest()[:8]
        return Path(base) / f"sweep-{self.name}-{digest}"

    def describe(self) -> str:
        shape = " x ".join(str(len(p.values)) for p in self.params) or "1"
        what = f"{len(self.params)} parameter{'s' if len(self.params) != 1 else ''} ({shape} = {self.grid_points} " \
               f"grid point{'s' if self.grid_points != 1 else ''})"
        return (f"{what} x {len(self.seeds)} seed{'s' if len(self.seeds) != 1 else ''} = {len(self.variants)} "
                f"run{'s' if len(self.variants) != 1 else ''}")

    def manifest(self) -> dict:
        return {"format": RECORD_FORMAT, "scenario": self.name, "scenario_file": self.scenario_file,
                "params": [{"path": p.path, "values": list(p.values)} for p in self.params],
                "seeds": self.seeds, "duration_s": self.duration_s, "n_runs": len(self.variants),
                "keys": [v.key for v in self.variants], "base_scenario": _canonical(self.base_data)}


def _validate(data: dict, name: str, base_dir: str | None, where: str):
    try:
        return from_dict(data, default_name=name, base_dir=base_dir)
    except ScenarioError as exc:
        raise SweepError(f"{where}: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise SweepError(f"{where}: {exc}") from None


# ------------------------------------------------------------------------------------ one run
def run_task(task: dict) -> dict:
    """Fly one variant (in a worker process, a Dask worker, or here); returns its record.
    Module-level and argument-only, so it pickles by reference under spawn and Dask."""
    from tools.batch import run_batch

    t0, cpu0 = time.perf_counter(), time.process_time()
    scenario = from_dict(task["scenario"], default_name=task["name"], base_dir=task.get("base_dir"))
    keep = task.get("keep_dir")
    result = run_batch(scenario, keep, write=bool(keep))
    record = {"format": RECORD_FORMAT, "key": task["key"], "params": task["params"], "seed": task["seed"],
              "summary": result.summary, "extra": _extra_metrics(result), "scenario": task["scenario"],
              "host": socket.gethostname(), "pid": os.getpid(), "task_wall_s": round(time.perf_counter() - t0, 4),
              "task_cpu_s": round(time.process_time() - cpu0, 4),
              "finished_unix_s": round(time.time(), 3)}
    return json.loads(json.dumps(record, default=_json_default))


def _task_function() -> Callable[[dict], dict]:
    """`run_task` of the importable module (not of __main__ when run as `python -m tools.sweep`), so
    that it pickles by reference for any worker."""
    import importlib
    return importlib.import_module("tools.sweep").run_task


def _extra_metrics(result) -> dict:
    """What summary.json does not hold: components at the last formation cycle, steady-window max error."""
    out: dict[str, Any] = {"final_components": None, "steady_max_error_m": None}
    rec = getattr(result.station, "recorder", None)
    if rec is None:
        return out
    comps = getattr(rec, "components", None)
    if comps:
        out["final_components"] = int(comps[-1])
    try:
        import numpy as np
        t = np.asarray(rec.t_formation, float)
        errors = np.asarray(rec.errors, float)
        window = float(result.summary.get("steady_window_s") or 0.0)
        if len(t) and errors.ndim == 2:
            steady = errors[t >= t[-1] - window]
            finite = steady[np.isfinite(steady)]
            if finite.size:
                out["steady_max_error_m"] = round(float(finite.max()), 4)
    except (AttributeError, ValueError, TypeError):
        pass
    return out


def _json_default(value):
    if hasattr(value, "item"):
        return value.item()
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ------------------------------------------------------------------------------------ tables
def formation_lost(summary: Mapping, final_components: int | None, lost_rms_m: float = DEFAULT_LOST_RMS_M
                   ) -> tuple[bool, str]:
    """(lost, reason): see the module docstring for the definition."""
    mission = summary.get("mission") or {}
    phase = mission.get("phase")
    if phase != "done":
        reason = mission.get("abort_reason")
        return True, f"mission {phase}" + (f": {reason}" if reason else "")
    rms = summary.get("formation_rms_error_m")
    if rms is None:
        return True, "no formation phase"
    if final_components is not None and final_components > 1:
        return True, f"{final_components} components at the end"
    if rms > lost_rms_m:
        return True, f"formation RMS {rms:g} m > {lost_rms_m:g} m"
    return False, ""


def row_of(record: Mapping, params: Sequence[str], lost_rms_m: float = DEFAULT_LOST_RMS_M) -> dict:
    """One results row from a stored run record."""
    s = record["summary"]
    extra = record.get("extra") or {}
    per_vehicle = [v.get("rms_error_m") for v in s.get("vehicles", []) if v.get("rms_error_m") is not None]
    links = s.get("links") or {}
    sent = sum((links.get(d) or {}).get("sent", 0) for d in ("uplink", "downlink"))
    lost_pkts = sum((links.get(d) or {}).get("lost", 0) for d in ("uplink", "downlink"))
    recv = [(links.get(d) or {}).get("received", 0) for d in ("uplink", "downlink")]
    lat = [(links.get(d) or {}).get("mean_latency_ms", 0.0) for d in ("uplink", "downlink")]
    latency = sum(r * m for r, m in zip(recv, lat)) / sum(recv) if sum(recv) else None
    lost, reason = formation_lost(s, extra.get("final_components"), lost_rms_m)
    mission = s.get("mission") or {}
    flew = s.get("max_components") is not None   # some formation cycle was recorded
    row = {p: record["params"].get(p) for p in params}
    row.update({
        "seed": record["seed"],
        "formation_rms_error_m": s.get("formation_rms_error_m"),
        "max_vehicle_rms_error_m": max(per_vehicle) if per_vehicle else None,
        "steady_max_error_m": extra.get("steady_max_error_m"),
        "convergence_time_s": s.get("convergence_time_s"),
        "min_separation_m": s.get("min_separation_m"),
        "edge_breaks": s.get("edge_breaks") if flew else None,     # no formation phase: no graph
        "edge_additions": s.get("edge_additions") if flew else None,
        "max_components": s.get("max_components"),
        "final_components": extra.get("final_components"),
        "mission_phase": mission.get("phase"),
        "abort_reason": mission.get("abort_reason"),
        "formation_lost": lost,
        "lost_reason": reason,
        "flown_s": s.get("duration_s"),
        "link_loss_ratio": round(lost_pkts / sent, 4) if sent else None,
        "link_mean_latency_ms": round(latency, 3) if latency is not None else None,
        "wall_time_s": s.get("wall_time_s"),
        "key": record["key"],
    })
    return row


def _stats(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "std": None, "min": None, "max": None}
    n = len(values)
    mean = math.fsum(values) / n
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return {"mean": round(mean, 6), "std": round(std, 6) if std is not None else None,
            "min": min(values), "max": max(values)}


def aggregate(rows: Sequence[Mapping], params: Sequence[str]) -> list[dict]:
    """One row per grid point (in first-seen order): n_runs, n_lost, lost_share and per AGG_METRICS
    column mean/std/min/max over the runs that have a value (std: sample, ddof = 1)."""
    groups: dict[str, list[Mapping]] = {}
    for row in rows:
        gk = json.dumps([_canonical(row[p]) for p in params])
        groups.setdefault(gk, []).append(row)
    out = []
    for members in groups.values():
        agg = {p: members[0][p] for p in params}
        n_lost = sum(bool(r["formation_lost"]) for r in members)
        agg.update({"n_runs": len(members), "seeds": [r["seed"] for r in members], "n_lost": n_lost,
                    "lost_share": round(n_lost / len(members), 6)})
        for m in AGG_METRICS:
            values = [float(r[m]) for r in members if r.get(m) is not None]
            for stat, value in _stats(values).items():
                agg[f"{m}_{stat}"] = value
        out.append(agg)
    return out


def aggregate_columns(params: Sequence[str]) -> list[str]:
    return [*params, "n_runs", "n_lost", "lost_share", *(f"{m}_{s}" for m in AGG_METRICS
                                                          for s in ("mean", "std", "min", "max"))]


def row_columns(params: Sequence[str]) -> list[str]:
    return [*params, "seed", *METRIC_COLUMNS, "key"]


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return value


def _write_csv(path: Path, columns: list[str], rows: Iterable[Mapping]) -> None:
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
    tmp.replace(path)


def _write_json(path: Path, data: Any) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=_json_default) + "\n")
    tmp.replace(path)


def load_record(path: Path, key: str | None = None) -> dict | None:
    """A stored run record, or None if missing, unreadable or not the expected key (it is then re-run)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(rec, dict) or "summary" not in rec or (key is not None and rec.get("key") != key):
        return None
    return rec


# ------------------------------------------------------------------------------------ executors
class InlineExecutor(cf.Executor):
    """Runs each task when it is submitted, in this process ("serial")."""

    def submit(self, fn, /, *args, **kwargs):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - a KeyboardInterrupt must stop the sweep
            if isinstance(exc, KeyboardInterrupt):
                raise
            future.set_exception(exc)
        return future


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass
class _ExecutorHandle:
    executor: cf.Executor
    description: str
    close: Callable[[bool], None]   # close(cancel)
    window: int = 1_000_000         # tasks in flight at once
    parallel: int = 1               # tasks that run at the same time (for the ETA)


def check_executor(spec: str | cf.Executor | None) -> None:
    """Reject a malformed executor spec (and a Dask one without Dask) before anything is written."""
    if spec is None or isinstance(spec, cf.Executor) or spec in ("local", "serial"):
        return
    if isinstance(spec, str) and spec.startswith("dask://"):
        if not re.match(r"^[^:/\s]+:\d+$", spec[len("dask://"):]):
            raise SweepError(f"--executor {spec}: expected dask://HOST:PORT")
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise SweepError(f"--executor {spec}: needs Dask's distributed scheduler, which is not installed "
                             "(pip install \"dask[distributed]\")") from None
        return
    raise SweepError(f"--executor {spec!r}: expected local, serial or dask://HOST:PORT")


def open_executor(spec: str | cf.Executor, workers: int | None, n_tasks: int) -> _ExecutorHandle:
    """"local" | "serial" | "dask://HOST:PORT" | an Executor (not closed here)."""
    check_executor(spec)
    if isinstance(spec, cf.Executor):
        return _ExecutorHandle(spec, type(spec).__name__, lambda cancel: None,
                               window=1 if isinstance(spec, InlineExecutor) else 1_000_000)
    if spec == "serial":
        return _ExecutorHandle(InlineExecutor(), "this process (serial)", lambda cancel: None, window=1)
    if spec in ("local", None):
        n = max(1, min(workers or default_workers(), n_tasks))
        pool = cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"))

        def close(cancel: bool) -> None:
            pool.shutdown(wait=not cancel, cancel_futures=cancel)
        return _ExecutorHandle(pool, f"{n} local worker process{'es' if n != 1 else ''}", close, window=2 * n,
                               parallel=n)
    if isinstance(spec, str) and spec.startswith("dask://"):
        address = spec[len("dask://"):]
        if not re.match(r"^[^:/\s]+:\d+$", address):
            raise SweepError(f"--executor {spec}: expected dask://HOST:PORT")
        try:
            from dask.distributed import Client
        except ImportError:
            raise SweepError(f"--executor {spec}: needs Dask's distributed scheduler, which is not installed "
                             "(pip install \"dask[distributed]\")") from None
        try:
            client = Client(f"tcp://{address}", timeout="10s", set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise SweepError(f"--executor {spec}: cannot reach the Dask scheduler at tcp://{address} ({exc})") from None
        n = len(client.scheduler_info().get("workers", {}))
        ex = client.get_executor(pure=False)

        def close(cancel: bool) -> None:
            try:
                ex.shutdown(wait=not cancel)
            finally:
                client.close()
        return _ExecutorHandle(ex, f"Dask scheduler tcp://{address} ({n} worker{'s' if n != 1 else ''})", close,
                               parallel=max(1, n))
    raise SweepError(f"--executor {spec!r}: expected local, serial or dask://HOST:PORT")


# ------------------------------------------------------------------------------------ the sweep
@dataclass
class SweepResult:
    out: Path
    rows: list[dict]
    aggregate: list[dict]
    executed: int             # runs flown by this call
    skipped: int              # runs whose result was already there
    failed: list[dict]        # {key, params, seed, error}
    wall_time_s: float
    executor: str = ""
    complete: bool = True
    params: list[str] = field(default_factory=list)

    @property
    def runs_per_s(self) -> float | None:
        return self.executed / self.wall_time_s if self.executed and self.wall_time_s > 0 else None


ProgressFn = Callable[[dict], None]
"""Called with an event dict: {"event": "start", "total", "todo", "done", "executor", "parallel"} once, then
{"event": "run", "variant", "record" or "error", "completed", "todo", "elapsed_s"} per finished run."""


def run_sweep(sweep: Sweep, out: str | Path | None = None, *, executor: str | cf.Executor = "local",
              workers: int | None = None, keep_runs: bool = False, lost_rms_m: float = DEFAULT_LOST_RMS_M,
              progress: ProgressFn | None = None) -> SweepResult:
    """Run every variant of `sweep` that has no result in OUT/runs yet; write the tables; return them."""
    t0 = time.perf_counter()
    check_executor(executor)
    out = make_run_dir(out if out is not None else sweep.default_out(), sweep.name)
    runs_dir = out / "runs"
    runs_dir.mkdir(exist_ok=True)
    _write_json(out / "sweep.json", sweep.manifest())
    records: dict[str, dict] = {}
    todo: list[Variant] = []
    for v in sweep.variants:
        rec = load_record(runs_dir / f"{v.key}.json", v.key)
        if rec is not None:
            records[v.key] = rec
        else:
            todo.append(v)
    skipped = len(records)
    failed: list[dict] = []
    handle = open_executor(executor, workers, len(todo)) if todo else None
    if progress:
        progress({"event": "start", "total": len(sweep.variants), "done": skipped, "todo": len(todo),
                  "executor": handle.description if handle else "", "parallel": handle.parallel if handle else 1})
    executed = 0
    complete = False

    def _collect(fut: cf.Future, v: Variant, n: int) -> None:
        nonlocal executed
        event = {"event": "run", "variant": v, "completed": n, "todo": len(todo), "elapsed_s": time.perf_counter() - t0}
        try:
            rec = fut.result()
        except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
            cause = exc.__cause__
            detail = f"{type(exc).__name__}: {exc}" + (f"\n{cause}" if cause is not None else "")
            failed.append({"key": v.key, "params": v.params, "seed": v.seed, "error": detail})
            event["error"] = detail
        else:
            _write_json(runs_dir / f"{v.key}.json", rec)   # as it finishes: what resuming relies on
            records[v.key] = rec
            executed += 1
            event["record"] = rec
        if progress:
            progress(event)

    try:
        if handle is not None:
            pending: dict[cf.Future, Variant] = {}
            queue = iter(todo)

            fn = _task_function()

            def fill() -> None:   # at most handle.window tasks in flight (1: serial, run as submitted)
                while len(pending) < handle.window and (v := next(queue, None)) is not None:
                    task = {"key": v.key, "params": v.params, "seed": v.seed, "scenario": v.data,
                            "name": sweep.default_name, "base_dir": sweep.base_dir,
                            "keep_dir": str((runs_dir / v.key).resolve()) if keep_runs else None}
                    try:
                        pending[handle.executor.submit(fn, task)] = v
                    except RuntimeError as exc:   # e.g. BrokenProcessPool: a worker died
                        for u in [v, *queue]:
                            failed.append({"key": u.key, "params": u.params, "seed": u.seed,
                                           "error": f"not run: the executor failed ({type(exc).__name__}: {exc})"})
                        return
            fill()
            n = 0
            while pending:
                finished, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in finished:
                    n += 1
                    v = pending.pop(fut)
                    _collect(fut, v, n)
                fill()
        complete = True
    finally:
        if handle is not None:
            handle.close(not complete)
        rows = [row_of(records[v.key], sweep.param_paths, lost_rms_m) for v in sweep.variants if v.key in records]
        agg = aggregate(rows, sweep.param_paths)
        write_tables(out, sweep, rows, agg, failed, lost_rms_m, complete=complete and not failed)
    return SweepResult(out=out, rows=rows, aggregate=agg, executed=executed, skipped=skipped, failed=failed,
                       wall_time_s=time.perf_counter() - t0, executor=handle.description if handle else "",
                       complete=not failed, params=sweep.param_paths)


def write_tables(out: Path, sweep: Sweep, rows: list[dict], agg: list[dict], failed: list[dict],
                 lost_rms_m: float, complete: bool) -> None:
    params = sweep.param_paths
    _write_csv(out / "results.csv", row_columns(params), rows)
    _write_csv(out / "aggregate.csv", aggregate_columns(params), agg)
    _write_json(out / "results.json", {
        "sweep": {k: v for k, v in sweep.manifest().items() if k not in ("keys",)},
        "params": params, "param_values": {p.path: list(p.values) for p in sweep.params},
        "lost_rms_m": lost_rms_m, "lost_definition": LOST_DEFINITION.format(lost_rms_m=lost_rms_m),
        "complete": complete, "n_runs": len(sweep.variants), "n_results": len(rows),
        "row_columns": row_columns(params), "rows": rows, "aggregate": agg, "failed": failed})


# ------------------------------------------------------------------------------------ reporting
def format_table(agg: Sequence[Mapping], params: Sequence[str], metric: str = "formation_rms_error_m_mean",
                 digits: int = 3) -> str:
    """Plain-text table of one aggregate column: a matrix for two parameters (rows = the first),
    a list otherwise. A cell shows [lost/runs] when some runs lost the formation; '-' has no value."""
    def cell(a: Mapping) -> str:
        v = a.get(metric)
        text = "-" if v is None else f"{v:.{digits}f}"
        return text + (f" [{a['n_lost']}/{a['n_runs']} lost]" if a.get("n_lost") else "")

    if len(params) == 2:
        ys = list(dict.fromkeys(json.dumps(_canonical(a[params[0]])) for a in agg))
        xs = list(dict.fromkeys(json.dumps(_canonical(a[params[1]])) for a in agg))
        by = {(json.dumps(_canonical(a[params[0]])), json.dumps(_canonical(a[params[1]]))): a for a in agg}
        head = [f"{params[0]} \\ {params[1]}"] + [_show(json.loads(x)) for x in xs]
        body = [[_show(json.loads(y))] + [cell(by[(y, x)]) if (y, x) in by else "" for x in xs] for y in ys]
    else:
        head = [*params, metric, "n"]
        body = [[_show(a[p]) for p in params] + [cell(a), str(a["n_runs"])] for a in agg]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in [head, *body]]
    return "\n".join([lines[0], "  ".join("-" * w for w in widths), *lines[1:]])


class ConsoleProgress:
    """rich.progress on a terminal, else one plain line per finished run (with ETA)."""

    def __init__(self, stream=None, prefix: str = "formation", rich_bar: bool | None = None,
                 lost_rms_m: float = DEFAULT_LOST_RMS_M) -> None:
        self.stream = stream or sys.stdout
        self.lost_rms_m = lost_rms_m
        self.prefix = prefix
        self.rich = self.stream.isatty() if rich_bar is None else rich_bar
        self._bar = self._task = None
        self.lost = 0
        self.parallel = 1

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()

    def _line(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text, highlight=False, markup=False)
        else:
            print(f"{self.prefix}: {text}", file=self.stream, flush=True)

    def __call__(self, event: dict) -> None:
        if event["event"] == "start":
            self.parallel = event.get("parallel", 1)
            self._line(f"{event['done']} done already, {event['todo']} to run"
                       + (f" on {event['executor']}" if event["todo"] else ""))
            if self.rich and event["todo"]:
                from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                           TimeRemainingColumn)
                self._bar = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[lost]} lost"), TimeElapsedColumn(),
                                     TextColumn("ETA"), TimeRemainingColumn())
                self._bar.start()
                self._task = self._bar.add_task("sweep", total=event["todo"], lost=0)
            return
        v: Variant = event["variant"]
        n, todo, elapsed = event["completed"], event["todo"], event["elapsed_s"]
        if "error" in event:
            text = f"FAILED {event['error'].splitlines()[0]}"
        else:
            s = event["record"]["summary"]
            lost, reason = formation_lost(s, (event["record"].get("extra") or {}).get("final_components"),
                                          self.lost_rms_m)
            self.lost += lost
            rms = s.get("formation_rms_error_m")
            text = (f"rms {rms:.3f} m" if rms is not None else "rms -") + f", {s['mission']['phase']}" \
                + (f" (lost: {reason})" if lost else "") + f", {s.get('wall_time_s', 0):.1f} s"
        if self._bar is not None:
            self._bar.update(self._task, completed=n, lost=self.lost)
            self._line(f"{v.label}: {text}")
        else:
            # the first few runs finish together when several run at once: no rate from them yet
            eta = _hms(elapsed / n * (todo - n)) if n >= min(self.parallel, todo) else "-:--"
            self._line(f"[{n}/{todo}] {100 * n / todo:3.0f}%  elapsed {_hms(elapsed)}  ETA {eta}  "
                       f"{v.label}: {text}")


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ------------------------------------------------------------------------------------ command line
def add_arguments(p: argparse.ArgumentParser, default_scenario: str | None = None) -> None:
    """The `formation sweep` options (tools/formation_cli.py adds the subparser)."""
    p.add_argument("scenario", nargs="?", default=default_scenario,
                   help="scenario file" + (" (default: the paper's 4-UAV circle)" if default_scenario else ""))
    p.add_argument("--param", action="append", default=[], metavar="PATH=V1,V2,...",
                   help="a swept scenario field by dotted path (links.default.loss=0,0.1; law.feedforward=none,"
                        "neighbors; links.vehicle.2.loss=0.1,0.2; duration_s=60,120); repeat for a full grid")
    p.add_argument("--seeds", type=int, default=1, metavar="K", help="seeds per grid point: S .. S+K-1 (default 1)")
    p.add_argument("--seed", type=int, metavar="S", help="first seed (default: the scenario's)")
    p.add_argument("--out", metavar="DIR", help="sweep directory (default runs/sweep-<scenario>-<hash>: the same "
                                                "command resumes); re-running skips finished runs")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core)")
    p.add_argument("--executor", default="local", metavar="local|serial|dask://HOST:PORT",
                   help="where the runs execute (default local processes; dask needs dask[distributed])")
    p.add_argument("--duration", type=float, metavar="S", help="formation phase length of every run, s")
    p.add_argument("--keep-runs", action="store_true", help="keep each run's batch directory under DIR/runs/<key>/")
    p.add_argument("--lost-rms", type=float, default=DEFAULT_LOST_RMS_M, metavar="M",
                   help=f"formation counts as lost above this steady-state RMS error (default {DEFAULT_LOST_RMS_M:g} m)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--vline", action="append", default=[], metavar="PARAM=VALUE[:LABEL]",
                   help="a reference line in the plots, e.g. links.default.delay_ms=250:delay margin")
    p.add_argument("--dry-run", action="store_true", help="list the runs (and which are done) and exit")
    p.set_defaults(fn=cmd_sweep)


def cmd_sweep(args) -> int:
    if args.scenario is None:
        raise SweepError("a scenario file is needed")
    if args.workers is not None and args.workers < 1:
        raise SweepError("--workers: must be >= 1")
    if not (args.lost_rms > 0):
        raise SweepError("--lost-rms: must be > 0")
    extra_lines = None
    if args.vline:
        from tools.sweep_plots import vlines_to_extra
        try:
            extra_lines = vlines_to_extra(args.vline)
        except ValueError as exc:
            raise SweepError(str(exc)) from None
    sweep = Sweep.from_file(locate(args.scenario), args.param, args.seeds, duration_s=args.duration, base_seed=args.seed)
    out = Path(args.out) if args.out else sweep.default_out()
    print(f"formation: sweep of {sweep.name}: {sweep.describe()} -> {out}", flush=True)
    if args.dry_run:
        for v in sweep.variants:
            done = (out / "runs" / f"{v.key}.json").is_file()
            print(f"  {v.key}  {'done' if done else 'todo'}  {v.label}")
        return 0
    try:
        with ConsoleProgress(lost_rms_m=args.lost_rms) as progress:
            result = run_sweep(sweep, out, executor=args.executor, workers=args.workers, keep_runs=args.keep_runs,
                               lost_rms_m=args.lost_rms, progress=progress)
    except KeyboardInterrupt:
        print(f"\nformation: interrupted; finished runs are kept in {out / 'runs'}: re-run the same command to "
              "resume", file=sys.stderr)
        return 130
    n_lost = sum(r["formation_lost"] for r in result.rows)
    rate = f" ({result.runs_per_s:.2f} runs/s)" if result.runs_per_s else ""
    print(f"formation: {result.executed} run{'s' if result.executed != 1 else ''} flown in "
          f"{result.wall_time_s:.1f} s{rate}, {result.skipped} reused; {len(result.rows)}/{len(sweep.variants)} "
          f"results, formation lost in {n_lost}")
    if result.rows:
        print(f"\nmean steady-state formation RMS error [m] over {len(sweep.seeds)} seed(s):")
        print(format_table(result.aggregate, sweep.param_paths))
        print()
    for f in result.failed[:5]:
        print(f"formation: run {f['key']} ({' '.join(f'{k}={_show(x)}' for k, x in f['params'].items())} "
              f"seed={f['seed']}) failed: {f['error']}", file=sys.stderr)
    if len(result.failed) > 5:
        print(f"formation: ... and {len(result.failed) - 5} more failed runs (results.json lists them)",
              file=sys.stderr)
    print(f"formation: tables in {out}/results.csv, results.json, aggregate.csv")
    if not args.no_plots and result.rows:
        try:
            from tools.sweep_plots import plot_sweep
        except ImportError as exc:
            print(f"formation: no plots ({exc})", file=sys.stderr)
        else:
            written = plot_sweep(out, extra_lines=extra_lines)
            if written:
                print(f"formation: {len(written)} plots in {out / 'plots'}")
    return 1 if result.failed else 0


def main(argv: list[str] | None = None) -> int:
    from tools.formation_cli import main as formation_main
    return formation_main(["sweep", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    sys.exit(main())
