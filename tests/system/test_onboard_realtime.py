"""The onboard side in real time, piece by piece: vehicle_sim.cli.run's `extra` (what
tools.onboard_host hangs the companions on) and `formation companion` as its own process beside a
vehicle-sim, over loopback UDP."""
import asyncio
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from protocol.codec import mavlink
from protocol.recording import read_tlog
from tests.helpers import free_consecutive_ports, realtime_test
from vehicle_sim import cli as vehicle_cli

ROOT = Path(__file__).resolve().parents[2]


def _host_args(base: int, *more: str):
    return vehicle_cli.build_parser().parse_args(["--count", "2", "--gcs-port", str(base), "--vehicle-port",
                                                  str(base + 2), "--quiet", *more])


@pytest.mark.realtime
@realtime_test(timeout_s=20)
async def test_extra_runs_beside_the_vehicles_until_the_host_stops():
    base = free_consecutive_ports(4)
    seen = {}

    async def extra(host):
        seen["count"], seen["ticking"] = host.config.count, host._running
        try:
            await asyncio.Event().wait()  # until cancelled
        finally:
            seen["cancelled_at_s"] = host.sim_time_s  # the host still there: its cleanup runs first
    assert await vehicle_cli.run(_host_args(base, "--duration", "0.5"), extra) == 0
    assert seen["count"] == 2 and seen["ticking"]
    assert seen["cancelled_at_s"] == pytest.approx(0.5, abs=0.2)


@pytest.mark.realtime
@realtime_test(timeout_s=20)
async def test_a_failing_extra_stops_the_host(capsys):
    base = free_consecutive_ports(4)

    async def port_taken(host):
        raise OSError("companion 1: port 24000 in use")

    async def broken(host):
        await asyncio.sleep(0.05)
        raise RuntimeError("a bug beside the vehicles")
    started = time.monotonic()
    assert await vehicle_cli.run(_host_args(base, "--duration", "30"), port_taken) == 2
    assert await vehicle_cli.run(_host_args(base, "--duration", "30"), broken) == 4
    assert time.monotonic() - started < 10  # not the 30 s --duration
    err = capsys.readouterr().err
    assert "port 24000 in use" in err and "a bug beside the vehicles" in err


def _frames(path: Path):
    codec = mavlink.MAVLink(None)
    out = []
    for _, packet in read_tlog(path):  # raises on a torn record: the tlog must be whole
        m = codec.decode(bytearray(packet))
        h = m.get_header()
        out.append((m.get_type(), h.srcSystem, h.srcComponent))
    return out


@pytest.mark.realtime
def test_companion_process_beside_a_vehicle_sim_and_its_clean_stop(tmp_path):
    # ground station, vehicle, companion's autopilot link, its mesh radio, relay, the vehicle's onboard link
    base = free_consecutive_ports(6)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", base))
    gcs.settimeout(0.5)
    tlog = tmp_path / "c1.tlog"
    sim = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "1", "--gcs-port", str(base),
                            "--vehicle-port", str(base + 1), "--onboard-links", "--onboard-port", str(base + 5),
                            "--quiet"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    companion = subprocess.Popen([sys.executable, "-m", "tools", "companion", "--sysid", "1",
                                  "--autopilot", f"udpout:127.0.0.1:{base + 5}?bind=127.0.0.1:{base + 2}",
                                  "--mesh", f"udpout:127.0.0.1:{base + 4}?bind=127.0.0.1:{base + 3}",
                                  "--tlog", str(tlog)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
    try:
        # The vehicle's telemetry reaches its ground station (its fixed peer) on the main link and its
        # HEARTBEAT the companion on the onboard link (which learned the companion's address from the
        # companion's HEARTBEATs): the tlog, flushed every second, shows it.
        deadline = time.monotonic() + 30
        gcs_heard = companion_heard = False
        while time.monotonic() < deadline and not (gcs_heard and companion_heard):
            try:
                gcs_heard = gcs_heard or len(gcs.recv(2048)) > 0
            except socket.timeout:
                pass
            companion_heard = tlog.exists() and ("HEARTBEAT", 1, 1) in _frames(tlog)
        assert gcs_heard and companion_heard
        companion.send_signal(signal.SIGTERM)
        out, err = companion.communicate(timeout=10)
    finally:
        for proc in (companion, sim):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        gcs.close()
    assert companion.returncode == 0, err
    assert "companion: stopped" in out
    frames = _frames(tlog)
    assert ("HEARTBEAT", 1, 191) in frames  # what it sent is logged too
    # The onboard link streams what its companion asks for (nothing yet: no formation, no request)
    # beside its HEARTBEAT and HOME_POSITION, not the main link's defaults the ground station hears.
    assert {name for name, sysid, compid in frames if (sysid, compid) == (1, 1)} <= {"HEARTBEAT", "HOME_POSITION"}
    assert ("LOCAL_POSITION_NED", 1, 1) not in frames and ("ATTITUDE", 1, 1) not in frames
