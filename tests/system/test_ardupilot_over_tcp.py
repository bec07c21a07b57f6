"""The ground station flies ArduPilot-profile vehicle-sim processes over real TCP (vehicle-sim --tcp),
gimbals aboard."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.scenario import load
from tests.gcs.test_ardupilot_vehicles import (
    _first_setpoint_and_climb,
    _streamed_only_once_asked,
)
from tests.helpers import free_consecutive_ports

ROOT = Path(__file__).resolve().parents[2]
SET_POSITION_TARGET_LOCAL_NED, LOCAL_POSITION_NED, COMMAND_ACK, COMMAND_LONG = 84, 32, 77, 76
NAV_TAKEOFF, SET_MESSAGE_INTERVAL = 22, 511


@pytest.mark.realtime
def test_gcs_flies_four_ardupilot_vehicles_over_tcp_with_gimbals(tmp_path):
    base = free_consecutive_ports(40, first=46000)  # 5760 + 10 i moved up: ports base, base + 10, ...
    spawn = ";".join(f"{v.spawn_ne_m[0]:g},{v.spawn_ne_m[1]:g}" for v in load("scenarios/paper_4_circle.toml").vehicles)
    vehicles = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "4", "--autopilot", "ardupilot",
                                 "--tcp", "--tcp-port", str(base), "--components", "gimbal", "--spawn", spawn,
                                 "--duration", "150", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    try:
        # The ground station may start before the vehicles serve their ports: it keeps connecting.
        connects = [arg for k in range(4) for arg in ("--connect", f"tcp:127.0.0.1:{base + 10 * k}")]
        gcs = subprocess.run([sys.executable, "-m", "gcs", "scenarios/paper_4_circle.toml", "--duration", "20",
                              "--out", str(tmp_path), "--no-dashboard", *connects], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
    finally:
        vehicles.terminate()
        vehicles.communicate(timeout=10)
    assert gcs.returncode == 0, gcs.stdout[-3000:] + gcs.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ended"] == "completed" and summary["formation"]["flown"]
    assert summary["formation"]["fleet_in_formation_s"] == pytest.approx(20.0, abs=0.5)
    for v in summary["vehicles"]:
        assert [(c["compid"], c["type"]) for c in v["components"]] == [(154, "GIMBAL")]
    for sysid, (takeoff_ok, at_altitude, first_setpoint) in _first_setpoint_and_climb(tmp_path / "flight.tlog",
                                                                                       5.0).items():
        assert takeoff_ok < at_altitude <= first_setpoint, sysid
    streams = _streamed_only_once_asked(tmp_path / "flight.tlog")
    assert sorted(streams) == [1, 2, 3, 4] and all(asked < first for asked, first in streams.values())
