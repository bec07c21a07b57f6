"""The onboard link (HostConfig.onboard_links): a second MAVLink link per vehicle for its companion,
with its own stream table and sequence numbers; requests answered on the link they came on."""
from __future__ import annotations

from collections import Counter

import pytest

from protocol import layout
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from tests.simrig import SimRig

LPN = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
COMPANION = ("127.0.0.1", layout.companion_port(0))


class Companion:
    """A companion computer's endpoint (sysid 1, compid 191) on vehicle 1's onboard link."""

    def __init__(self, rig: SimRig, heartbeat: bool = True) -> None:
        self.rig = rig
        self.ep = Endpoint(EndpointConfig(1, 191, remotes=(("127.0.0.1", layout.onboard_port(0)),),
                                          heartbeat_interval_s=1.0 if heartbeat else None,
                                          mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                          command_timeout_s=0.3))
        self.received: list[tuple[float, object]] = []
        self.runner = rig.net.attach(self.ep, COMPANION, self._on)

    def _on(self, msgs, src) -> None:
        self.received += [(self.rig.now(), m) for m in msgs]

    def types(self, since: float = 0.0) -> Counter:
        return Counter(m.get_type() for t, m in self.received if t >= since)

    def command(self, command: int, *params: float):
        pending = self.runner.command_long(1, 1, command, list(params))
        self.rig.run(0.5)
        return pending.result.mav_result


def _gcs_types(rig: SimRig, since: float) -> Counter:
    return Counter({kind: rig.count(kind, 1, since) for (_, kind) in list(rig.received)})


def test_onboard_link_streams_only_heartbeat_and_home_until_asked():
    rig = SimRig(onboard_links=True)
    companion = Companion(rig)
    rig.run(5.0)
    assert set(companion.types()) == {"HEARTBEAT", "HOME_POSITION"}
    assert 4 <= companion.types()["HEARTBEAT"] <= 6  # 1 Hz
    assert 2 <= companion.types()["HOME_POSITION"] <= 3  # 0.5 Hz
    gcs = _gcs_types(rig, 0.0)
    assert gcs["LOCAL_POSITION_NED"] > 20 and gcs["ATTITUDE"] > 20  # the main link's defaults as ever


def test_each_link_keeps_its_own_stream_rates():
    rig = SimRig(onboard_links=True)
    companion = Companion(rig)
    rig.run(1.0)
    assert companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, LPN, 1e6 / 20) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, LPN, 1e6 / 2).mav_result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                       -1).mav_result == mavlink.MAV_RESULT_ACCEPTED
    t0 = rig.now()
    rig.run(4.0)
    assert 78 <= companion.types(t0)["LOCAL_POSITION_NED"] <= 82  # the companion's 20 Hz
    assert companion.types(t0)["ATTITUDE"] == 0  # never asked for on this link
    assert 7 <= rig.count("LOCAL_POSITION_NED", 1, t0) <= 9  # the ground station's 2 Hz
    assert rig.count("ATTITUDE", 1, t0 + 0.1) == 0  # its stop did not reach the onboard link (nor need to)
    ap = rig.autopilot()
    assert ap.main_ep.streams.interval_s(LPN) == pytest.approx(0.5)
    assert ap.onboard_ep.streams.interval_s(LPN) == pytest.approx(0.05)


def test_commands_are_answered_on_the_link_they_came_on():
    rig = SimRig(onboard_links=True)
    companion = Companion(rig)
    rig.run(1.0)
    version = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    assert companion.command(mavlink.MAV_CMD_REQUEST_MESSAGE, version) == mavlink.MAV_RESULT_ACCEPTED
    assert companion.types()["AUTOPILOT_VERSION"] == 1
    assert rig.count("AUTOPILOT_VERSION") == 0 and rig.count("COMMAND_ACK") == 0
    acks_before = companion.types()["COMMAND_ACK"]
    assert rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).mav_result == mavlink.MAV_RESULT_ACCEPTED
    assert rig.count("COMMAND_ACK") == 1
    assert companion.types()["COMMAND_ACK"] == acks_before  # the ground station's ACK stayed on its link
    # STATUSTEXT goes out on every link.
    texts = [m.text for _, m in companion.received if m.get_type() == "STATUSTEXT"]
    assert "Armed by external command" in texts and "Armed by external command" in rig.statustexts()


def test_setpoints_count_from_either_link_latest_wins():
    rig = SimRig(onboard_links=True)
    companion = Companion(rig)
    rig.run(0.5)
    ap = rig.autopilot()

    def from_companion(x: float) -> None:
        companion.runner.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, x, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0), 1)
        rig.run(0.05)

    from_companion(3.0)
    assert ap.setpoint.values[0] == pytest.approx(3.0)
    rig.setpoint(x=-2.0)
    rig.run(0.05)
    assert ap.setpoint.values[0] == pytest.approx(-2.0)
    from_companion(1.5)
    assert ap.setpoint.values[0] == pytest.approx(1.5)


def test_each_link_numbers_its_own_packets():
    rig = SimRig(onboard_links=True)
    companion = Companion(rig)
    companion.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, LPN, 1e6 / 10)
    rig.run(3.0)
    seqs = [m.get_seq() for _, m in companion.received]
    assert len(seqs) > 30
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:]))  # no gap: the main link's traffic is not on it
    assert rig.autopilot().main_ep.mav.seq != rig.autopilot().onboard_ep.mav.seq


def test_a_gcs_heartbeat_on_the_onboard_link_counts_as_datalink():
    rig = SimRig(onboard_links=True, gcs_heartbeat=False)
    gcs_on_onboard = Endpoint(EndpointConfig(255, 190, remotes=(("127.0.0.1", layout.onboard_port(0)),)))
    rig.net.attach(gcs_on_onboard, COMPANION)
    rig.run(2.5)
    assert rig.autopilot().last_gcs_heartbeat_s is not None


def test_the_main_link_carries_the_same_bytes_with_a_silent_onboard_link():
    def gcs_frames(**host_kw) -> list[tuple[float, bytes]]:
        frames: list[tuple[float, bytes]] = []
        rig = SimRig(count=2, **host_kw)
        rig.gcs.on_valid_packet = lambda frame, now: frames.append((now, bytes(frame)))
        rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        rig.run(3.0)
        return frames

    off = gcs_frames()
    assert len(off) > 200
    assert gcs_frames(onboard_links=True) == off


def test_onboard_ports_clear_of_the_other_ranges():
    onboard = {layout.onboard_port(i) for i in range(layout.MAX_VEHICLES)}
    others = set()
    for i in range(layout.MAX_VEHICLES):
        others |= {layout.gcs_port(i), layout.vehicle_port(i), layout.companion_port(i), layout.mesh_port(i),
                   layout.tcp_port(i)}
    others |= {layout.SHARED_LINK_PORT, layout.MESH_RELAY_PORT, layout.GCS_MESH_PORT}
    assert len(onboard) == layout.MAX_VEHICLES and not onboard & others
    assert layout.onboard_port(0) == 14280  # PX4 SITL's onboard link of instance 0
