"""MAVProxy (the PyPI ground station) against our simulated vehicles over loopback UDP.

MAVProxy must see a vehicle, show its mode and position, fetch and set its parameters, arm it and
change its mode; and our ground station must fly a fleet through a MAVProxy that forwards between
them (`--out`), the way many real setups route MAVLink. MAVProxy is driven through its stdin, one
command a line, and read on its stdout. What the vehicle actually does is checked independently on
a second MAVProxy output port, decoded by our own parser.

Finding (MAVProxy 1.8.75 / pymavlink 2.4.50): `mode NAME` fails for every PX4 vehicle, ours or
real ("ERROR in command [...]: required argument is not a float"), because mavutil's px4_map
holds (base_mode, main, sub) tuples that `set_mode` passes on unpacked. For PX4 the tests send
MAV_CMD_DO_SET_MODE with MAVProxy's `long` command instead (docs/connecting.md says the same).
"""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocol.codec import FrameParser, mavlink
from protocol.modes import PX4_AUTO, px4_custom_mode
from tests.helpers import free_consecutive_ports

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]
MAVPROXY_SYSID = 254  # not 255, which is our ground station's (docs/connecting.md)
PX4_SUB_TAKEOFF, PX4_SUB_LOITER = 2, 3
ARDUPILOT_GUIDED = 4
STARTUP_TIMEOUT_S = 30.0  # a cold vehicle-sim start compiles its numba kernels


class Console:
    """A child's stdout read line by line on a thread, so the test waits for lines, not for time."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._next = 0
        self._eof = False
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def expect(self, pattern: str, timeout_s: float = 10.0) -> re.Match:
        """The first line after the previous match that matches `pattern` (like pexpect)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                while self._next < len(self.lines):
                    line = self.lines[self._next]
                    self._next += 1
                    if found := rx.search(line):
                        return found
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._eof:
                    shown = "\n".join(self.lines[-40:])
                    pytest.fail(f"MAVProxy printed no line matching {pattern!r} "
                                f"({'it exited' if self._eof else f'{timeout_s} s'}); its last lines:\n{shown}")
                self._cv.wait(remaining)


class Tap:
    """A UDP port that MAVProxy forwards the vehicles' traffic to (an extra --out)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.parser = FrameParser(accept_mavlink1=True)

    def wait_for(self, kind: str, predicate, what: str, timeout_s: float = 10.0):
        deadline = time.monotonic() + timeout_s
        last = None
        while (remaining := deadline - time.monotonic()) > 0:
            self.sock.settimeout(remaining)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                break
            for msg in self.parser.feed(data):
                if msg.get_type() == kind:
                    last = msg
                    if predicate(msg):
                        return msg
        pytest.fail(f"no {kind} with {what} forwarded by MAVProxy within {timeout_s} s; last one: {last}")

    def close(self) -> None:
        self.sock.close()


def start_vehicles(count: int, autopilot: str, master_port: int, spawn: str, log: Path, *extra: str):
    """Every vehicle on one link to MAVProxy's master port (vehicle-sim --shared)."""
    return subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", str(count), "--autopilot", autopilot,
                             "--spawn", spawn, "--shared", f"udpout:127.0.0.1:{master_port}", "--duration", "90",
                             "--quiet", *extra], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log.open("w"))


