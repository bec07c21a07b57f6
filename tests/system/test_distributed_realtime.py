"""Distributed mode in real time: companions on board the simulated vehicles (tools.onboard_host),
the mesh relay (tools/mesh_relay.py) and the ground station (`python -m gcs --architecture
distributed`), each its own process, over loopback UDP.

The ground station is killed (SIGKILL) mid-formation and a second one started 30 s later: the
formation must fly on without it (judged from the companions' own tlogs: their autopilots'
HEARTBEATs and the positions they broadcast) and the second station must resume supervision and
land the fleet. Ports: not the default layout's (other runs on this machine may hold those)."""
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gcs.scenario import load
from protocol.lifeline import Lifeline
from tests.helpers import free_consecutive_ports
from tests.tools.test_formation_cli import formation
from tools.companion_logs import formation_rms_m, read_companion_logs

ROOT = Path(__file__).resolve().parents[2]
N = 4
KILL_AFTER_S = 15.0  # into the formation phase
ABSENT_S = 30.0
SETTLE_S = 5.0  # the RMS "before the kill" starts this far into the formation (past the start's transient)

# paper_4_circle, spawned where the formation starts (r(0) + d_i): the error before the kill is the
# formation's steady error, not its convergence from the spawn points, so before and during the
# ground station's absence compare like with like.
SCENARIO = """
name = "distributed_gcs_kill"
duration_s = {duration}
altitude_m = 5.0
seed = 1

[law]
preset = "default"
sensing_range_m = 3.0

[reference]
type = "circle"
radius_m = 3.0
rate_rad_s = 0.1

[architecture]
mode = "distributed"

[[vehicles]]
spawn_ne_m = [0.0, 5.0]
bias_ne_m = [0.0, 2.0]
leader = true

[[vehicles]]
spawn_ne_m = [-2.0, 3.0]
bias_ne_m = [-2.0, 0.0]

[[vehicles]]
spawn_ne_m = [0.0, 1.0]
bias_ne_m = [0.0, -2.0]

[[vehicles]]
spawn_ne_m = [2.0, 3.0]
bias_ne_m = [2.0, 0.0]
"""


