"""The ground station against ArduPilot-profile vehicles as ArduCopter really behaves: nothing
streamed until asked, a gimbal's HEARTBEAT forwarded under each vehicle's sysid, and no setpoint
before the GUIDED takeoff's climb is done (a position target replaces the takeoff, and while landed
one keeps ArduCopter on the ground). Over the in-memory network and over TCP, SITL's port layout."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path


from gcs.scenario import load
from protocol.codec import FrameParser
from protocol.recording import read_tlog
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]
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
