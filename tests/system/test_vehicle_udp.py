"""A simulated vehicle process flown over real loopback UDP by a plain pymavlink (mavutil) client, and
stopped with Ctrl-C.

Both run as separate processes, as a user would run them: `python -m vehicle_sim` and a
mavutil script, so nothing of ours is on the client side.
"""
import json
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import free_consecutive_ports

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fly(profile: str) -> dict:
    vport, gport = free_port(), free_port()
    vehicle = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--autopilot", profile,
                                "--vehicle-port", str(vport), "--gcs-port", str(gport), "--duration", "120",
                                "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        client = subprocess.run([sys.executable, str(ROOT / "tests" / "mavutil_client.py"), "--port", str(gport),
                                 "--profile", profile], cwd=ROOT, capture_output=True, text=True, timeout=150)
    finally:
        vehicle.terminate()
        _, vehicle_err = vehicle.communicate(timeout=10)
    steps = {}
    for line in client.stdout.splitlines():
        record = json.loads(line)
        steps[record.pop("step")] = record
    assert client.returncode == 0, f"client failed: {client.stderr}\nsteps: {steps}\nvehicle: {vehicle_err}"
    assert vehicle.returncode == 0, vehicle_err
    return steps


def check_common(steps, autopilot_id):
    hb = steps["heartbeat"]
    assert (hb["sysid"], hb["compid"], hb["autopilot"], hb["type"]) == (1, 1, autopilot_id, 2)
    assert hb["mavlink2"]
    assert steps["interval"]["result"] == 0
    assert 40 <= steps["interval"]["rate_hz"] <= 55  # 50 Hz requested, over a noisy wall clock
    assert steps["takeoff"]["arm"] == 0 and steps["takeoff"]["takeoff"] == 0
    x, y, z = steps["arrived"]["position"]
    assert ((x - 3) ** 2 + (y - 2) ** 2 + (z + 5) ** 2) ** 0.5 < 0.3
    landed = steps["landed"]
    assert landed["result"] == 0 and not landed["armed"] and abs(landed["z"]) < 0.05
    assert landed["landed_state"] == 1  # MAV_LANDED_STATE_ON_GROUND


def test_px4_profile_flown_by_mavutil():
    steps = fly("px4")
    check_common(steps, 12)
    assert steps["param"] == {"name": "MIS_TAKEOFF_ALT", "before": 2.5, "after": 5.0,
                              "count": steps["param"]["count"]}
    assert steps["offboard"]["result"] == 0 and steps["offboard"]["custom_mode"] >> 16 & 0xFF == 6


def test_ardupilot_profile_flown_by_mavutil():
    steps = fly("ardupilot")
    check_common(steps, 3)
    assert steps["guided"]["result"] == 0
    assert steps["param"]["before"] == 250.0 and steps["param"]["after"] == 150.0


@pytest.mark.realtime
def test_ctrl_c_stops_cleanly():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:
        gcs.bind(("127.0.0.1", 0))
        gcs.settimeout(10)
        port = gcs.getsockname()[1]
        vport = free_consecutive_ports(1)
        proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--gcs-port", str(port),
                                 "--vehicle-port", str(vport)], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        data, _ = gcs.recvfrom(2048)  # it runs: its heartbeat arrives
        assert data[0] == 0xFD
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "stopped after" in out and "Traceback" not in err
