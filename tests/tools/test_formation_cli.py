"""The `formation` command as a user runs it (not a terminal: plain progress lines)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest


ROOT = Path(__file__).resolve().parents[2]


def formation(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "tools", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def test_help_for_every_command():
    for args in (["--help"], ["run", "--help"], ["batch", "--help"], ["plot", "--help"]):
        out = formation(*args)
        assert out.returncode == 0 and "usage: formation" in out.stdout, args


def test_batch_writes_a_run_directory_with_plots(tmp_path):
    out = formation("batch", "scenarios/paper_4_circle.toml", "--duration", "30", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "paper_4_circle: done" in out.stdout and "formation RMS error" in out.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["clock"] == "virtual" and summary["duration_s"] == pytest.approx(30.0, abs=0.1)
    assert summary["realtime_factor"] > 5
    assert len(list((tmp_path / "plots").glob("*.png"))) >= 6


def test_bad_input_exits_2_with_a_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('duration_s = "long"\n[[vehicles]]\nspawn_ne_m = [0, 0]\nbias_ne_m = [0, 0]\nleader = true\n')
    out = formation("batch", str(bad), "--out", str(tmp_path / "run"))
    assert out.returncode == 2 and "duration_s: expected a number, got str 'long'" in out.stderr
    out = formation("batch", "scenarios/none.toml")
    assert out.returncode == 2 and "scenarios/none.toml: no such file, and no shipped scenario" in out.stderr
    assert "faults/outage_6s, " in out.stderr and "paper_6_triangle" in out.stderr  # what ships
    out = formation("plot", str(tmp_path))
    assert out.returncode == 2 and "missing" in out.stderr


def test_an_aborted_run_says_there_is_nothing_to_plot(tmp_path):
    # Takeoff to 5 m cannot complete in 1 s: the batch aborts before any formation cycle.
    scenario = tmp_path / "no_takeoff.toml"
    scenario.write_text((ROOT / "scenarios" / "paper_4_circle.toml").read_text()
                        + "\n[mission]\ntakeoff_timeout_s = 1.0\n")
    out = formation("batch", str(scenario), "--duration", "5", "--out", str(tmp_path / "run"))
    assert out.returncode == 1, out.stdout + out.stderr
    assert "aborted (takeoff did not complete" in out.stdout
    assert "Traceback" not in out.stderr, out.stderr
    assert "formation: nothing to plot: " in out.stdout and "has no formation phase" in out.stdout
    assert not (tmp_path / "run" / "plots").exists()
