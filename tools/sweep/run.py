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
    plots/*.png         tools/sweep/plots.py (heat maps for two swept parameters, lines for one)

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
import json
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from gcs.rundir import make_run_dir
from gcs.scenario import from_dict, locate
from protocol.atomicfile import json_plain, write_json

from .executors import check_executor, open_executor
from .grid import RECORD_FORMAT, Sweep, SweepError, Variant, show_value
from .tables import (DEFAULT_LOST_RMS_M, LOST_DEFINITION, aggregate, aggregate_columns, format_table, formation_lost,
                     load_record, row_columns, row_of, write_csv)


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
    return json.loads(json.dumps(record, default=json_plain))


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
    write_json(out / "sweep.json", sweep.manifest(), indent=1)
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
            write_json(runs_dir / f"{v.key}.json", rec, indent=1)   # as it finishes: what resuming relies on
            records[v.key] = rec
            executed += 1
            event["record"] = rec
        if progress:
            progress(event)

    try:
        if handle is not None:
            pending: dict[cf.Future, Variant] = {}
            queue = iter(todo)


            def fill() -> None:   # at most handle.window tasks in flight (1: serial, run as submitted)
                while len(pending) < handle.window and (v := next(queue, None)) is not None:
                    task = {"key": v.key, "params": v.params, "seed": v.seed, "scenario": v.data,
                            "name": sweep.default_name, "base_dir": sweep.base_dir,
                            "keep_dir": str((runs_dir / v.key).resolve()) if keep_runs else None}
                    try:
                        pending[handle.executor.submit(run_task, task)] = v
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
    write_csv(out / "results.csv", row_columns(params), rows)
    write_csv(out / "aggregate.csv", aggregate_columns(params), agg)
    write_json(out / "results.json", {
        "sweep": {k: v for k, v in sweep.manifest().items() if k not in ("keys",)},
        "params": params, "param_values": {p.path: list(p.values) for p in sweep.params},
        "lost_rms_m": lost_rms_m, "lost_definition": LOST_DEFINITION.format(lost_rms_m=lost_rms_m),
        "complete": complete, "n_runs": len(sweep.variants), "n_results": len(rows),
        "row_columns": row_columns(params), "rows": rows, "aggregate": agg, "failed": failed}, indent=1)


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
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `formation sweep` options (tools/formation_cli.py adds the subparser)."""
    p.add_argument("scenario", nargs="?", help="scenario file or shipped name (default: the paper's 4-UAV circle)")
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
    p.add_argument("--architecture", choices=("centralized", "distributed"),
                   help="where the law runs in every run, overriding the scenario's [architecture] mode "
                        "(or sweep both: --param architecture.mode=centralized,distributed)")
    p.add_argument("--keep-runs", action="store_true", help="keep each run's batch directory under DIR/runs/<key>/")
    p.add_argument("--lost-rms", type=float, default=DEFAULT_LOST_RMS_M, metavar="M",
                   help=f"formation counts as lost above this steady-state RMS error (default {DEFAULT_LOST_RMS_M:g} m)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--vline", action="append", default=[], metavar="PARAM=VALUE[:LABEL]",
                   help="a reference line in the plots, e.g. links.default.delay_ms=250:delay margin")
    p.add_argument("--dry-run", action="store_true", help="list the runs (and which are done) and exit")
    p.set_defaults(fn=cmd_sweep)


def cmd_sweep(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise SweepError("--workers: must be >= 1")
    if not (args.lost_rms > 0):
        raise SweepError("--lost-rms: must be > 0")
    extra_lines = None
    if args.vline:
        from tools.sweep.plots import vlines_to_extra
        try:
            extra_lines = vlines_to_extra(args.vline)
        except ValueError as exc:
            raise SweepError(str(exc)) from None
    sweep = Sweep.from_file(locate(args.scenario), args.param, args.seeds, duration_s=args.duration, base_seed=args.seed,
                             architecture=args.architecture)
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
        print(f"formation: run {f['key']} ({' '.join(f'{k}={show_value(x)}' for k, x in f['params'].items())} "
              f"seed={f['seed']}) failed: {f['error']}", file=sys.stderr)
    if len(result.failed) > 5:
        print(f"formation: ... and {len(result.failed) - 5} more failed runs (results.json lists them)",
              file=sys.stderr)
    print(f"formation: tables in {out}/results.csv, results.json, aggregate.csv")
    if not args.no_plots and result.rows:
        try:
            from tools.sweep.plots import plot_sweep
        except ImportError as exc:
            print(f"formation: no plots ({exc})", file=sys.stderr)
        else:
            written = plot_sweep(out, extra_lines=extra_lines)
            if written:
                print(f"formation: {len(written)} plots in {out / 'plots'}")
    return 1 if result.failed else 0

