"""Other components on a vehicle's system id (cameras, gimbals, companion computers) and other
ground stations: the ground station takes a vehicle's mode, armed state, profile, liveness and
telemetry from its autopilot alone, keeps the rest as components, and flies with them around."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gcs.fleet import MAX_COMPONENTS, Fleet
from gcs.scenario import ScenarioError, from_dict, load
from protocol import modes
from protocol.clock import VirtualScheduler
from protocol.codec import FrameParser, mavlink
from protocol.components import is_autopilot, parse_kinds, type_name
from protocol.recording import read_tlog
from tests.helpers import Sender
from tools.batch import run_batch
from vehicle_sim.components import SimComponent

ROOT = Path(__file__).resolve().parents[2]
AUTOPILOT_ADDR = ("127.0.0.1", 14580)
PX4_OFFBOARD = modes.px4_custom_mode(modes.PX4_OFFBOARD)
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _heartbeat(mav_type, autopilot, base_mode=0, custom_mode=0):
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, mavlink.MAV_STATE_ACTIVE, 3)


class Feed:
    """Real MAVLink bytes from several components into a Fleet, as its link delivers them."""

    def __init__(self) -> None:
        self.sched = VirtualScheduler()
        self.fleet = Fleet(self.sched)
        self.parsers: dict = {}
        self.senders: dict = {}

    def send(self, sysid, compid, msg, address=AUTOPILOT_ADDR) -> None:
        sender = self.senders.setdefault((sysid, compid), Sender(sysid, compid))
        parser = self.parsers.setdefault(address, FrameParser())
        self.fleet.handle(parser.feed(sender.pack(msg)), address, None)

    def autopilot_armed_offboard(self, sysid=1):
        self.send(sysid, 1, _heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, ARMED, PX4_OFFBOARD))


def test_is_autopilot_follows_the_autopilot_field_and_the_component_types():
    assert is_autopilot(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert is_autopilot(mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert not is_autopilot(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID)
    assert not is_autopilot(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID)  # the spec's rule
    # Component types are never autopilots, even when they copy the flight controller's autopilot field.
    assert not is_autopilot(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert not is_autopilot(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_PX4)
    assert not is_autopilot(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)
    assert type_name(mavlink.MAV_TYPE_CAMERA) == "CAMERA" and type_name(250) == "MAV_TYPE(250)"


def test_a_camera_heartbeat_does_not_overwrite_the_vehicle():
    # The defect: a camera's HEARTBEAT (MAV_TYPE_CAMERA, MAV_AUTOPILOT_INVALID, base_mode 0) made the
    # vehicle read "MODE(0), disarmed" and dropped it out of the formation.
    feed = Feed()
    feed.autopilot_armed_offboard()
    feed.send(1, 100, _heartbeat(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID))
    track = feed.fleet.vehicles[1]
    assert track.armed and track.mode == "OFFBOARD" and track.profile == "px4" and track.component_id == 1
    camera = track.components[100]
    assert camera.kind == "CAMERA" and camera.heartbeats == 1 and camera.address == AUTOPILOT_ADDR
    feed.send(1, 100, _heartbeat(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID))
    assert track.components[100].heartbeats == 2 and track.armed and track.mode == "OFFBOARD"


def test_a_component_heard_first_is_not_a_vehicle_and_joins_its_system_later():
    feed = Feed()
    feed.send(3, 154, _heartbeat(mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_AUTOPILOT_INVALID))
    feed.send(3, 154, mavlink.MAVLink_local_position_ned_message(10, 1.0, 2.0, 3.0, 0, 0, 0))
    assert feed.fleet.vehicles == {}
    assert [(c.system_id, c.component_id) for c in feed.fleet.other_components()] == [(3, 154)]
    feed.autopilot_armed_offboard(3)
    assert feed.fleet.vehicles[3].components[154].kind == "GIMBAL"
    assert feed.fleet.other_components() == []


def test_telemetry_statustext_and_liveness_come_from_the_autopilot_only():
    feed = Feed()
    feed.autopilot_armed_offboard()
    feed.send(1, 1, mavlink.MAVLink_local_position_ned_message(100, 1.0, 2.0, -5.0, 0.1, 0.2, 0.0))
    heard = feed.fleet.vehicles[1].last_heard_s
    feed.sched.run_for(2.0)
    # A companion computer reporting an odometry-like position under the vehicle's sysid, and a text.
    feed.send(1, 191, mavlink.MAVLink_local_position_ned_message(200, 50.0, 50.0, -1.0, 0, 0, 0))
    feed.send(1, 191, mavlink.MAVLink_statustext_message(2, b"failsafe: companion lost VIO"))
    track = feed.fleet.vehicles[1]
    assert track.position_local_ned_m == (1.0, 2.0, -5.0) and track.statustexts_received == 0
    assert track.last_heard_s == heard  # a component's traffic is not the autopilot being alive


def test_a_component_on_another_address_is_not_a_duplicate_sysid_and_binds_nothing():
    feed = Feed()
    feed.autopilot_armed_offboard()
    companion_addr = ("127.0.0.1", 40191)  # a companion computer talking to the ground station directly
    feed.send(1, 191, _heartbeat(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID),
              address=companion_addr)
    track = feed.fleet.vehicles[1]
    assert track.address == AUTOPILOT_ADDR and feed.fleet.duplicate_sysids == {}
    assert track.components[191].address == companion_addr
    # A second flight controller claiming the sysid from elsewhere is still the duplicate it was.
    feed.send(1, 1, _heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4), address=("127.0.0.1", 40001))
    assert 1 in feed.fleet.duplicate_sysids and track.armed


def test_another_ground_station_is_an_other_component_not_a_vehicle():
    feed = Feed()
    feed.send(250, 190, _heartbeat(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID))
    assert feed.fleet.vehicles == {}
    assert [c.kind for c in feed.fleet.other_components()] == ["GCS"]


def test_component_records_are_bounded():
    feed = Feed()
    for k in range(MAX_COMPONENTS + 50):  # a flood of spoofed ids
        feed.send(1 + k % 250, 100 + k // 250, _heartbeat(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID))
    assert sum(len(c) for c in feed.fleet.components.values()) == MAX_COMPONENTS
    assert feed.fleet.components_not_kept == 50


def test_simulated_components_send_their_own_heartbeats_and_sequence():
    camera = SimComponent("camera", 7, 0.0)
    gimbal = SimComponent("gimbal", 7, 0.0)
    frames = [f for t in np.arange(0.0, 3.01, 0.01) for c in (camera, gimbal) for f in c.poll(float(t))]
    msgs = [m for f in frames for m in FrameParser().feed(f)]
    by = {}
    for m in msgs:
        by.setdefault((m.get_srcComponent(), m.get_type()), []).append(m)
    assert len(by[(100, "HEARTBEAT")]) == 4 and len(by[(154, "HEARTBEAT")]) == 4  # 1 Hz over 3 s
    assert 29 <= len(by[(154, "GIMBAL_DEVICE_ATTITUDE_STATUS")]) <= 31  # 10 Hz
    hb = by[(100, "HEARTBEAT")][0]
    assert (hb.type, hb.autopilot, hb.base_mode) == (mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0)
    seqs = [m.get_seq() for m in msgs if m.get_srcComponent() == 154]
    assert seqs == list(range(len(seqs)))  # its own sequence numbers, no gaps


def test_component_names_are_checked():
    assert parse_kinds(["camera", "companion"]) == ("camera", "companion")
    for bad in (["radar"], ["camera", "camera"], "camera"):
        with pytest.raises(ValueError):
            parse_kinds(bad)
    with pytest.raises(ScenarioError, match="mission.components: unknown component 'radar'"):
        from_dict({"vehicles": [{"spawn_ne_m": [0, 0], "bias_ne_m": [0, 0], "leader": True}],
                   "mission": {"components": ["radar"]}})


@pytest.fixture(scope="module")
def flight_with_components(tmp_path_factory):
    scenario = load("scenarios/paper_4_circle.toml").with_overrides(duration_s=30.0)
    scenario = scenario.with_overrides(mission=replace(scenario.mission, components=("camera", "gimbal",
                                                                                     "companion")))
    return run_batch(scenario, tmp_path_factory.mktemp("components"))


def test_the_formation_flies_with_every_vehicle_carrying_components(flight_with_components):
    s = flight_with_components.summary
    assert s["ended"] == "completed" and s["formation"]["flown"], s["formation"]
    assert s["formation"]["fleet_in_formation_s"] == pytest.approx(30.0, abs=0.1)
    assert s["formation_rms_error_m"] < 0.5
    for v in s["vehicles"]:
        assert v["left_formation"] == [] and v["in_formation_s"] == pytest.approx(30.0, abs=0.1)
        assert [(c["compid"], c["type"]) for c in v["components"]] == [
            (100, "CAMERA"), (154, "GIMBAL"), (191, "ONBOARD_CONTROLLER")]
        assert all(c["heartbeats"] > 30 for c in v["components"])
    assert s["other_components"] == []


def test_commands_and_setpoints_go_to_the_autopilot_only(flight_with_components):
    packets = read_tlog(flight_with_components.run_dir / "flight.tlog")
    parser = FrameParser()
    sent_targets, heard_compids = set(), set()
    for _, frame in packets:
        for m in parser.feed(frame):
            if m.get_srcSystem() == 255:
                if hasattr(m, "target_component"):
                    sent_targets.add((m.get_type(), m.target_component))
            else:
                heard_compids.add(m.get_srcComponent())
    assert heard_compids == {1, 100, 154, 191}
    assert {c for _, c in sent_targets} == {1}, sent_targets
    assert {"COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"} <= {t for t, _ in sent_targets}


def test_a_long_statustext_in_chunks_is_kept_whole():
    # PX4 and ArduPilot (and our profiles) send a text longer than 50 characters in chunks with one id.
    feed = Feed()
    feed.autopilot_armed_offboard()
    text = "Arming denied: Resolve system health failures first, then try again please"  # 74 characters
    chunks = [text[k:k + 50].encode() for k in range(0, len(text), 50)]
    for seq, chunk in enumerate(chunks):
        feed.send(1, 1, mavlink.MAVLink_statustext_message(4, chunk, 7, seq))
    feed.send(1, 1, mavlink.MAVLink_statustext_message(6, b"Armed", 0, 0))
    exactly_100 = "x" * 100  # two full chunks and an empty last one
    for seq, chunk in enumerate([exactly_100[:50], exactly_100[50:], ""]):
        feed.send(1, 1, mavlink.MAVLink_statustext_message(4, chunk.encode(), 8, seq))
    lost_middle = ["a" * 50, "b" * 50, "c"]
    for seq, chunk in enumerate(lost_middle):
        if seq != 1:
            feed.send(1, 1, mavlink.MAVLink_statustext_message(4, chunk.encode(), 9, seq))
    track = feed.fleet.vehicles[1]
    assert [t for _, _, t in track.statustexts] == [text, "Armed", exactly_100, "a" * 50 + "…" + "c"]
    assert track.statustexts_received == 4 and track.statustext_chunks == {}
