"""tools/sweep/run.py and tools/sweep/plots.py: parsing and grid expansion, stable keys, resuming (counted
executions), the results files, the aggregation maths, the plots, the command's exit codes (local
spawned worker processes) and the Dask executor on a LocalCluster. Flights use a 2-UAV scenario with
a 5 s formation phase at 1 m altitude (a fraction of a second each)."""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from tools.sweep import executors, grid, tables
from tools.sweep import run as sw
from tools.sweep import plots as sp
from tools.formation_cli import main as formation_main

ROOT = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

TINY = """\
name = "tiny"
duration_s = 5
altitude_m = 1.0
seed = 1
[law]
sensing_range_m = 3.0
[reference]
type = "circle"
radius_m = 3.0
rate_rad_s = 0.1
[[vehicles]]
spawn_ne_m = [0.0, 2.0]
bias_ne_m = [0.0, 2.0]
leader = true
[[vehicles]]
spawn_ne_m = [-2.0, 0.0]
bias_ne_m = [-2.0, 0.0]
"""


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    return path


class CountingExecutor(executors.InlineExecutor):
    """Runs tasks here, one after another, and counts them."""

    def __init__(self) -> None:
        self.submitted: list[str] = []

    def submit(self, fn, /, *args, **kwargs):
        self.submitted.append(args[0]["key"])
        return super().submit(fn, *args, **kwargs)


def formation(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "tools", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------------------------ parsing
@pytest.mark.parametrize("text, value", [
    ("0", 0), ("400", 400), ("-3", -3), ("0.1", 0.1), ("1e-3", 1e-3), ("inf", math.inf), ("true", True),
    ("False", False), ("none", "none"), ("neighbors", "neighbors"), ('"1"', "1"), ("'true'", "true"),
    ("[-2, 0]", [-2, 0]), ('{"p": 0.1}', {"p": 0.1}),
])
def test_values_are_typed(text, value):
    parsed = grid.parse_value(text)
    assert parsed == value and type(parsed) is type(value)


@pytest.mark.parametrize("text", ["", "  ", "nan", "[1,"])
def test_bad_values_are_errors(text):
    with pytest.raises(grid.SweepError):
        grid.parse_value(text)


def test_param_parsing():
    p = grid.parse_param("law.feedforward=none,neighbors")
    assert p == grid.Param("law.feedforward", ("none", "neighbors"))
    p = grid.parse_param("vehicles[1].bias_ne_m=[-2,0],[-3.5,0]")
    assert p.path == "vehicles.1.bias_ne_m" and p.values == ([-2, 0], [-3.5, 0])
    assert grid.parse_param('name="a,b",c').values == ("a,b", "c")
    assert grid.parse_param("links.default.loss=0,0.1,0.3").values == (0, 0.1, 0.3)
    for bad, words in (("links.default.loss", "expected PATH=V1"), ("a..b=1", "dotted path"),
                       ("links.default.loss=0,0.0", "given twice"), ("links.default.loss=0,,1", "empty value")):
        with pytest.raises(grid.SweepError, match=words) as err:
            grid.parse_param(bad)
        assert str(err.value).startswith(f"--param {bad}")


def test_grid_expansion(tiny):
    s = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2", "links.vehicle.2.delay_ms=0,100,200",
                                  "law.feedforward=none,neighbors"], seeds=2)
    assert len(s.variants) == 2 * 3 * 2 * 2 and s.grid_points == 12 and s.seeds == [1, 2]
    first, last = s.variants[0], s.variants[-1]
    assert first.params == {"links.default.loss": 0, "links.vehicle.2.delay_ms": 0, "law.feedforward": "none"}
    assert (first.seed, last.seed) == (1, 2)
    assert last.params == {"links.default.loss": 0.2, "links.vehicle.2.delay_ms": 200, "law.feedforward": "neighbors"}
    assert last.data["links"] == {"default": {"loss": 0.2}, "vehicle": {"2": {"delay_ms": 200}}}
    assert last.data["law"] == {"sensing_range_m": 3.0, "feedforward": "neighbors"} and last.data["seed"] == 2
    assert "links" not in s.base_data  # the base is not changed by the expansion
    assert len({v.key for v in s.variants}) == len(s.variants)
    # seed order: innermost; --seed moves the start; --duration goes into every variant
    s = grid.Sweep.from_file(tiny, ["duration_s=3,4"], seeds=3, base_seed=10)
    assert [(v.params["duration_s"], v.seed) for v in s.variants][:4] == [(3, 10), (3, 11), (3, 12), (4, 10)]
    s = grid.Sweep.from_file(tiny, ["law.sensing_range_m=3,4"], duration_s=2.5)
    assert all(v.data["duration_s"] == 2.5 for v in s.variants)
    # no --param: only seeds
    assert len(grid.Sweep.from_file(tiny, [], seeds=4).variants) == 4