def start_mavproxy(master_port: int, out_ports: list[int], state_dir: Path, *extra: str) -> subprocess.Popen:
    """Headless MAVProxy: no console or map modules; state, logs and HOME (~/.mavproxy) in state_dir."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(state_dir))
    args = [sys.executable, "-m", "MAVProxy.mavproxy", "--master", f"udpin:127.0.0.1:{master_port}",
            *(f"--out=udpout:127.0.0.1:{p}" for p in out_ports), "--source-system", str(MAVPROXY_SYSID), *extra]
    return subprocess.Popen(args, cwd=state_dir, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1)


def start_listening_mavproxy(out_ports, state_dir: Path, *extra: str, free_ports: int = 1):
    """MAVProxy with its master port bound, before any vehicle sends to it: (process, console, port).

    `out_ports(master_port)` gives the --out ports; free_ports: how many free consecutive ports
    from master_port up it may use.

    A port found free can be taken before MAVProxy binds it (other tests on this machine draw from
    the same range), so a start that fails with EADDRINUSE is retried on another port."""
    for _attempt in range(3):
        port = free_consecutive_ports(free_ports)
        proc = start_mavproxy(port, out_ports(port), state_dir, *extra)
        console = Console(proc)
        if "Waiting for heartbeat" in console.expect(r"Waiting for heartbeat|Failed to connect", 20).group(0):
            return proc, console, port
        stop(proc)
    pytest.fail("MAVProxy could not bind a master port; its last lines:\n" + "\n".join(console.lines[-10:]))


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


class Session:
    """One vehicle, one MAVProxy reading commands from its stdin, one tap on a second output."""

    def __init__(self, tmp_path: Path, autopilot: str, *vehicle_args: str) -> None:
        self.tap = Tap()
        self.mavproxy, self.console, self.master_port = start_listening_mavproxy(
            lambda _: [self.tap.port], tmp_path, "--state-basedir", str(tmp_path), "--aircraft", "sim",
            "--default-modules", "param,arm,mode,cmdlong")
        self.vehicles = start_vehicles(1, autopilot, self.master_port, "0,0", tmp_path / "vehicles.log",
                                       *vehicle_args)

    def send(self, command: str) -> None:
        self.mavproxy.stdin.write(command + "\n")
        self.mavproxy.stdin.flush()

    def close(self) -> int | None:
        """End of input makes MAVProxy quit by itself; its exit code (None if it had to be killed).

        MAVProxy 1.8.75 ends every run, clean or not, with sys.exit(1)."""
        if self.mavproxy.poll() is None:
            self.mavproxy.stdin.close()
        try:
            code = self.mavproxy.wait(10)
        except subprocess.TimeoutExpired:
            code = None
        stop(self.mavproxy)
        stop(self.vehicles)
        self.tap.close()
        return code


def armed(hb) -> bool:
    return bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


def printed_fields(match: re.Match) -> dict[str, float]:
    """MAVProxy's `status MSG` line '... MSG {a : 1.0, b : 2}' as a dict of numbers."""
    return {k.strip(): float(v) for k, v in (item.split(":") for item in match.group(1).split(","))}


