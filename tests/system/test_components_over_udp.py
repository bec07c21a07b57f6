"""Other components (camera, gimbal, companion) of vehicle-sim processes over real UDP, as the ground
station sees them."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol import modes
from protocol.codec import FrameParser, mavlink
from tests.helpers import free_consecutive_ports

ROOT = Path(__file__).resolve().parents[2]
AUTOPILOT_ADDR = ("127.0.0.1", 14580)
PX4_OFFBOARD = modes.px4_custom_mode(modes.PX4_OFFBOARD)
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.mark.realtime
def test_vehicle_sim_components_over_udp():
    base = free_consecutive_ports(4)
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "2", "--gcs-port", str(base),
                             "--vehicle-port", str(base + 2), "--components", "camera,companion", "--duration", "20",
                             "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    import socket
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind(("127.0.0.1", base + 1))  # vehicle 2's ground-station port
        sock.settimeout(1.0)
        parser, heartbeats = FrameParser(), {}
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and len(heartbeats) < 3:
            try:
                data, _ = sock.recvfrom(65535)
            except socket.timeout:
                continue
            for m in parser.feed(data):
                if m.get_type() == "HEARTBEAT":
                    heartbeats[(m.get_srcSystem(), m.get_srcComponent())] = (m.type, m.autopilot)
    finally:
        sock.close()
        proc.terminate()
        proc.communicate(timeout=10)
    assert heartbeats == {(2, 1): (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4),
                          (2, 100): (mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID),
                          (2, 191): (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)}
