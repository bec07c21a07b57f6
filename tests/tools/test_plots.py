"""tools.plots on small synthetic run directories (written here, no simulator): which PNGs a run
gets, that they are real images, the loader's arrays, and the errors for unusable directories."""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from gcs.runlog import CYCLE_COLUMNS, VEHICLE_COLUMNS
from tools import plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ALWAYS = {"fig6_generated_xy.png", "fig7_paths_2d.png", "fig8_paths_3d.png", "fig11_roll_pitch.png",
          "formation_error.png", "neighbor_graph.png"}
HZ = 10.0
PRE_S, FORMATION_S = 0.5, 4.0       # 0.5 s waiting (empty cells), then 4 s of formation, one landing row
BIAS_CHANGE = {"t_s": 2.0, "transition_s": 1.0}


def _biases(n: int, scale: float = 2.0) -> np.ndarray:
    angles = np.pi / 2 + 2 * np.pi * np.arange(n) / n
    return scale * np.column_stack([np.cos(angles), np.sin(angles)])


CLOCK_CELLS = [0.06, 1234.5, 50.0, 50.0]  # sample_age_s, clock_offset_ms, uplink_ms, downlink_ms


def make_run(root: Path, n: int = 3, bias_change: bool = True, summary: bool = True) -> Path:
    """A fake run directory in the recorder's format: n vehicles on the 3 m circle, ring neighbours."""
    root.mkdir(parents=True, exist_ok=True)
    d0, d1 = _biases(n), _biases(n, 4.0)
    vehicles = [{"sysid": k + 1, "spawn_ne_m": d0[k].tolist(), "bias_ne_m": d0[k].tolist(), "leader": k == 0}
                for k in range(n)]
    changes = [{**BIAS_CHANGE, "biases_ne_m": d1.tolist()}] if bias_change else []
    scenario = {"name": f"synthetic_{n}", "law": {"preset": "paper", "sensing_range_m": 5.0},
                "reference": {"type": "circle", "radius_m": 3.0, "rate_rad_s": 0.1}, "vehicles": vehicles,
                "bias_changes": changes, "metrics": {"steady_window_s": 2.0, "converged_m": 0.5}}
    (root / "scenario.json").write_text(json.dumps(scenario))
    if summary:
        (root / "summary.json").write_text(json.dumps({
            "scenario": scenario["name"], "steady_window_s": 2.0, "formation_rms_error_m": 0.1,
            "convergence_time_s": 1.5, "converged_below_m": 0.5}))
    ring = [((k - 1) % n, (k + 1) % n) for k in range(n)]
    with open(root / "metrics.csv", "w", newline="") as fm, open(root / "formation.csv", "w", newline="") as fc:
        vm, cy = csv.writer(fm), csv.writer(fc)
        vm.writerow(VEHICLE_COLUMNS)
        cy.writerow(CYCLE_COLUMNS)
        steps = int(round((PRE_S + FORMATION_S) / (1 / HZ))) + 1
        for step in range(steps):
            t_run = step / HZ
            ft = t_run - PRE_S
            phase = "waiting" if ft < 0 else ("landing" if step == steps - 1 else "formation")
            r = 3.0 * np.array([math.sin(0.1 * ft), math.cos(0.1 * ft)])
            blend = min(1.0, max(0.0, (ft - BIAS_CHANGE["t_s"]) / BIAS_CHANGE["transition_s"])) if bias_change else 0
            d = (1 - blend) * d0 + blend * d1
            for k in range(n):
                if phase != "formation":
                    vm.writerow([t_run, phase, ft if ft >= 0 else "", k + 1, "leader" if k == 0 else "follower",
                                 d0[k, 0], d0[k, 1], -5.0 if ft >= 0 else 0.0] + [""] * 5
                                + [0.0, 0.0, "AUTO.LOITER", int(ft >= 0), 0.05, 0.0] + CLOCK_CELLS)
                    continue
                err = 0.5 * math.exp(-ft) + 0.01
                p = r + d[k] + err * np.array([1.0, 0.0])
                vm.writerow([t_run, phase, ft, k + 1, "leader" if k == 0 else "follower", p[0], p[1],
                             -5.0 + 0.01 * k, r[0] + d[k, 0], r[1] + d[k, 1], err, 2,
                             ";".join(str(j + 1) for j in ring[k]), 5 * math.sin(ft + k), 2 * math.cos(ft),
                             "OFFBOARD", 1, 0.05, 0.0] + CLOCK_CELLS)
            if phase == "formation":
                broken = 1 if step == steps // 2 else 0
                cy.writerow([t_run, phase, ft, r[0], r[1], 0.5 * math.exp(-ft) + 0.01, 0.6, n - broken, 1, 0,
                             1.0, 2.0, 0, broken, 0])
            else:
                cy.writerow([t_run, phase, ft if ft >= 0 else ""] + [""] * (len(CYCLE_COLUMNS) - 3))
    return root


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 5_000, path            # a real figure, not an empty canvas
    height, width = imread(path).shape[:2]
    assert 400 <= width <= 2500 and 300 <= height <= 2000, (path, width, height)