@pytest.mark.parametrize("spec, field", [
    ("links.default.loss=0,1.5", "links.default.loss: must be a number in [0, 1], got 1.5"),
    ("links.default.lossy=0.1", "links.default.lossy: unknown key"),
    ("law.bogus=1", "law: unknown key(s) ['bogus']"),
    ("law.feedforward=none,sideways", "feedforward must be one of"),
    ("law.sensing_range_m=far", "sensing_range_m must be a number"),
    ("lnks.default.loss=0", "lnks: unknown key"),
    ("links.vehicle.9.loss=0.1", "links.vehicle.9: no vehicle with that sysid"),
    ("duration_s=60,-1", "duration_s: must be > 0"),
    ("duration_s.x=1", "duration_s.x: duration_s is a value"),
    ("vehicles.5.leader=true", "vehicles.5: index out of range"),
    ("vehicles.x.leader=true", "vehicles is a list, index it by number"),
    ("mission.autopilot=px4,betaflight", "mission.autopilot: must be one of"),
])
def test_bad_grid_values_name_the_field(tiny, spec, field):
    with pytest.raises(grid.SweepError) as err:
        grid.Sweep.from_file(tiny, [spec])
    message = str(err.value)
    assert message.startswith(f"--param {spec.split('=')[0]}=") and field in message, message


def test_other_sweep_input_errors(tiny):
    for kwargs, words in (({"params": ["seed=1,2"]}, "--seeds"), ({"params": ["duration_s=3,4"], "duration_s": 5},
                                                                  "--duration"),
                          ({"seeds": 0}, "--seeds"), ({"duration_s": -1.0}, "--duration"),
                          ({"params": ["law.feedforward=none", "law.feedforward=neighbors"]}, "swept twice")):
        with pytest.raises(grid.SweepError, match=words):
            grid.Sweep.from_file(tiny, kwargs.pop("params", []), **kwargs)
    with pytest.raises(grid.SweepError, match="cannot read the scenario file"):
        grid.Sweep.from_file(tiny.parent / "none.toml")


# ------------------------------------------------------------------------------------ keys
def test_keys_are_stable(tiny):
    data = tomllib.loads(TINY)
    key = grid.variant_key(data)
    assert len(key) == 16 and int(key, 16) >= 0
    assert grid.variant_key(dict(reversed(list(data.items())))) == key          # key order does not matter
    assert grid.variant_key({**data, "duration_s": 5.0}) == key                 # 5 and 5.0 are one flight
    assert grid.variant_key({**data, "seed": 2}) != key
    assert grid.variant_key({**data, "links": {"default": {"loss": 0.1}}}) != key
    assert grid.variant_key({"a": 1, "b": [0.5, True, "x"]}) == "ada45b837275b2c2"   # pinned: results stay reusable
    # the same in a fresh interpreter with another hash seed, and the same for a re-expanded sweep
    code = ("import tomllib, sys; from tools.sweep.grid import variant_key; "
            f"print(variant_key(tomllib.loads(open({str(tiny)!r}).read())))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONHASHSEED": "123"}, check=True)
    assert out.stdout.strip() == key
    a = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2"], seeds=2)
    b = grid.Sweep.from_file(tiny, ["links.default.loss=0.2,0"], seeds=2)
    assert {v.key for v in a.variants} == {v.key for v in b.variants}
    assert a.variants[0].key == grid.variant_key({**tomllib.loads(TINY), "links": {"default": {"loss": 0}}})


