"""The ground station against ArduPilot-profile vehicles as ArduCopter really behaves: nothing
streamed until asked, a gimbal's HEARTBEAT forwarded under each vehicle's sysid, and no setpoint
before the GUIDED takeoff's climb is done (a position target replaces the takeoff, and while landed
one keeps ArduCopter on the ground). Over the in-memory network and over TCP, SITL's port layout."""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from gcs.scenario import load
from protocol.codec import FrameParser
from protocol.recording import read_tlog
from tests.helpers import free_consecutive_ports
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parent.parent
SET_POSITION_TARGET_LOCAL_NED, LOCAL_POSITION_NED, COMMAND_ACK, COMMAND_LONG = 84, 32, 77, 76
NAV_TAKEOFF, SET_MESSAGE_INTERVAL = 22, 511


def _ardupilot(duration_s: float, components=("gimbal",)):
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=duration_s)
    return scenario.with_overrides(mission=replace(scenario.mission, autopilot="ardupilot", components=components))


def _first_setpoint_and_climb(tlog: Path, altitude_m: float) -> dict[int, tuple[float, float, float]]:
    """Per sysid: (takeoff accepted, first at altitude, first setpoint sent), tlog times."""
    parser = FrameParser()
    accepted, at_altitude, first_setpoint = {}, {}, {}
    for t, frame in read_tlog(tlog):
        for m in parser.feed(frame):
            msg_id, src = m.get_msgId(), m.get_srcSystem()
            if msg_id == SET_POSITION_TARGET_LOCAL_NED and src == 255:
                first_setpoint.setdefault(m.target_system, t)
            elif msg_id == COMMAND_ACK and m.command == NAV_TAKEOFF and m.result == 0 and m.get_srcComponent() == 1:
                accepted.setdefault(src, t)
            elif msg_id == LOCAL_POSITION_NED and m.z <= -(altitude_m - 0.3) and m.get_srcComponent() == 1:
                at_altitude.setdefault(src, t)
    return {s: (accepted.get(s), at_altitude.get(s), first_setpoint.get(s)) for s in first_setpoint}


def _streamed_only_once_asked(tlog: Path) -> dict[int, tuple[int, int]]:
    """Per sysid: the tlog positions (packet index, in the order the station sent and received) of
    the first SET_MESSAGE_INTERVAL the station sent it and of its first LOCAL_POSITION_NED."""
    parser = FrameParser()
    asked, first_position = {}, {}
    for k, (_, frame) in enumerate(read_tlog(tlog)):
        for m in parser.feed(frame):
            if m.get_msgId() == COMMAND_LONG and m.command == SET_MESSAGE_INTERVAL and m.get_srcSystem() == 255:
                asked.setdefault(m.target_system, k)
            elif m.get_msgId() == LOCAL_POSITION_NED:
                first_position.setdefault(m.get_srcSystem(), k)
    return {s: (asked.get(s), first_position[s]) for s in first_position}


def test_ardupilot_fleet_with_gimbals_on_the_virtual_clock(tmp_path):
    result = run_batch(_ardupilot(20.0), tmp_path)
    s = result.summary
    assert s["ended"] == "completed" and s["formation"]["flown"], (s["mission"], s["formation"])
    for v in s["vehicles"]:
        assert [c["type"] for c in v["components"]] == ["GIMBAL"]
        assert any("GUIDED" in text for _, text in s["mission"]["vehicles"][str(v["sysid"])])
    # ArduCopter's stream rates are zero until asked: nothing before the station's request.
    for sysid, (asked, first_position) in _streamed_only_once_asked(tmp_path / "flight.tlog").items():
        assert asked is not None and asked < first_position, sysid
    order = _first_setpoint_and_climb(tmp_path / "flight.tlog", 5.0)
    assert sorted(order) == [1, 2, 3, 4]
    for sysid, (takeoff_ok, at_altitude, first_setpoint) in order.items():
        # Setpoints only once the takeoff climb is done: earlier they would cancel it.
        assert takeoff_ok is not None and at_altitude is not None and first_setpoint is not None, sysid
        assert takeoff_ok < at_altitude <= first_setpoint, (sysid, takeoff_ok, at_altitude, first_setpoint)


@pytest.mark.realtime
def test_gcs_flies_four_ardupilot_vehicles_over_tcp_with_gimbals(tmp_path):
    base = free_consecutive_ports(40, first=46000)  # 5760 + 10 i moved up: ports base, base + 10, ...
    spawn = ";".join(f"{v.spawn_ne_m[0]:g},{v.spawn_ne_m[1]:g}" for v in load("scenarios/paper_4_circle.toml").vehicles)
    vehicles = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--count", "4", "--autopilot", "ardupilot",
                                 "--tcp", "--tcp-port", str(base), "--components", "gimbal", "--spawn", spawn,
                                 "--duration", "150", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    try:
        # The ground station may start before the vehicles serve their ports: it keeps connecting.
        connects = [arg for k in range(4) for arg in ("--connect", f"tcp:127.0.0.1:{base + 10 * k}")]
        gcs = subprocess.run([sys.executable, "-m", "gcs", "scenarios/paper_4_circle.toml", "--duration", "20",
                              "--out", str(tmp_path), "--no-dashboard", *connects], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
    finally:
        vehicles.terminate()
        vehicles.communicate(timeout=10)
    assert gcs.returncode == 0, gcs.stdout[-3000:] + gcs.stderr[-3000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ended"] == "completed" and summary["formation"]["flown"]
    assert summary["formation"]["fleet_in_formation_s"] == pytest.approx(20.0, abs=0.5)
    for v in summary["vehicles"]:
        assert [(c["compid"], c["type"]) for c in v["components"]] == [(154, "GIMBAL")]
    for sysid, (takeoff_ok, at_altitude, first_setpoint) in _first_setpoint_and_climb(tmp_path / "flight.tlog",
                                                                                       5.0).items():
        assert takeoff_ok < at_altitude <= first_setpoint, sysid
    streams = _streamed_only_once_asked(tmp_path / "flight.tlog")
    assert sorted(streams) == [1, 2, 3, 4] and all(asked < first for asked, first in streams.values())