@pytest.fixture(scope="module")
def three_vehicle_plots(tmp_path_factory):
    """`python -m tools.plots RUN_DIR` on a 3-vehicle run with a bias change: (run, printed paths)."""
    run = make_run(tmp_path_factory.mktemp("run3"), n=3, bias_change=True)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert plots.main([str(run)]) == 0
    return run, [Path(line) for line in out.getvalue().split()]


def test_writes_every_expected_png_into_run_dir_plots(three_vehicle_plots):
    run, paths = three_vehicle_plots
    assert {p.name for p in paths} == ALWAYS | {"fig12_bias_change.png"}   # bias change, 3 vehicles: no fig13
    assert all(p.parent == run / "plots" for p in paths)                   # the default out_dir
    assert sorted(paths) == sorted((run / "plots").iterdir())              # printed = written
    for p in paths:
        assert_png(p)


def test_fig12_only_with_bias_changes_fig13_only_above_four_vehicles(tmp_path):
    paths = plots.plot_run(make_run(tmp_path / "plain", n=4, bias_change=False), tmp_path / "out4")
    assert {p.name for p in paths} == ALWAYS
    paths = plots.plot_run(make_run(tmp_path / "five", n=5, bias_change=False, summary=False), tmp_path / "out5")
    assert {p.name for p in paths} == ALWAYS | {"fig13_formation_2d.png"}
    assert all(p.parent == tmp_path / "out5" for p in paths)
    assert_png(tmp_path / "out5" / "fig13_formation_2d.png")


def test_loader_gives_formation_phase_arrays_by_sysid(tmp_path):
    run = plots.load_run(make_run(tmp_path / "run", n=3))
    assert list(run.tracks) == [1, 2, 3]
    assert run.tracks[1].leader and run.tracks[1].label == "UAV1 (leader)" and run.tracks[2].label == "UAV2"
    n_rows = int(round(FORMATION_S * HZ))
    for tr in run.tracks.values():
        assert len(tr.t) == len(tr.x) == len(tr.target_x) == n_rows
        assert tr.t[0] == 0.0 and np.all(np.diff(tr.t) > 0)
        assert np.isfinite(tr.target_x).all() and np.allclose(tr.alt, 5.0, atol=0.05)
        assert len(tr.flight_xyz) > n_rows             # the whole flight, waiting rows included
    assert run.tracks[1].neighbors[0] == (3, 2)
    assert len(run.cycles["formation_t_s"]) == n_rows
    assert run.bias_change_times == [(2.0, 1.0)]
    assert run.steady_window() == pytest.approx((run.t_end - 2.0, run.t_end))
    assert "synthetic_3" in run.title and "paper" in run.title


def test_missing_metrics_csv_is_a_clear_error(tmp_path, capsys):
    run = make_run(tmp_path / "run", n=3)
    (run / "metrics.csv").unlink()
    with pytest.raises(plots.PlotError, match="missing metrics.csv"):
        plots.plot_run(run)
    with pytest.raises(SystemExit) as exc:
        plots.main([str(run)])
    assert exc.value.code == 2
    assert "missing metrics.csv" in capsys.readouterr().err
    assert not (run / "plots").exists()


def test_not_a_directory_and_no_formation_phase_are_errors(tmp_path):
    with pytest.raises(plots.PlotError, match="not a directory"):
        plots.load_run(tmp_path / "nowhere")
    run = make_run(tmp_path / "run", n=3)
    with open(run / "formation.csv", "w", newline="") as f:
        csv.writer(f).writerow(CYCLE_COLUMNS)
    with pytest.raises(plots.PlotError, match="no formation phase"):
        plots.load_run(run)


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        plots.main(["--help"])
    assert exc.value.code == 0
    assert "RUN_DIR" in capsys.readouterr().out
