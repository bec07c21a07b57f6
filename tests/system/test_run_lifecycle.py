"""`formation run` as operators end it: ports another run still holds, a closed terminal (SIGHUP),
kill -9. Real processes over real UDP on loopback, each on ports of its own (--vehicle-port,
--gcs-port), every wait a poll of a real event with a deadline."""
import fcntl
import json
import os
import re
import select
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from protocol.codec import FrameParser, mavlink, new_mav
from protocol.recording import read_tlog
from tests.helpers import free_consecutive_ports
from tests.system.test_shutdown_keeps_logs import read_logs

pytestmark = pytest.mark.realtime
ROOT = Path(__file__).resolve().parents[2]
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


def wait_gone(pid: int, timeout_s: float) -> bool:
    """Whether process `pid` (ours or not) has ended within timeout_s: a pidfd turns readable then."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        return bool(select.select([fd], [], [], timeout_s)[0])
    finally:
        os.close(fd)


def _take_terminal() -> None:
    """In the child, after setsid: the pty slave (its stdin) becomes its controlling terminal."""
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


class Pty:
    """A command in a pseudo-terminal as a terminal emulator runs its shell: its own session, the pty
    its controlling terminal, so that closing the master side hangs it up (the kernel sends SIGHUP)."""

    def __init__(self, argv: list[str]) -> None:
        self.master, slave = os.openpty()
        fcntl.ioctl(self.master, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 130, 0, 0))  # rows, columns
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=slave, stdout=slave, stderr=slave, start_new_session=True,
                                     preexec_fn=_take_terminal,
                                     env={**os.environ, "TERM": "xterm-256color", "HISTFILE": "/dev/null"})
        os.close(slave)
        self.output = bytearray()

    def type(self, line: str) -> None:
        os.write(self.master, line.encode() + b"\n")

    def read_until(self, pattern: bytes, timeout_s: float = LIMIT_S) -> re.Match | None:
        """Read what the terminal shows until the regular expression `pattern` matches in it."""
        deadline = time.monotonic() + timeout_s
        while (match := re.search(pattern, self.output)) is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            if select.select([self.master], [], [], min(remaining, 1.0))[0]:
                try:
                    self.output += os.read(self.master, 1 << 16)
                except OSError:  # EIO: the command and everything it started closed the terminal
                    return None
        return match

    def hang_up(self) -> None:
        os.close(self.master)
        self.master = None

    def close(self) -> None:
        if self.master is not None:
            self.hang_up()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def parent_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


@pytest.mark.parametrize("shell", [None, "bash"])
def test_closing_the_terminal_lands_the_fleet_like_ctrl_c(tmp_path, shell):
    """`formation run` as the terminal's session leader (one SIGHUP), or as a job of an interactive
    shell, as in tmux or over SSH: the shell passes its SIGHUP on, and when it exits the kernel sends
    another; one hang-up all the same."""
    if shell is not None and shutil.which(shell) is None:
        pytest.skip(f"no {shell}")
    gcs_port, vehicle_port = ports()
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "tools", "run", str(fast_scenario(tmp_path)), "--duration", "10",
               "--out", str(run_dir), "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port)]
    if shell is None:
        pty = Pty(command)
    else:
        pty = Pty([shell, "--norc", "--noprofile", "-i"])
        pty.type(shlex.join(command))
    sim_pid = run_pid = None
    try:
        started = pty.read_until(rb"vehicles started \(pid (\d+)\)")
        assert started, bytes(pty.output)
        sim_pid = int(started.group(1))
        run_pid = parent_of(sim_pid)
        assert run_pid == pty.proc.pid or shell is not None
        assert pty.read_until(b" FORMATION "), bytes(pty.output[-3000:])  # the dashboard's phase badge
        hung_up_at = time.time()
        pty.hang_up()
        assert wait_gone(run_pid, LIMIT_S), "formation run did not end after the hang-up"
        sim_gone = wait_gone(sim_pid, 5.0)
    finally:
        pty.close()
        for pid in (run_pid, sim_pid):
            if pid is not None and not wait_gone(pid, 0):
                os.kill(pid, signal.SIGKILL)
    if shell is None:  # ended by itself, as a landed run does (nothing it printed after the hang-up raised)
        assert pty.proc.returncode in (0, 128 + signal.SIGHUP), pty.proc.returncode
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["ended"] == "sighup" and summary["interrupted"] == 1 and "error" not in summary
    assert summary["mission"]["phase"] == "done", summary["mission"]
    packets = read_tlog(run_dir / "flight.tlog")  # whole to the last record
    assert packets[-1][0] > hung_up_at + 1.0  # recorded through the landing
    assert sim_gone, f"vehicle-sim (pid {sim_pid}) outlived its run"
    assert list((run_dir / "plots").glob("*.png"))  # drawn and announced after the hang-up


def test_gcs_lands_on_sighup_and_exits_129(tmp_path, read_with_mavutil):
    gcs_port, vehicle_port = ports()
    scenario = fast_scenario(tmp_path)
    vehicles = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "4", f"--spawn={SPAWN}",
                                 "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port), "--duration", "120"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gcs = None
    try:
        assert "vehicle-sim: 4 px4 vehicles" in vehicles.stdout.readline()  # up and bound
        conns = [a for k in range(4) for a in ("--connect", f"udpin:127.0.0.1:{gcs_port + k}")]
        gcs = subprocess.Popen([sys.executable, "-m", "gcs", str(scenario), "--out", str(tmp_path / "run"),
                                "--no-dashboard", *conns], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        for line in gcs.stdout:  # until the formation flies
            if "phase formation" in line:
                break
        gcs.send_signal(signal.SIGHUP)
        out, err = gcs.communicate(timeout=LIMIT_S)
    finally:
        if gcs is not None and gcs.poll() is None:
            gcs.kill()
            gcs.communicate()
        vehicles.send_signal(signal.SIGTERM)
        vehicles.communicate(timeout=10)
    assert gcs.returncode == 128 + signal.SIGHUP, err
    assert "interrupted (hang-up, SIGHUP): landing" in out and "Traceback" not in err
    logs = read_logs(tmp_path / "run", read_with_mavutil)
    assert logs.summary["ended"] == "sighup" and logs.summary["mission"]["phase"] == "done"
    assert logs.metrics_rows[-1][1] == "done"


def test_kill_9_of_formation_run_takes_its_vehicle_sim_along(tmp_path):
    gcs_port, vehicle_port = ports()
    run = subprocess.Popen([sys.executable, "-m", "tools", "run", str(fast_scenario(tmp_path)), "--duration", "30",
                            "--no-dashboard", "--no-plots", "--out", str(tmp_path / "run"),
                            "--gcs-port", str(gcs_port), "--vehicle-port", str(vehicle_port)],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim_pid = None
    try:
        for line in run.stdout:
            if sim_pid is None and (m := re.search(r"vehicles started \(pid (\d+)\)", line)):
                sim_pid = int(m.group(1))
            if "phase formation" in line:
                break
        assert sim_pid is not None and run.poll() is None, run.communicate()
        assert not wait_gone(sim_pid, 0)  # flying
        run.kill()
        run.communicate(timeout=10)
        # Its vehicles' own failsafes get the 5 s grace (they are in the air), then vehicle-sim exits.
        sim_gone = wait_gone(sim_pid, 10.0)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
        if sim_pid is not None and not wait_gone(sim_pid, 0):
            os.kill(sim_pid, signal.SIGKILL)
    assert sim_gone, f"vehicle-sim (pid {sim_pid}) outlived its formation run by more than 10 s"


def _ignore_sighup() -> None:
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup does before it execs the command


def test_nohup_keeps_vehicle_sim_and_gcs_running_through_a_hang_up(tmp_path):
    # Started under nohup, a hang-up is what the operator asked to survive: neither the simulator
    # nor the ground station may install a SIGHUP handler over the inherited SIG_IGN.
    gcs_port, vehicle_port = ports()
    vehicles = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "4", "--gcs-port", str(gcs_port),
                                 "--vehicle-port", str(vehicle_port), "--spawn", "0,2;-2,0;0,-2;2,0",
                                 "--duration", "60"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, preexec_fn=_ignore_sighup)
    gcs = None
    try:
        assert "vehicle-sim: 4 px4 vehicles" in vehicles.stdout.readline()  # up, handlers installed
        conns = [a for k in range(4) for a in ("--connect", f"udpin:127.0.0.1:{gcs_port + k}")]
        gcs = subprocess.Popen([sys.executable, "-m", "gcs", str(fast_scenario(tmp_path)), "--out", str(tmp_path / "run"),
                                "--no-dashboard", "--duration", "4", *conns], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, preexec_fn=_ignore_sighup)
        for line in gcs.stdout:
            if "phase takeoff" in line:
                break
        vehicles.send_signal(signal.SIGHUP)
        gcs.send_signal(signal.SIGHUP)
        out, err = gcs.communicate(timeout=60)  # flies its formation and lands as if nothing happened
        assert gcs.returncode == 0, out[-2000:] + err[-2000:]
        assert vehicles.poll() is None  # still serving
        summary = json.loads((tmp_path / "run" / "summary.json").read_text())
        assert summary["ended"] == "completed" and "interrupted" not in summary
    finally:
        if gcs is not None and gcs.poll() is None:
            gcs.kill()
        vehicles.terminate()
        vehicles.communicate(timeout=10)


@pytest.mark.realtime
def test_gcs_refuses_vehicles_that_are_already_flying_before_arming_anything(tmp_path):
    # Another run's vehicles still answer on our ports (a vehicle-sim left behind, hovering): the
    # ground station must stop before it arms anything, with one clear line and exit status 2.
    import time

    from pymavlink import mavutil

    from tests.helpers import free_consecutive_ports
    base = free_consecutive_ports(4)
    vehicles = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "2", "--spawn", "0,2;-2,0",
                                 "--gcs-port", str(base), "--vehicle-port", str(base + 2), "--duration", "60",
                                 "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # Someone else's ground station takes vehicle 1 off and leaves it hovering.
        other = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base}", source_system=254, source_component=190)
        other.wait_heartbeat(timeout=15)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            other.mav.heartbeat_send(6, 8, 0, 0, 4)
            other.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                                        float("nan"))  # NAV_TAKEOFF to MIS_TAKEOFF_ALT
            other.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
            hb = other.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None and hb.get_srcComponent() == 1 and hb.base_mode & 128:
                break
        else:
            pytest.fail("could not arm the stale vehicle")
        other.close()
        scenario = tmp_path / "two.toml"
        scenario.write_text('name = "two"\nduration_s = 5\n[[vehicles]]\nspawn_ne_m = [0, 2]\nbias_ne_m = [0, 2]\n'
                            'leader = true\n[[vehicles]]\nspawn_ne_m = [-2, 0]\nbias_ne_m = [-2, 0]\n')
        out = subprocess.run([sys.executable, "-m", "gcs", str(scenario), "--out", str(tmp_path / "run"),
                              "--no-dashboard", "--connect", f"udpin:127.0.0.1:{base}",
                              "--connect", f"udpin:127.0.0.1:{base + 1}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        vehicles.terminate()
        vehicles.communicate(timeout=10)
    assert out.returncode == 2, out.stdout + out.stderr
    refused = [line for line in out.stderr.splitlines() if line.startswith("gcs: refused before arming")]
    assert len(refused) == 1 and "vehicle 1 is already armed" in refused[0], out.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["ended"] == "refused" and summary["mission"]["refused"]
    parser = FrameParser()
    commands = {m.command for _, frame in read_tlog(tmp_path / "run" / "flight.tlog") for m in parser.feed(frame)
                if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255}
    assert not commands & {400, 22, 176}, commands  # no arm, takeoff or mode command went out
