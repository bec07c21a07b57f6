"""Run directories: `runs/<scenario>-<UTC time>/` with the tlog, metrics, summary and plots.

Created and checked for writing before any flight, so a full disk or a read-only place is a clear
error up front, not a crash mid-flight."""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Callable

from protocol.atomicfile import write_json


class RunDirError(OSError):
    pass


def make_run_dir(out: str | Path | None, scenario_name: str, base: str | Path = "runs",
                 now_unix_s: float | None = None) -> Path:
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now_unix_s if now_unix_s is not None else time.time()))
        out = Path(base) / f"{scenario_name}-{stamp}"
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        with open(probe, "wb") as f:
            f.write(b"\0" * 65536)  # a little space, so "disk full" shows now
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
    except OSError as exc:
        raise RunDirError(f"run directory {path}: cannot write there ({exc.strerror or exc})") from None
    return path


def write_resolved_scenario(run_dir: Path, resolved: dict) -> None:
    write_json(run_dir / "scenario.json", resolved)


# Bytes the logs take, measured on simulated runs (tlog ~55 B per record with its timestamp; pcap
# ~2x that with the Ethernet/IP/UDP framing; one metrics.csv row ~100 B per vehicle per cycle).
TLOG_RECORD_BYTES = 55
PCAP_RECORD_BYTES = 110
OTHER_MESSAGES_HZ = 8.0  # heartbeats, status, global position, timesync, acks... per vehicle
METRICS_ROW_BYTES = 100
FORMATION_ROW_BYTES = 60
SPACE_MARGIN = 1.25


def estimate_log_bytes(scenario, pcap: bool = False) -> tuple[int, float]:
    """(bytes, seconds): what the run's logs need at most, if it runs to its longest (every
    phase's timeout plus the formation phase)."""
    m, r = scenario.mission, scenario.rates
    longest_s = m.wait_timeout_s + m.takeoff_timeout_s + scenario.duration_s + m.land_timeout_s
    records_hz = scenario.n * (r.position_hz + r.attitude_hz + r.setpoint_hz + OTHER_MESSAGES_HZ)
    per_s = records_hz * (TLOG_RECORD_BYTES + (PCAP_RECORD_BYTES if pcap else 0))
    per_s += r.setpoint_hz * (scenario.n * METRICS_ROW_BYTES + FORMATION_ROW_BYTES)
    return int(per_s * longest_s * SPACE_MARGIN) + 1_000_000, longest_s


def check_free_space(path: Path, scenario, pcap: bool = False,
                     disk_usage: Callable[[str], object] = shutil.disk_usage) -> int:
    """Refuse to start (RunDirError naming the directory and the numbers) when the run directory's
    file system has less room than the run's logs need; returns the estimate in bytes."""
    needed, longest_s = estimate_log_bytes(scenario, pcap)
    try:
        free = disk_usage(str(path)).free
    except OSError as exc:
        raise RunDirError(f"run directory {path}: cannot tell the free space ({exc.strerror or exc})") from None
    if free < needed:
        logs = "flight.tlog, " + ("flight.pcap, " if pcap else "") + "metrics.csv, formation.csv"
        raise RunDirError(
            f"run directory {path}: {free / 1e6:.1f} MB free, but the logs ({logs}) of {scenario.n} vehicles "
            f"over up to {longest_s:g} s need about {needed / 1e6:.1f} MB; free some space or choose another "
            f"--out")
    return needed
