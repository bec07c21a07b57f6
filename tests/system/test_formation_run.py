"""`formation run` as a user runs it: vehicle-sim and the ground station in real time over loopback UDP,
landed at the end."""
import json
from pathlib import Path

import pytest

from tests.helpers import free_consecutive_ports
from tests.tools.test_formation_cli import formation

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.realtime
def test_run_flies_in_real_time_and_lands(tmp_path):
    base = free_consecutive_ports(8)  # not the PX4 layout's ports: other runs on this machine may hold them
    out = formation("run", "--duration", "8", "--no-dashboard", "--no-plots", "--out", str(tmp_path),
                    "--gcs-port", str(base), "--vehicle-port", str(base + 4), timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "phase formation" in out.stdout and "phase done: all landed" in out.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["clock"] == "real-time" and summary["realtime_factor"] == pytest.approx(1.0, abs=0.05)
    assert (tmp_path / "flight.tlog").stat().st_size > 10000
