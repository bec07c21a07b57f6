"""Nothing lost (issue 9 part 4): however the ground station ends — SIGTERM, SIGINT, an exception
mid-flight, a disk that fills up — its logs are closed completely and summary.json says how it
ended; too little space is refused before any vehicle is armed.

The realtime tests run `python -m vehicle_sim` and `python -m gcs` as processes over loopback UDP
(4 vehicles, low and fast flights) and read what they leave back: the .tlog with pymavlink's
mavutil and with our own reader, metrics.csv row by row, summary.json."""
import csv
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import pytest

from gcs.rundir import RunDirError, check_free_space, estimate_log_bytes
from gcs.runlog import VEHICLE_COLUMNS
from gcs.scenario import load
from protocol.recording import read_tlog
from tests.helpers import free_consecutive_ports
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]
FAST = {"MPC_LAND_SPEED": 2.5, "MPC_TKO_SPEED": 3.0, "COM_DISARM_LAND": 0.5}
LIMIT_S = 40.0  # wall-clock bound on any one wait


def scenario_file(tmp_path: Path, extra: str = "") -> Path:
    text = (ROOT / "scenarios" / "paper_4_circle.toml").read_text()
    text = text.replace("altitude_m = 5.0", "altitude_m = 2.5").replace("duration_s = 180", "duration_s = 60")
    path = tmp_path / "scenario.toml"
    path.write_text(text + "\n" + extra)
    return path


class Flight:
    """vehicle-sim and gcs processes for one scenario, on free loopback ports."""

    def __init__(self, tmp_path: Path, extra_toml: str = "", out: Path | None = None) -> None:
        self.scenario_path = scenario_file(tmp_path, extra_toml)
        scenario = load(self.scenario_path)
        self.out = out or tmp_path / "run"
        gcs_port = free_consecutive_ports(8)
        spawn = ";".join(f"{v.spawn_ne_m[0]},{v.spawn_ne_m[1]}" for v in scenario.vehicles)
        params = [a for k, v in FAST.items() for a in ("--param", f"{k}={v}")]
        self.vehicles = subprocess.Popen(
            [sys.executable, "-m", "vehicle_sim", "--count", "4", "--spawn", spawn, "--gcs-port", str(gcs_port),
             "--vehicle-port", str(gcs_port + 4), "--components", "camera,companion", "--duration", "120", *params],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert "vehicle-sim: 4 px4 vehicles" in self.vehicles.stdout.readline()  # up and bound
        conns = [a for k in range(4) for a in ("--connect", f"udpin:127.0.0.1:{gcs_port + k}")]
        self.gcs = subprocess.Popen([sys.executable, "-m", "gcs", str(self.scenario_path), "--out", str(self.out),
                                     "--no-dashboard", *conns], cwd=ROOT, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)

    def wait_for_formation_rows(self) -> None:
        """Until metrics.csv (flushed about once a second) holds formation-phase rows."""
        metrics = self.out / "metrics.csv"
        deadline = time.monotonic() + LIMIT_S
        while time.monotonic() < deadline and self.gcs.poll() is None:
            if metrics.exists() and ",formation," in metrics.read_text():
                return
            time.sleep(0.1)
        self.close()
        pytest.fail(f"no formation rows in {metrics}: gcs {self.gcs.returncode}, {self.gcs.communicate()}")

    def finish(self) -> tuple[int, str, str]:
        out, err = self.gcs.communicate(timeout=LIMIT_S)
        return self.gcs.returncode, out, err

    def close(self) -> None:
        if self.gcs.poll() is None:
            self.gcs.kill()
            self.gcs.communicate()
        self.vehicles.send_signal(signal.SIGTERM)  # the simulator ends on SIGTERM like on Ctrl-C
        _, err = self.vehicles.communicate(timeout=10)
        assert self.vehicles.returncode == 0 and "Traceback" not in err, err


Logs = namedtuple("Logs", "packets last_tlog_s summary metrics_rows")


def read_logs(run_dir: Path, read_with_mavutil, min_packets: int = 100) -> Logs:
    packets = read_tlog(run_dir / "flight.tlog")  # raises on any cut record
    msgs = read_with_mavutil(run_dir / "flight.tlog")
    assert len(msgs) == len(packets) >= min_packets
    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]  # every packet whole, CRC right
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == VEHICLE_COLUMNS
    assert all(len(r) == len(VEHICLE_COLUMNS) for r in rows[1:]), rows[-1]  # the last row is complete
    summary = json.loads((run_dir / "summary.json").read_text())
    return Logs(packets, packets[-1][0], summary, rows[1:])


