"""`formation run` as operators end it: ports another run still holds, a closed terminal (SIGHUP),
kill -9. Real processes over real UDP on loopback, each on ports of its own (--vehicle-port,
--gcs-port), every wait a poll of a real event with a deadline."""
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.codec import mavlink, new_mav
from tests.helpers import free_consecutive_ports

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parent.parent
SPAWN = "0,2;-2,0;0,-2;2,0"  # paper_4_circle's spawn points
LIMIT_S = 40.0  # wall-clock bound on any one wait


def fast_scenario(tmp_path: Path) -> Path:
    """paper_4_circle, low and quick to take off and land."""
    text = (ROOT / "scenarios" / "paper_4_circle.toml").read_text().replace("altitude_m = 5.0", "altitude_m = 2.5")
    path = tmp_path / "scenario.toml"
    path.write_text(text + "\n[vehicle_params]\nMPC_LAND_SPEED = 2.5\nMPC_TKO_SPEED = 3.0\nCOM_DISARM_LAND = 0.5\n")
    return path


def ports() -> tuple[int, int]:
    """(gcs base, vehicle base) for 4 vehicles, free now; searched from a start of this process's own,
    below the ephemeral range, so that test runs in other worktrees rarely pick the same ones."""
    base = free_consecutive_ports(8, first=28000 + 8 * (os.getpid() % 200))
    return base, base + 4


def heartbeats(gcs_port: int, count: int = 4) -> dict[int, object]:
    """The next HEARTBEAT of each vehicle, heard where their ground station would listen."""
    socks = []
    for k in range(count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", gcs_port + k))
        socks.append(s)
    mav = new_mav(254, 190)
    seen: dict[int, object] = {}
    deadline = time.monotonic() + 10.0
    try:
        while len(seen) < count and time.monotonic() < deadline:
            for s in select.select(socks, [], [], 0.5)[0]:
                for msg in mav.parse_buffer(s.recv(65535)) or []:
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                        seen.setdefault(msg.get_srcSystem(), msg)
    finally:
        for s in socks:
            s.close()
    return seen


def test_ports_held_by_another_runs_vehicles_stop_the_run_before_anything_is_armed(tmp_path):
    gcs_port, vehicle_port = ports()
    # Another run's vehicles, left behind on our ports; armed ever, they would stay armed (no auto-disarm).
    stale = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "4", f"--spawn={SPAWN}",
                              "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port), "--duration", "120",
                              "--param", "COM_DISARM_LAND=-1", "--param", "COM_DISARM_PRFLT=-1"],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "vehicle-sim: 4 px4 vehicles" in stale.stdout.readline()  # up and bound
        started = time.monotonic()
        out = subprocess.run([sys.executable, "-m", "tools", "run", str(fast_scenario(tmp_path)), "--duration", "5",
                              "--no-dashboard", "--no-plots", "--out", str(tmp_path / "run"),
                              "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port)],
                             cwd=ROOT, capture_output=True, text=True, timeout=LIMIT_S)
        took_s = time.monotonic() - started
        seen = heartbeats(gcs_port)
    finally:
        stale.send_signal(signal.SIGTERM)
        stale.communicate(timeout=10)
    assert out.returncode == 2, out.stdout + out.stderr
    line, = out.stderr.splitlines()  # one line, no traceback
    assert line.startswith(f"formation: port {vehicle_port} (vehicle 1) is in use by pid {stale.pid} "
                           f"({Path(sys.executable).name} -m vehicle_sim --count 4 ")
    assert line.endswith("): another run's vehicles? stop them first")
    assert took_s < 10.0  # before any vehicle-sim or link was started
    assert not (tmp_path / "run").exists()
    assert sorted(seen) == [1, 2, 3, 4]
    assert not [s for s, hb in seen.items() if hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED]


def test_a_ground_station_port_in_use_is_named_too(tmp_path):
    gcs_port, vehicle_port = ports()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind(("127.0.0.1", gcs_port + 2))
        out = subprocess.run([sys.executable, "-m", "tools", "run", str(fast_scenario(tmp_path)),
                              "--no-dashboard", "--out", str(tmp_path / "run"),
                              "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port)],
                             cwd=ROOT, capture_output=True, text=True, timeout=LIMIT_S)
    assert out.returncode == 2, out.stdout + out.stderr
    assert out.stderr.startswith(f"formation: port {gcs_port + 2} (ground station, vehicle 3) is in use by pid "
                                 f"{os.getpid()} (")
    assert out.stderr.rstrip().endswith("another ground station? stop it first")
