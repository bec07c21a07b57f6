"""What the formation companions' own tlogs say about a distributed flight (RUN_DIR/companions/<sysid>.tlog,
written by tools/onboard.py): independent of the ground station, so it covers the time the ground
station was gone.

    logs = read_companion_logs(run_dir / "companions", scenario)
    logs[sysid].start_unix_s                 # the formation's t = 0 (from its FORM_T reports)
    logs[sysid].autopilot                    # (t_unix_s, custom_mode, armed) of its autopilot's HEARTBEATs
    logs[sysid].positions                    # (t_unix_s, north_m, east_m) it broadcast (GLOBAL_POSITION_INT)
    formation_rms_m(logs, scenario, t0, t1)  # RMS of |p_i(t) - (r(t) + d_i(t))| over [t0, t1) UNIX s

Every frame a companion sent or heard is in its tlog with the time it was sent or received; a
companion's own frames are told apart by its sysid and compid 191.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gcs.companion import COMPID
from gcs.scenario import Scenario
from protocol import modes
from protocol.codec import mavlink
from protocol.recording import read_tlog


@dataclass
class CompanionLog:
    sysid: int
    start_unix_s: float | None = None
    autopilot: list[tuple[float, int, bool]] = field(default_factory=list)
    positions: list[tuple[float, float, float]] = field(default_factory=list)
    commands_heard: list[tuple[float, int]] = field(default_factory=list)  # (t, MAV_CMD) to us from the ground station

    def offboard_armed(self, t0_unix_s: float, t1_unix_s: float) -> tuple[bool, str]:
        """Whether every autopilot HEARTBEAT in [t0, t1) says armed in OFFBOARD, with none missing
        for more than 2 s; and the first exception, in words."""
        beats = [b for b in self.autopilot if t0_unix_s <= b[0] < t1_unix_s]
        if not beats:
            return False, f"vehicle {self.sysid}: no autopilot HEARTBEAT between {t0_unix_s:.1f} and {t1_unix_s:.1f}"
        times = [t0_unix_s] + [b[0] for b in beats] + [t1_unix_s]
        gap = max(b - a for a, b in zip(times, times[1:]))
        if gap > 2.0:
            return False, f"vehicle {self.sysid}: {gap:.1f} s without an autopilot HEARTBEAT"
        for t, custom_mode, armed in beats:
            main_mode, _ = modes.px4_decode(custom_mode)
            if main_mode != modes.PX4_OFFBOARD or not armed:
                return False, (f"vehicle {self.sysid} at {t - t0_unix_s:.1f} s: main mode {main_mode}, "
                               f"{'armed' if armed else 'disarmed'}")
        return True, ""


def read_companion_log(path: str | Path, sysid: int, scenario: Scenario) -> CompanionLog:
    log = CompanionLog(sysid)
    codec = mavlink.MAVLink(None)
    starts = []
    geo = scenario.geo_origin
    for t, packet in read_tlog(path):
        try:
            m = codec.decode(bytearray(packet))
        except mavlink.MAVError:
            continue
        h = m.get_header()
        name = m.get_type()
        own = h.srcSystem == sysid and h.srcComponent == COMPID
        if name == "HEARTBEAT" and h.srcSystem == sysid and h.srcComponent == mavlink.MAV_COMP_ID_AUTOPILOT1:
            log.autopilot.append((t, m.custom_mode, bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)))
        elif own and name == "GLOBAL_POSITION_INT":
            north, east, _ = geo.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
            log.positions.append((t, north, east))
        elif own and name == "NAMED_VALUE_FLOAT":
            label = m.name if isinstance(m.name, str) else m.name.decode(errors="replace")
            if label.rstrip("\0") == "FORM_T" and math.isfinite(m.value):
                starts.append(t - m.value)
        elif name in ("COMMAND_INT", "COMMAND_LONG") and m.target_system == sysid and h.srcComponent != COMPID:
            log.commands_heard.append((t, m.command))
    if starts:
        log.start_unix_s = float(np.median(starts))
    return log


def read_companion_logs(directory: str | Path, scenario: Scenario) -> dict[int, CompanionLog]:
    directory = Path(directory)
    return {v.sysid: read_companion_log(directory / f"{v.sysid}.tlog", v.sysid, scenario)
            for v in scenario.vehicles if (directory / f"{v.sysid}.tlog").exists()}


def formation_errors_m(logs: dict[int, CompanionLog], scenario: Scenario, t0_unix_s: float,
                       t1_unix_s: float) -> np.ndarray:
    """Every broadcast position's distance from its place in the formation, r(t) + d_i(t), over
    [t0, t1) (UNIX s); t from each companion's own formation start."""
    reference, biases = scenario.reference(), scenario.bias_schedule()
    out = []
    for k, v in enumerate(scenario.vehicles):
        log = logs.get(v.sysid)
        if log is None or log.start_unix_s is None:
            continue
        rows = np.array([p for p in log.positions if t0_unix_s <= p[0] < t1_unix_s]).reshape(-1, 3)
        if not len(rows):
            continue
        t = rows[:, 0] - log.start_unix_s
        r, _ = reference.at(t)
        d, _ = biases.at(t)
        r = np.asarray(r, float).reshape(len(t), 2)
        d_k = np.asarray(d, float)[..., k, :] if np.ndim(d) == 3 else np.broadcast_to(np.asarray(d)[k], (len(t), 2))
        out.append(np.hypot(rows[:, 1] - r[:, 0] - d_k[:, 0], rows[:, 2] - r[:, 1] - d_k[:, 1]))
    return np.concatenate(out) if out else np.array([])


def formation_rms_m(logs: dict[int, CompanionLog], scenario: Scenario, t0_unix_s: float, t1_unix_s: float) -> float:
    errors = formation_errors_m(logs, scenario, t0_unix_s, t1_unix_s)
    return float(np.sqrt(np.mean(errors ** 2))) if len(errors) else math.nan