@pytest.mark.realtime
def test_sigterm_lands_then_closes_every_log(tmp_path, read_with_mavutil):
    flight = Flight(tmp_path)
    try:
        flight.wait_for_formation_rows()
        killed_at = time.time()
        flight.gcs.send_signal(signal.SIGTERM)
        rc, out, err = flight.finish()
        ended_at = time.time()
    finally:
        flight.close()
    assert rc == 128 + signal.SIGTERM, err
    assert "interrupted (SIGTERM): landing" in out and "Traceback" not in err
    logs = read_logs(flight.out, read_with_mavutil)
    assert logs.summary["ended"] == "sigterm" and logs.summary["mission"]["phase"] == "done"
    assert killed_at < logs.last_tlog_s <= ended_at  # recorded up to the end: the landing is in it
    assert logs.metrics_rows[-1][1] == "done" and logs.metrics_rows[-1][VEHICLE_COLUMNS.index("armed")] == "0"


@pytest.mark.realtime
def test_second_sigint_stops_at_once_and_the_logs_are_whole(tmp_path, read_with_mavutil):
    flight = Flight(tmp_path)
    try:
        flight.wait_for_formation_rows()
        flight.gcs.send_signal(signal.SIGINT)
        for line in flight.gcs.stdout:  # the first one is taken (two at once would arrive as one)
            if "interrupted (Ctrl-C): landing" in line:
                break
        killed_at = time.time()
        flight.gcs.send_signal(signal.SIGINT)
        rc, out, err = flight.finish()
    finally:
        flight.close()
    assert rc == 128 + signal.SIGINT and "Traceback" not in err, err
    logs = read_logs(flight.out, read_with_mavutil)
    assert logs.summary["ended"] == "sigint" and logs.summary["interrupted"] == 2
    assert abs(logs.last_tlog_s - killed_at) < 1.0  # the tlog goes up to the stop, not a buffer short
    assert logs.summary["mission"]["phase"] == "landing"


@pytest.mark.realtime
def test_an_exception_mid_flight_ends_the_run_with_its_logs_closed(tmp_path, read_with_mavutil):
    # A link plug-in (user code) that raises 9 s into the run, inside the station's send path.
    extra = '[links.default.uplink]\nmodel = "tests.faulty_link:RaisesAfter"\nafter_s = 9.0\n'
    flight = Flight(tmp_path, extra)
    try:
        rc, out, err = flight.finish()
        ended_at = time.time()
    finally:
        flight.close()
    assert rc == 4, (out, err)
    assert "gcs: unexpected error; logs closed in" in err and "faulty_link plug-in: broken at" in err
    logs = read_logs(flight.out, read_with_mavutil)
    assert logs.summary["ended"] == "error" and "faulty_link plug-in" in logs.summary["error"]
    assert any(r[1] == "formation" for r in logs.metrics_rows)  # it failed in flight
    assert ended_at - 5.0 < logs.last_tlog_s <= ended_at


@pytest.mark.realtime
def test_a_log_that_cannot_be_written_ends_the_run_with_a_clear_message(tmp_path, read_with_mavutil):
    """The first flush (after ~1 s, before takeoff) fails: the run ends at once, exit 3, the other logs
    whole. (Landing a fleet in flight on such a failure: the virtual-clock test below.)"""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.symlink("/dev/full", run_dir / "formation.csv")  # the kernel answers every flush with ENOSPC
    flight = Flight(tmp_path, out=run_dir)
    try:
        rc, out, err = flight.finish()
    finally:
        flight.close()
    assert rc == 3, (out, err)
    assert f"gcs: cannot write {run_dir / 'formation.csv'}: No space left on device (errno 28); landing" in err
    assert "Traceback" not in err
    logs = read_logs(run_dir, read_with_mavutil, min_packets=1)
    assert logs.summary["ended"] == "log_error" and logs.summary["mission"]["phase"] == "done"
    assert logs.summary["mission"]["events"][-1][1] == "phase done: cannot write formation.csv: No space left on device"
    assert logs.summary["log_errors"][0]["log"] == "formation.csv"
    assert logs.summary["log_errors"][0]["errno"] == errno.ENOSPC
    assert all(r[VEHICLE_COLUMNS.index("armed")] == "0" for r in logs.metrics_rows)  # never armed