# ------------------------------------------------------------------------------------ running
def test_resume_runs_nothing_twice(tiny, tmp_path):
    out = tmp_path / "sweep"
    s = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2", "links.default.delay_ms=0,100"])
    ex = CountingExecutor()
    first = sw.run_sweep(s, out, executor=ex)
    assert len(ex.submitted) == 4 and first.executed == 4 and first.skipped == 0 and not first.failed
    assert sorted(p.stem for p in (out / "runs").glob("*.json")) == sorted(v.key for v in s.variants)
    assert not [p for p in (out / "runs").iterdir() if p.is_dir()]   # no batch directories without keep_runs

    ex = CountingExecutor()
    again = sw.run_sweep(s, out, executor=ex)
    assert ex.submitted == [] and again.executed == 0 and again.skipped == 4 and again.rows == first.rows

    # a wider grid reuses what is there; a lost result file is flown again, alone
    wider = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2", "links.default.delay_ms=0,100,200"])
    (out / "runs" / f"{s.variants[0].key}.json").unlink()
    ex = CountingExecutor()
    more = sw.run_sweep(wider, out, executor=ex)
    assert sorted(ex.submitted) == sorted([s.variants[0].key] + [v.key for v in wider.variants
                                                                 if v.params["links.default.delay_ms"] == 200])
    assert more.executed == 3 and more.skipped == 3 and len(more.rows) == 6

    # a corrupt result is re-run too
    (out / "runs" / f"{s.variants[1].key}.json").write_text("{not json")
    ex = CountingExecutor()
    sw.run_sweep(wider, out, executor=ex)
    assert ex.submitted == [s.variants[1].key]


def test_results_files_and_columns(tiny, tmp_path):
    out = tmp_path / "sweep"
    s = grid.Sweep.from_file(tiny, ["links.default.delay_ms=0,100"], seeds=2)
    result = sw.run_sweep(s, out, executor="serial", keep_runs=True)
    params = ["links.default.delay_ms"]
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == tables.row_columns(params) == [*params, "seed", *tables.METRIC_COLUMNS, "key"]
    assert [(r["links.default.delay_ms"], r["seed"]) for r in rows] == [("0", "1"), ("0", "2"), ("100", "1"),
                                                                        ("100", "2")]
    for name in ("formation_rms_error_m", "max_vehicle_rms_error_m", "convergence_time_s", "min_separation_m",
                 "edge_breaks", "max_components", "mission_phase", "formation_lost", "wall_time_s"):
        assert name in rows[0]
    assert {r["mission_phase"] for r in rows} == {"done"} and {r["formation_lost"] for r in rows} <= {"True", "False"}
    with open(out / "aggregate.csv", newline="") as f:
        agg = list(csv.DictReader(f))
    assert list(agg[0]) == tables.aggregate_columns(params) and len(agg) == 2 and agg[0]["n_runs"] == "2"
    data = json.loads((out / "results.json").read_text())
    assert data["params"] == params and data["param_values"] == {"links.default.delay_ms": [0, 100]}
    assert data["complete"] and len(data["rows"]) == 4 and len(data["aggregate"]) == 2 and data["failed"] == []
    assert "formation_lost" in data["lost_definition"] and data["rows"] == result.rows
    row = result.rows[0]
    assert isinstance(row["formation_lost"], bool) and row["formation_rms_error_m"] > 0
    assert row["max_vehicle_rms_error_m"] >= row["formation_rms_error_m"] * 0.999
    assert row["final_components"] == 1 and row["flown_s"] == pytest.approx(5.0, abs=0.1)
    assert result.rows[2]["link_mean_latency_ms"] == pytest.approx(100.0, abs=1.0)
    rec = json.loads((out / "runs" / f"{row['key']}.json").read_text())
    assert rec["params"] == {"links.default.delay_ms": 0} and rec["seed"] == 1 and rec["summary"]["seed"] == 1
    assert (out / "runs" / row["key"] / "summary.json").is_file()   # keep_runs
    manifest = json.loads((out / "sweep.json").read_text())
    assert manifest["keys"] == [v.key for v in s.variants] and manifest["seeds"] == [1, 2]
    # the threshold is applied when tables are written: a re-run with another one re-labels, flies nothing
    strict = sw.run_sweep(s, out, executor=CountingExecutor(), lost_rms_m=1e-6)
    assert strict.executed == 0 and all(r["formation_lost"] for r in strict.rows)
    assert "> 1e-06 m" in strict.rows[0]["lost_reason"]