def test_mavproxy_sees_fetches_arms_and_changes_mode_of_a_px4_vehicle(tmp_path):
    s = Session(tmp_path, "px4", "--param", "COM_OF_LOSS_T=1.7")
    try:
        c, tap = s.console, s.tap
        c.expect(r"Detected vehicle 1:1 on link 0", STARTUP_TIMEOUT_S)
        assert c.expect(r"Mode (\S+)").group(1) == "LOITER"  # PX4 AUTO.LOITER, MAVProxy's name for it
        hb = tap.wait_for("HEARTBEAT", lambda m: m.get_srcSystem() == 1, "sysid 1")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.custom_mode == px4_custom_mode(PX4_AUTO, PX4_SUB_LOITER)

        s.send("param fetch")
        fetched = int(c.expect(r"Received (\d+) parameters", 15).group(1))
        param = tap.wait_for("PARAM_VALUE", lambda m: True, "any id")
        assert fetched == param.param_count  # every parameter the vehicle announced
        s.send("param show COM_OF_LOSS_T")
        assert float(c.expect(r"COM_OF_LOSS_T\s+(\S+)").group(1)) == pytest.approx(1.7)  # ours, not the default
        s.send("param set MIS_TAKEOFF_ALT 4")
        tap.wait_for("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT" and m.param_value == 4.0, "4.0")

        s.send("status LOCAL_POSITION_NED")
        on_ground = printed_fields(c.expect(r"LOCAL_POSITION_NED \{(.*)\}"))
        assert abs(on_ground["z"]) < 0.1 and abs(on_ground["x"]) < 0.1

        s.send("arm throttle")
        c.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
        tap.wait_for("HEARTBEAT", armed, "the armed flag")

        # `mode TAKEOFF` is what a user would type; MAVProxy 1.8.75 cannot send it to PX4 (see top).
        s.send(f"long DO_SET_MODE {mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED} {PX4_AUTO} {PX4_SUB_TAKEOFF}")
        c.expect(r"DO_SET_MODE: ACCEPTED")
        c.expect(r"Mode TAKEOFF")
        tap.wait_for("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(PX4_AUTO, PX4_SUB_TAKEOFF), "AUTO.TAKEOFF")
        # The climb goes to the MIS_TAKEOFF_ALT set through MAVProxy (the sim's default is 2.5 m).
        tap.wait_for("LOCAL_POSITION_NED", lambda m: m.z < -3.6, "z above 3.6 m", 15)
        s.send("status LOCAL_POSITION_NED")
        assert printed_fields(c.expect(r"LOCAL_POSITION_NED \{(.*)\}"))["z"] < -3.6
    finally:
        code = s.close()
    assert code is not None, "MAVProxy did not quit at the end of its input"


def test_mavproxy_mode_guided_arm_and_takeoff_an_ardupilot_vehicle(tmp_path):
    s = Session(tmp_path, "ardupilot")
    try:
        c, tap = s.console, s.tap
        c.expect(r"Detected vehicle 1:1 on link 0", STARTUP_TIMEOUT_S)
        first_mode = c.expect(r"Mode (\S+)").group(1)
        hb = tap.wait_for("HEARTBEAT", lambda m: m.get_srcSystem() == 1, "sysid 1")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and first_mode != "GUIDED"

        s.send("mode GUIDED")  # MAVProxy's own mode table for ArduCopter
        c.expect(r"Mode GUIDED")
        tap.wait_for("HEARTBEAT", lambda m: m.custom_mode == ARDUPILOT_GUIDED, "custom_mode GUIDED (4)")
        s.send("arm throttle")
        c.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
        tap.wait_for("HEARTBEAT", armed, "the armed flag")
        s.send("takeoff 3")
        c.expect(r"NAV_TAKEOFF: ACCEPTED")
        tap.wait_for("LOCAL_POSITION_NED", lambda m: m.z < -2.5, "z above 2.5 m", 15)
    finally:
        code = s.close()
    assert code is not None, "MAVProxy did not quit at the end of its input"


def fly_through_mavproxy(tmp_path, scenario: str, duration_s: float, *vehicle_args: str):
    """vehicles --shared--> MAVProxy --master; MAVProxy --out --> our ground station (one shared link).
    Returns MAVProxy's console and the run's summary, once the ground station exited 0."""
    run_dir = tmp_path / "run"
    # --streamrate -1: MAVProxy requests no telemetry streams of its own; the ground station sets them.
    mavproxy, console, master_port = start_listening_mavproxy(
        lambda port: [port + 1], tmp_path, "--non-interactive", "--no-state", "--streamrate", "-1",
        "--default-modules", "", free_ports=2)
    vehicles = start_vehicles(4, "px4", master_port, "0,2;-2,0;0,-2;2,0", tmp_path / "vehicles.log", *vehicle_args)
    try:
        gcs = subprocess.run([sys.executable, "-m", "gcs", scenario, "--connect", f"udpin:127.0.0.1:{master_port + 1}",
                              "--duration", f"{duration_s:g}", "--out", str(run_dir), "--no-dashboard"],
                             cwd=ROOT, capture_output=True, text=True, timeout=90)
    finally:
        stop(mavproxy)
        stop(vehicles)
    assert gcs.returncode == 0, gcs.stdout[-2000:] + gcs.stderr[-2000:]
    return console, json.loads((run_dir / "summary.json").read_text())


def test_ground_station_flies_the_fleet_through_mavproxy(tmp_path):
    # Each vehicle also carries a camera and a companion computer, whose heartbeats MAVProxy forwards.
    console, summary = fly_through_mavproxy(tmp_path, "scenarios/paper_4_circle.toml", 8,
                                            "--components", "camera,companion")
    for sysid in range(1, 5):
        console.expect(rf"Detected vehicle {sysid}:1 on link 0", 1)

    assert summary["mission"]["phase"] == "done", summary["mission"]
    assert summary["ended"] == "completed", summary["formation"]
    assert all({c["compid"] for c in v["components"]} == {100, 191} for v in summary["vehicles"])
    assert summary["n_vehicles"] == 4 and summary["clock"] == "real-time"
    for sysid, events in summary["mission"]["vehicles"].items():
        names = [name for _, name in events]
        assert "ready (OFFBOARD)" in names, (sysid, names)  # took off and entered the formation phase
        assert names[-1] == "landed and disarmed", (sysid, names)
    assert summary["duration_s"] == pytest.approx(8.0, abs=0.3)
    assert summary["setpoint_rate_hz"] == pytest.approx(20.0, rel=0.1)  # the setpoints got through at rate
    # Converged after ~6 s in this scenario; 0.35-0.55 m per vehicle at the end when measured.
    assert summary["formation_rms_error_m"] < 0.8
    assert all(v["final_error_m"] < 0.8 for v in summary["vehicles"]), summary["vehicles"]
    assert summary["edge_breaks"] == 0


def test_delay_aware_ground_station_estimates_clocks_and_reads_gains_through_mavproxy(tmp_path):
    """The delay-compensated law behind MAVProxy on one shared link: every vehicle's TIMESYNC answer to the
    ground station's one request, and its PARAM_VALUEs, come back through the router; 100 ms each way
    (the scenario's links, applied at the ground station) and vehicle clocks booted up to 30 s apart."""
    _, summary = fly_through_mavproxy(tmp_path, "faults/delay_100ms_compensated", 10,
                                      "--clock-spread", "30", "--clock-drift", "50")
    assert summary["ended"] == "completed" and summary["law"]["preset"] == "delay_aware"
    for v in summary["vehicles"]:
        timing, model = v["link_timing"], v["tracking_model"]
        assert timing["exchanges"] >= 5 and 195.0 <= timing["rtt_min_ms"] <= 260.0, timing
        assert model["from_vehicle"] == ["accel_max_m_s2", "position_gain_1_s", "velocity_gain_1_s"], model
    assert summary["formation_rms_error_m"] < 0.8