def test_disk_full_mid_flight_on_the_virtual_clock_lands_and_keeps_the_other_logs(tmp_path, read_with_mavutil):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    os.symlink("/dev/full", run_dir / "flight.tlog")  # its 1 MB buffer first fails ~45 s into the formation
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=80.0, altitude_m=2.5,
                                                                    vehicle_params=FAST)
    result = run_batch(scenario, run_dir)
    summary = result.summary
    assert summary["ended"] == "log_error"
    assert summary["log_errors"] == [{"log": "flight.tlog", "errno": errno.ENOSPC, "error": "No space left on device",
                                      "dropped_writes": summary["log_errors"][0]["dropped_writes"]}]
    landing = [text for _, text in summary["mission"]["events"] if text.startswith("phase landing")]
    assert landing == ["phase landing: cannot write flight.tlog: No space left on device"]
    assert summary["duration_s"] < 80.0  # cut short by the failure, in formation flight
    assert all(not ap.armed and ap.on_ground for ap in result.host.autopilots)
    assert json.loads((run_dir / "summary.json").read_text())["ended"] == "log_error"
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert all(len(r) == len(VEHICLE_COLUMNS) for r in rows) and rows[-1][1] == "done"


# ------------------------------------------------------------------ free space, before flight
DiskUsage = namedtuple("DiskUsage", "total used free")


def test_too_little_free_space_is_refused_with_the_numbers(tmp_path):
    scenario = load("scenarios/paper_4_circle.toml")
    needed, longest_s = estimate_log_bytes(scenario)
    assert check_free_space(tmp_path, scenario, disk_usage=lambda p: DiskUsage(0, 0, needed)) == needed
    with pytest.raises(RunDirError) as info:
        check_free_space(tmp_path, scenario, pcap=True, disk_usage=lambda p: DiskUsage(0, 0, needed))
    text = str(info.value)
    assert str(tmp_path) in text and f"{needed / 1e6:.1f} MB free" in text and "flight.pcap" in text
    assert f"over up to {longest_s:g} s" in text
    # The estimate covers what a run actually writes (measured: a short batch run's files).
    short = scenario.with_overrides(duration_s=20.0)
    run_batch(short, tmp_path / "run")
    written = sum(f.stat().st_size for f in (tmp_path / "run").iterdir())
    est, span_s = estimate_log_bytes(short)
    flown_s = json.loads((tmp_path / "run" / "summary.json").read_text())["duration_s"] + 20.0
    assert written / flown_s < est / span_s < 3 * written / flown_s  # per second: above, but not absurdly


@pytest.fixture
def small_tmpfs(tmp_path):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=True)


def test_gcs_refuses_a_nearly_full_disk_before_opening_any_link(small_tmpfs):
    out = small_tmpfs / "run"
    r = subprocess.run([sys.executable, "-m", "gcs", "scenarios/paper_4_circle.toml", "--out", str(out),
                        "--no-dashboard"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r
    assert f"gcs: run directory {out}: " in r.stderr and "MB free, but the logs" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (out / "flight.tlog").exists()  # refused before anything was opened, let alone armed


def test_a_tlog_on_a_disk_that_fills_up_keeps_only_whole_records(small_tmpfs):
    """A real full file system (a 2 MB tmpfs): the write that fails leaves a partial record; closing
    through the guard trims it, so the tlog still reads to its last byte."""
    from gcs.logguard import LogGuard
    from protocol.codec import mavlink
    from protocol.recording import TlogWriter, trim_tlog
    from tests.helpers import Sender

    failures = []
    guard = LogGuard(lambda name, exc: failures.append((name, exc.errno)))
    tlog = guard.wrap("flight.tlog", TlogWriter(small_tmpfs / "flight.tlog"), trim_tlog)
    sender = Sender(1, 1)
    packets = 0
    while not failures and packets < 200_000:
        msg = mavlink.MAVLink_local_position_ned_message(packets, 1.0, 2.0, -5.0, 0.1, 0.2, 0.0)
        tlog.write(1.8e9 + packets * 0.02, sender.pack(msg))
        packets += 1
    tlog.close()
    assert failures == [("flight.tlog", errno.ENOSPC)]
    records = read_tlog(small_tmpfs / "flight.tlog")  # would raise on a cut record
    assert 10_000 < len(records) < packets
    assert guard.report()[0]["error"] == "No space left on device"


def test_trim_tlog_cuts_only_a_partial_last_record(tmp_path):
    from protocol.codec import mavlink
    from protocol.recording import TlogWriter, trim_tlog
    from tests.helpers import Sender

    path = tmp_path / "cut.tlog"
    sender = Sender(1, 1)
    with TlogWriter(path) as tlog:
        for k in range(3):
            tlog.write(1.8e9 + k, sender.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))
    whole = path.stat().st_size
    assert trim_tlog(path) == 0 and path.stat().st_size == whole
    os.truncate(path, whole - 5)  # the disk took only part of the last record
    assert trim_tlog(path) == whole // 3 - 5
    assert len(read_tlog(path)) == 2
    assert trim_tlog("/dev/full") == 0  # devices are left alone