def test_a_failing_run_is_reported_and_retried(tiny, tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    s = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2"])
    real = sw.run_task

    def flaky(task):
        if task["params"]["links.default.loss"] == 0.2:
            raise RuntimeError("simulated crash")
        return real(task)
    monkeypatch.setattr(sw, "run_task", flaky)
    result = sw.run_sweep(s, out, executor="serial")
    assert result.executed == 1 and len(result.failed) == 1 and "simulated crash" in result.failed[0]["error"]
    data = json.loads((out / "results.json").read_text())
    assert not data["complete"] and len(data["rows"]) == 1 and len(data["failed"]) == 1
    monkeypatch.setattr(sw, "run_task", real)
    ex = CountingExecutor()
    assert sw.run_sweep(s, out, executor=ex).complete and ex.submitted == [s.variants[1].key]


# ------------------------------------------------------------------------------------ tables
def _row(seed, rms, lost=False, conv=None, breaks=0, **params):
    return {**params, "seed": seed, "formation_rms_error_m": rms, "max_vehicle_rms_error_m": rms * 1.5 if rms else None,
            "convergence_time_s": conv, "edge_breaks": breaks, "formation_lost": lost}


def test_aggregation_math():
    rows = [_row(1, 1.0, conv=2.0, breaks=1, d=0), _row(2, 2.0, conv=None, breaks=3, d=0),
            _row(3, 4.0, lost=True, conv=4.0, breaks=8, d=0), _row(1, 0.5, d=100), _row(1, None, lost=True, d=200)]
    agg = tables.aggregate(rows, ["d"])
    assert [a["d"] for a in agg] == [0, 100, 200]
    a = agg[0]
    assert (a["n_runs"], a["n_lost"], a["lost_share"], a["seeds"]) == (3, 1, pytest.approx(1 / 3), [1, 2, 3])
    assert a["formation_rms_error_m_mean"] == pytest.approx(7 / 3)
    assert a["formation_rms_error_m_std"] == pytest.approx(math.sqrt(((1 - 7 / 3) ** 2 + (2 - 7 / 3) ** 2
                                                                      + (4 - 7 / 3) ** 2) / 2), rel=1e-5)
    assert (a["formation_rms_error_m_min"], a["formation_rms_error_m_max"]) == (1.0, 4.0)
    assert a["max_vehicle_rms_error_m_max"] == 6.0
    assert (a["convergence_time_s_mean"], a["convergence_time_s_min"]) == (3.0, 2.0)   # the None is skipped
    assert a["edge_breaks_mean"] == 4.0
    assert agg[1]["formation_rms_error_m_std"] is None and agg[1]["formation_rms_error_m_mean"] == 0.5   # one run
    assert agg[2]["formation_rms_error_m_mean"] is None and agg[2]["lost_share"] == 1.0
    assert set(tables.aggregate_columns(["d"])) <= set(a) | {"d"}
    table = tables.format_table(agg, ["d"])
    assert "2.333 [1/3 lost]" in table and "- [1/1 lost]" in table


def test_formation_lost_definition():
    done = {"mission": {"phase": "done", "abort_reason": None}, "formation_rms_error_m": 0.2}
    assert tables.formation_lost(done, 1) == (False, "")
    assert tables.formation_lost({**done, "mission": {"phase": "aborted", "abort_reason": "takeoff failed"}}, 1) == \
        (True, "mission aborted: takeoff failed")
    assert tables.formation_lost({**done, "formation_rms_error_m": None}, None) == (True, "no formation phase")
    assert tables.formation_lost(done, 2) == (True, "2 components at the end")
    assert tables.formation_lost({**done, "formation_rms_error_m": 1.2}, 1)[0]
    assert not tables.formation_lost({**done, "formation_rms_error_m": 1.2}, 1, lost_rms_m=1.5)[0]


# ------------------------------------------------------------------------------------ plots
def _synthetic(params: dict[str, list], seeds=(1, 2, 3)) -> dict:
    import itertools
    rows = []
    for combo in itertools.product(*params.values()):
        point = dict(zip(params, combo))
        for seed in seeds:
            x = sum(float(v) if isinstance(v, (int, float)) else 1.0 for v in combo)
            rms = None if x > 400 else 0.05 + x / 200 + 0.01 * seed
            rows.append({**point, "seed": seed, "formation_rms_error_m": rms,
                         "max_vehicle_rms_error_m": None if rms is None else rms * 1.3, "edge_breaks": seed,
                         "formation_lost": rms is None or rms > 1.0})
    return {"sweep": {"scenario": "synthetic", "seeds": list(seeds)}, "params": list(params),
            "param_values": params, "rows": rows, "aggregate": tables.aggregate(rows, list(params))}


def _pngs(paths):
    assert paths and all(p.read_bytes()[:8] == PNG_MAGIC for p in paths)
    return {p.name for p in paths}


def test_heat_maps_for_two_parameters_with_extra_lines(tmp_path):
    data = _synthetic({"links.default.loss": [0, 0.1, 0.3], "links.default.delay_ms": [0, 100, 200, 400]})
    seen = []

    def margin(ax, info):
        seen.append((info.kind, info.metric, info.x_param, info.line("links.default.delay_ms", 250, "margin")))
    names = _pngs(sp.plot_sweep(data, tmp_path / "a", extra_lines=margin))
    assert {"heatmaps.png", "heatmap_rms.png", "heatmap_worst.png", "heatmap_edge_breaks.png", "heatmap_lost.png",
            "lines.png"} == names
    # the delay parameter is the x axis by default, so every axes got its vertical line
    assert seen and all(x == "links.default.delay_ms" and drawn for _, _, x, drawn in seen)
    assert {k for k, *_ in seen} == {"heatmap", "line"}
    # declarative form, axes chosen by hand (delay on y: the line is horizontal there)
    names = _pngs(sp.plot_sweep(data, tmp_path / "b", x="links.default.loss", y="links.default.delay_ms",
                                extra_lines={"links.default.delay_ms": [(250, "margin")]}))
    assert "heatmap_rms.png" in names
    with pytest.raises(sp.SweepPlotError, match="not a swept parameter"):
        sp.plot_sweep(data, tmp_path / "c", x="law.feedforward")


def test_line_plots_for_one_parameter_and_facets(tmp_path):
    one = _synthetic({"links.default.delay_ms": [0, 100, 200]})
    assert _pngs(sp.plot_sweep(one, tmp_path / "one", extra_lines={"links.default.delay_ms": 150})) == \
        {"lines.png", "line_rms.png", "line_worst.png", "line_edge_breaks.png", "line_lost.png"}
    cat = _synthetic({"law.feedforward": ["none", "neighbors"]})
    assert "lines.png" in _pngs(sp.plot_sweep(cat, tmp_path / "cat"))
    three = _synthetic({"law.feedforward": ["none", "neighbors"], "links.default.loss": [0, 0.1],
                        "links.default.delay_ms": [0, 100]})
    names = _pngs(sp.plot_sweep(three, tmp_path / "three"))
    # x = the delay, y = the first other parameter; one set of files per value of the rest
    assert "heatmap_rms__links.default.loss=0.png" in names and "heatmaps__links.default.loss=0.1.png" in names
    assert sp.plot_sweep(_synthetic({}), tmp_path / "none") == []


def test_category_positions():
    assert sp.category_position([0, 100, 200, 400], 250) == pytest.approx(2.25)
    assert sp.category_position([0, 100, 200, 400], 100.0) == 1.0
    assert sp.category_position([400, 200, 0], 300) == pytest.approx(0.5)
    assert sp.category_position([0, 100], 140) == pytest.approx(1.4)
    assert sp.category_position([0, 100], 1000) is None
    assert sp.category_position(["none", "neighbors"], "neighbors") == 1.0
    assert sp.category_position(["none", "neighbors"], 0.5) is None
    assert sp.parse_vline("links.default.delay_ms=250:delay margin") == ("links.default.delay_ms", 250.0,
                                                                         "delay margin")


# ------------------------------------------------------------------------------------ command line
def test_command_line_runs_resumes_and_exits(tiny, tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", str(tiny), "--param", "links.default.loss=0,0.2", "--duration", "4", "--out", str(out),
            "--workers", "2", "--vline", "links.default.loss=0.1:example"]
    first = formation(*args)   # default executor: spawned local worker processes
    assert first.returncode == 0, first.stderr
    assert "2 runs -> " in first.stdout and "0 done already, 2 to run on 2 local worker processes" in first.stdout
    assert "[2/2] 100%" in first.stdout and "ETA" in first.stdout            # plain lines: not a terminal
    assert "mean steady-state formation RMS error" in first.stdout
    assert len(list((out / "plots").glob("*.png"))) == 5 and (out / "results.csv").is_file()
    second = formation(*args, "--no-plots")
    assert second.returncode == 0 and "2 done already, 0 to run" in second.stdout and "0 runs flown" in second.stdout
    dry = formation(*args[:-4], "--dry-run")
    assert dry.returncode == 0 and dry.stdout.count(" done ") == 2

    bad = formation("sweep", str(tiny), "--param", "links.default.loss=2", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "--param links.default.loss=2: links.default.loss: must be a number" in bad.stderr
    assert not (tmp_path / "x").exists()        # nothing written before the grid is valid
    bad = formation("sweep", str(tiny), "--executor", "ray://x", "--out", str(tmp_path / "y"))
    assert bad.returncode == 2 and "expected local, serial or dask://HOST:PORT" in bad.stderr
    assert not (tmp_path / "y").exists()
    bad = formation("sweep", str(tiny), "--seeds", "0")
    assert bad.returncode == 2 and "--seeds" in bad.stderr


def test_command_exit_1_when_a_run_fails(tiny, tmp_path, monkeypatch, capsys):
    def crash(task):
        raise RuntimeError("simulated crash")
    monkeypatch.setattr(sw, "run_task", crash)
    rc = formation_main(["sweep", str(tiny), "--executor", "serial", "--out", str(tmp_path / "s"), "--no-plots"])
    captured = capsys.readouterr()
    assert rc == 1 and "simulated crash" in captured.err and "FAILED" in captured.out


def test_plain_progress_lines(tiny, tmp_path):
    import io
    stream = io.StringIO()
    s = grid.Sweep.from_file(tiny, ["links.default.loss=0,0.2"], duration_s=2)
    with sw.ConsoleProgress(stream, rich_bar=False) as progress:
        sw.run_sweep(s, tmp_path / "s", executor="serial", progress=progress)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "formation: 0 done already, 2 to run on this process (serial)"
    assert lines[1].startswith("formation: [1/2]  50%  elapsed ") and "ETA" in lines[1]
    assert "links.default.loss=0.2 seed=1: rms " in lines[2]


# ------------------------------------------------------------------------------------ Dask
def test_dask_executor_on_a_local_cluster(tiny, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    s = grid.Sweep.from_file(tiny, ["links.default.delay_ms=0,100"], seeds=2, duration_s=3)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        address = cluster.scheduler_address.removeprefix("tcp://")
        result = sw.run_sweep(s, tmp_path / "s", executor=f"dask://{address}")
    assert result.executed == 4 and not result.failed and "Dask scheduler" in result.executor
    records = [json.loads(p.read_text()) for p in (tmp_path / "s" / "runs").glob("*.json")]
    assert len(records) == 4 and all(r["pid"] != os.getpid() for r in records)
    # the same tasks as the local executor: a serial re-run finds everything done
    ex = CountingExecutor()
    assert sw.run_sweep(s, tmp_path / "s", executor=ex).skipped == 4 and ex.submitted == []
    serial = sw.run_sweep(s, tmp_path / "serial", executor="serial")
    assert [r["formation_rms_error_m"] for r in serial.rows] == [r["formation_rms_error_m"] for r in result.rows]


def test_dask_missing_is_a_clear_error(tiny, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)   # import fails as if not installed
    with pytest.raises(grid.SweepError, match=r'pip install "dask\[distributed\]"'):
        executors.check_executor("dask://127.0.0.1:8786")
    with pytest.raises(grid.SweepError, match="expected dask://HOST:PORT"):
        executors.check_executor("dask://nohost")
