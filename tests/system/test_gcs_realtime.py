"""The ground station in real time over loopback UDP against a vehicle-sim process: the ArduPilot
profile (GUIDED, C-cast parameters) end to end, and Ctrl-C landing with a complete .tlog."""
import asyncio
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.realtime import RealtimeRun
from gcs.scenario import load
from protocol.recording import read_tlog
from tests.helpers import free_consecutive_ports

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]


# Real vehicles carry more than the autopilot: these fly with a camera and a companion computer
# (PX4) or a gimbal (ArduPilot, which forwards its heartbeat) under each vehicle's sysid.
COMPONENTS = {"px4": "camera,companion", "ardupilot": "gimbal"}


def start_vehicles(scenario, autopilot, gcs_port, vehicle_port):
    spawn = ";".join(f"{v.spawn_ne_m[0]},{v.spawn_ne_m[1]}" for v in scenario.vehicles)
    return subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", str(scenario.n), "--autopilot", autopilot,
                             "--spawn", spawn, "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port),
                             "--components", COMPONENTS[autopilot], "--duration", "120", "--quiet"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_ardupilot_formation_over_udp(tmp_path):
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=25.0)
    gcs_port = free_consecutive_ports(8)
    vehicle_port = gcs_port + 4
    vehicles = start_vehicles(scenario, "ardupilot", gcs_port, vehicle_port)
    try:
        conns = [f"udpin:127.0.0.1:{gcs_port + k}" for k in range(4)]
        summary = asyncio.run(asyncio.wait_for(RealtimeRun(scenario, conns, tmp_path).run(), 90))
    finally:
        vehicles.terminate()
        vehicles.communicate(timeout=10)
    assert summary["mission"]["phase"] == "done", summary["mission"]
    assert summary["ended"] == "completed" and summary["formation"]["flown"], summary["formation"]
    assert all([c["type"] for c in v["components"]] == ["GIMBAL"] for v in summary["vehicles"])
    events = summary["mission"]["vehicles"]["1"]
    assert any("GUIDED" in text for _, text in events)
    assert summary["duration_s"] == pytest.approx(25.0, abs=0.2)
    # 25 s is short of convergence on the circle; the last vehicles' errors are small already.
    assert all(v["final_error_m"] < 0.6 for v in summary["vehicles"])
    assert summary["setpoint_rate_hz"] == pytest.approx(20.0, rel=0.1)
    assert summary["realtime_factor"] == pytest.approx(1.0, abs=0.05)


def test_ctrl_c_lands_and_leaves_a_complete_tlog(tmp_path):
    scenario = load("scenarios/paper_4_circle.toml")
    gcs_port = free_consecutive_ports(8)
    vehicle_port = gcs_port + 4
    vehicles = start_vehicles(scenario, "px4", gcs_port, vehicle_port)
    conns = [arg for k in range(4) for arg in ("--connect", f"udpin:127.0.0.1:{gcs_port + k}")]
    gcs = subprocess.Popen([sys.executable, "-m", "gcs", "scenarios/paper_4_circle.toml", "--out", str(tmp_path),
                            *conns], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in gcs.stdout:  # wait until the formation flies
            if "phase formation" in line:
                break
        gcs.send_signal(signal.SIGINT)
        out, err = gcs.communicate(timeout=60)
    finally:
        vehicles.terminate()
        vehicles.communicate(timeout=10)
    assert "interrupted (Ctrl-C): landing" in out, out + err
    assert "Traceback" not in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] == 1 and summary["mission"]["phase"] == "done"
    packets = read_tlog(tmp_path / "flight.tlog")  # parses to the last byte: nothing truncated
    assert len(packets) > 1000
    ids = {int.from_bytes(p[7:10], "little") for _, p in packets}
    assert 84 in ids and 76 in ids  # setpoints and the landing commands are in it