class Lines:
    """A child's stdout, line by line, on a thread: wait for a line without blocking the test on a read."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self.lines.append(None)
            self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seen = 0
            while True:
                for line in self.lines[seen:]:
                    if line is None:
                        raise AssertionError(f"exited before printing {text!r}:\n{''.join(self.lines[:-1])}")
                    if text in line:
                        return line
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {text!r} within {timeout_s:g} s:\n{''.join(self.lines)}")
                self._cond.wait(left)

    def text(self) -> str:
        return "".join(line for line in self.lines if line is not None)


def _gcs(scenario_file: Path, out: Path, base: int) -> subprocess.Popen:
    connects = [a for i in range(N) for a in ("--connect", f"udpin:127.0.0.1:{base + i}")]
    return subprocess.Popen([sys.executable, "-m", "gcs", str(scenario_file), "--architecture", "distributed",
                             "--out", str(out), "--no-dashboard", *connects, "--mesh",
                             f"udpout:127.0.0.1:{base + 2 * N}?bind=127.0.0.1:{base + 2 * N + 1}"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.realtime
def test_ground_station_killed_and_restarted_the_formation_flies_on(tmp_path):
    # base..+3 ground station, +4..+7 vehicles, +8 relay, +9 our mesh radio, +10.. companions, +14.. mesh radios,
    # +18.. the vehicles' onboard links
    base = free_consecutive_ports(2 * N + 2 + 3 * N)
    relay_port, companion_base, mesh_base = base + 2 * N, base + 2 * N + 2, base + 3 * N + 2
    onboard_base = base + 4 * N + 2
    duration_s = KILL_AFTER_S + ABSENT_S + 10.0
    scenario_file = tmp_path / "kill.toml"
    scenario_file.write_text(SCENARIO.format(duration=duration_s))
    scenario = load(scenario_file)
    spawn = ";".join(f"{v.spawn_ne_m[0]:g},{v.spawn_ne_m[1]:g}" for v in scenario.vehicles)
    line = Lifeline()  # relay and vehicle host die with this test, whatever happens to it
    procs = []
    try:
        relay = subprocess.Popen([sys.executable, "-m", "tools.mesh_relay", "--scenario", str(scenario_file),
                                  "--port", str(relay_port), "--stats", str(tmp_path / "mesh_relay.json"),
                                  "--lifeline-fd", str(line.child_fd)], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True, pass_fds=[line.child_fd], start_new_session=True)
        procs.append(relay)
        Lines(relay).wait_for("mesh relay listening", 20)
        host = subprocess.Popen([sys.executable, "-m", "tools.onboard_host", "--count", str(N), f"--spawn={spawn}",
                                 "--scenario", str(scenario_file), "--companion-logs", str(tmp_path / "companions"),
                                 "--gcs-port", str(base), "--vehicle-port", str(base + N),
                                 "--mesh-relay", f"127.0.0.1:{relay_port}", "--companion-port", str(companion_base),
                                 "--mesh-port", str(mesh_base), "--onboard-port", str(onboard_base),
                                 "--lifeline-fd", str(line.child_fd)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                pass_fds=[line.child_fd], start_new_session=True)
        procs.append(host)
        host_out = Lines(host)
        host_out.wait_for("formation companions", 30)
        line.started()

        first = _gcs(scenario_file, tmp_path / "gcs1", base)
        procs.append(first)
        first_out = Lines(first)
        first_out.wait_for("phase formation", 60)
        time.sleep(KILL_AFTER_S)  # the scenario: the ground station flies this long, then dies
        first.kill()
        kill_unix_s = time.time()
        first.wait(10)
        assert not (tmp_path / "gcs1" / "summary.json").exists()  # killed, not stopped
        time.sleep(ABSENT_S)  # the scenario: 30 s without a ground station
        restart_unix_s = time.time()
        second = subprocess.run([sys.executable, "-m", "gcs", str(scenario_file), "--architecture", "distributed",
                                 "--out", str(tmp_path / "gcs2"), "--no-dashboard",
                                 *[a for i in range(N) for a in ("--connect", f"udpin:127.0.0.1:{base + i}")],
                                 "--mesh", f"udpout:127.0.0.1:{relay_port}?bind=127.0.0.1:{relay_port + 1}"],
                                cwd=ROOT, capture_output=True, text=True, timeout=90)
        assert second.returncode == 0, second.stdout + second.stderr
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        line.cut()

    summary = json.loads((tmp_path / "gcs2" / "summary.json").read_text())
    assert summary["architecture"] == "distributed"
    assert summary["ended"] == "completed", summary["formation"]["verdict"]
    resumed = summary["resumed"]
    assert resumed is not None and KILL_AFTER_S + ABSENT_S < resumed["at_formation_t_s"] < duration_s - 2
    assert summary["formation"]["counted_from_t_s"] == pytest.approx(resumed["at_formation_t_s"], abs=0.2)
    # Membership shares are of the supervised stretch, which ran to the formation's end.
    assert summary["formation"]["phase_s"] == pytest.approx(duration_s - resumed["at_formation_t_s"], abs=0.5)
    assert summary["distributed"]["resumed_at_s"] is not None
    assert summary["convergence_time_s"] is None  # it never saw the formation converge: not 0 s
    assert summary["mission"]["phase"] == "done"

    logs = read_companion_logs(tmp_path / "companions", scenario)
    assert sorted(logs) == [1, 2, 3, 4]
    starts = [log.start_unix_s for log in logs.values()]
    assert max(starts) - min(starts) < 0.01  # one t = 0 for all: the UNIX instant the first station named
    start = starts[0]
    assert start < kill_unix_s - KILL_AFTER_S + 1.0
    for log in logs.values():
        ok, why = log.offboard_armed(start + 0.5, restart_unix_s + 1.0)  # 0.5 s: the start command's round trip
        assert ok, why
    before = formation_rms_m(logs, scenario, start + SETTLE_S, kill_unix_s)
    during = formation_rms_m(logs, scenario, kill_unix_s, restart_unix_s)
    print(f"formation RMS from the companions' tlogs: {before:.3f} m before the kill, {during:.3f} m without "
          f"a ground station")
    # Not worse by more than 10 %. (Better is allowed: 5 s windows of this flight differ by about
    # +-10 % anyway, and without a ground station process the machine has more time for the vehicles.)
    assert during <= 1.10 * before, (before, during)


@pytest.mark.realtime
def test_formation_run_flies_distributed_from_the_cli(tmp_path):
    base = free_consecutive_ports(2 * N)
    mesh = free_consecutive_ports(2 + 2 * N, base + 2 * N)
    out = formation("run", "--architecture", "distributed", "--duration", "10", "--no-dashboard", "--no-plots",
                    "--out", str(tmp_path), "--gcs-port", str(base), "--vehicle-port", str(base + N),
                    "--mesh-port", str(mesh), timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "with a formation companion each" in out.stdout and "phase done: all landed" in out.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["architecture"] == "distributed" and summary["ended"] == "completed"
    onboard = summary["distributed"]
    assert all(c["start_acked"] for c in onboard["companions"])
    # The onboard side's own accounts, from their processes: every companion flew the law, the relay carried it.
    assert [c["sysid"] for c in onboard["companions_onboard"]] == [1, 2, 3, 4]
    assert all(c["setpoints_sent"] > 5 * 20 for c in onboard["companions_onboard"])  # 10 s at the setpoint rate
    assert onboard["mesh_relay"]["sent"] > 0 and onboard["mesh_relay"]["listen"] == f"127.0.0.1:{mesh}"
    for sysid in (1, 2, 3, 4):
        assert (tmp_path / "companions" / f"{sysid}.tlog").stat().st_size > 10000
