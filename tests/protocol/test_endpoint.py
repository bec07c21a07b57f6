"""The sans-I/O endpoint on its own: bytes in, messages out, datagrams queued, timers by deadline."""
import math

import pytest

from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from tests.helpers import Sender, command_long_msg, heartbeat_msg

VEHICLE = ("127.0.0.1", 14580)
OTHER = ("127.0.0.1", 14581)


def gcs(**kw) -> Endpoint:
    return Endpoint(EndpointConfig(255, 190, **kw))


def decode(datagrams):
    from protocol.codec import FrameParser
    p = FrameParser()
    return [m for d, _ in datagrams for m in p.feed(d)]


def test_heartbeat_stream_follows_its_interval_and_deadline():
    ep = gcs(remotes=(VEHICLE,))
    assert ep.next_deadline() == 0.0
    sent = []
    for t in (0.0, 0.5, 1.0, 1.7, 2.0, 3.2):
        if ep.next_deadline() <= t:
            ep.handle_timers(t)
        sent.append(len(ep.datagrams_to_send()))
    assert sent == [1, 0, 1, 0, 1, 1]
    assert ep.next_deadline() == pytest.approx(4.0)  # a late tick keeps the phase
    # Slots 4-7 missed at 7.5 s: one heartbeat per poll (no burst) until the schedule is caught up.
    sent = []
    for _ in range(5):
        ep.handle_timers(7.5)
        sent.append(len(ep.datagrams_to_send()))
    assert sent == [1, 1, 1, 1, 0] and ep.next_deadline() == pytest.approx(8.0)
    ep.handle_timers(20.0)  # far behind (more than 3 slots): restart from now
    assert len(ep.datagrams_to_send()) == 1 and ep.next_deadline() == pytest.approx(21.0)


def test_gcs_heartbeat_content():
    ep = gcs(remotes=(VEHICLE,))
    ep.handle_timers(0.0)
    (data, dst), = ep.datagrams_to_send()
    (m,) = decode([(data, dst)])
    assert dst == VEHICLE
    assert (m.type, m.autopilot) == (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)
    assert (m.get_srcSystem(), m.get_srcComponent()) == (255, 190)


def test_sequence_numbers_wrap_modulo_256():
    ep = gcs(remotes=(VEHICLE,), heartbeat_interval_s=None)
    for _ in range(300):
        ep.send(heartbeat_msg())
    seqs = [m.get_seq() for m in decode(ep.datagrams_to_send())]
    assert seqs == [i % 256 for i in range(300)]


def test_peer_loss_duplicates_and_reordering_from_sequence_numbers():
    ep = gcs()
    v = Sender(1, 1)
    packets = [v.heartbeat() for _ in range(20)]
    order = list(range(0, 5)) + list(range(8, 12)) + [11] + [13, 12] + list(range(14, 20))
    for i, k in enumerate(order):
        ep.receive_datagram(packets[k], VEHICLE, now=i * 0.1)
    peer = ep.peers[(1, 1)]
    assert peer.received == len(order)
    assert peer.duplicates == 1
    assert peer.reordered == 1
    assert peer.lost == 3  # 5, 6, 7 missing; 12 arrived late after being counted lost
    assert peer.last_heard_s == pytest.approx((len(order) - 1) * 0.1)
    assert peer.loss_ratio == pytest.approx(3 / 20)


def test_messages_for_other_systems_are_not_delivered():
    ep = gcs()
    v = Sender(1, 1)
    ack_for_us = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190)
    ack_for_other = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 42, 190)
    ack_other_comp = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 7)
    ack_broadcast = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 0, 0)
    got = []
    for m in (ack_for_us, ack_for_other, ack_other_comp, ack_broadcast):
        got += ep.receive_datagram(v.pack(m), VEHICLE, 0.0)
    assert len(got) == 2
    assert ep.drops["not_for_us"] == 2
    assert ep.peers[(1, 1)].received == 4  # still counted: they were valid packets on our link


def test_sysid_zero_and_our_own_echo_are_dropped():
    ep = gcs()
    assert ep.receive_datagram(Sender(0, 1).heartbeat(), VEHICLE, 0.0) == []
    assert ep.receive_datagram(Sender(255, 190).heartbeat(), VEHICLE, 0.0) == []
    assert ep.drops["bad_sysid"] == 1 and ep.drops["own_echo"] == 1
    assert ep.peers == {}
    assert len(ep.receive_datagram(Sender(255, 1).heartbeat(), VEHICLE, 0.0)) == 1  # another component is fine


def test_routing_to_known_systems_and_broadcast_to_all():
    ep = gcs(heartbeat_interval_s=None)
    ep.receive_datagram(Sender(1, 1).heartbeat(), VEHICLE, 0.0)
    ep.receive_datagram(Sender(2, 1).heartbeat(), OTHER, 0.0)
    ep.send(heartbeat_msg(), target_system=2)
    assert [a for _, a in ep.datagrams_to_send()] == [OTHER]
    ep.send(heartbeat_msg())
    assert sorted(a for _, a in ep.datagrams_to_send()) == [VEHICLE, OTHER]
    ep.send(heartbeat_msg(), target_system=9)  # unknown: everyone on the link may route it
    assert len(ep.datagrams_to_send()) == 2


def test_one_packet_broadcast_to_two_addresses_uses_one_sequence_number():
    ep = gcs(heartbeat_interval_s=None, remotes=(VEHICLE, OTHER))
    ep.send(heartbeat_msg())
    (d1, _), (d2, _) = ep.datagrams_to_send()
    assert d1 == d2 and ep.mav.seq == 1


class TestMessageIntervals:
    def vehicle(self) -> Endpoint:
        ep = Endpoint(EndpointConfig(1, 1, remotes=(("127.0.0.1", 14540),), heartbeat_interval_s=None))
        provider = lambda now: mavlink.MAVLink_attitude_message(int(now * 1000), 0, 0, 0, 0, 0, 0)
        ep.register_stream(mavlink.MAVLINK_MSG_ID_ATTITUDE, provider, 0.1, now=0.0)
        ep.register_stream(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                           lambda now: mavlink.MAVLink_autopilot_version_message(0, 0, 0, 0, 0, b"\0" * 8, b"\0" * 8,
                                                                                  b"\0" * 8, 0, 0, 0),
                           None, now=0.0)
        return ep

    def count_sent(self, ep, t0, t1, step=0.01):
        n = 0
        t = t0
        while t < t1 - 1e-9:
            if ep.next_deadline() is not None and ep.next_deadline() <= t:
                ep.handle_timers(t)
            n += len(ep.datagrams_to_send())
            t += step
        return n

    def cmd(self, command, p1, p2=0.0):
        m = command_long_msg(1, command, p1, p2)
        m._header = mavlink.MAVLink_header(m.id, srcSystem=255, srcComponent=190)
        return m

    def test_set_interval_changes_rate_disable_and_default(self):
        ep = self.vehicle()
        assert self.count_sent(ep, 0.0, 1.0) == 10
        r = ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 20000), 1.0)
        assert r == mavlink.MAV_RESULT_ACCEPTED
        assert self.count_sent(ep, 1.0, 2.0) == 50
        ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1), 2.0)
        assert self.count_sent(ep, 2.0, 3.0) == 0 and ep.next_deadline() is None
        ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, 0), 3.0)
        assert self.count_sent(ep, 3.0, 4.0) == 10

    def test_unknown_message_or_bad_values_are_refused(self):
        ep = self.vehicle()
        unsupported = ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000), 0.0)
        assert unsupported == mavlink.MAV_RESULT_UNSUPPORTED
        nan = ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1000), 0.0)
        assert nan == mavlink.MAV_RESULT_UNSUPPORTED
        denied = ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, math.nan), 0.0)
        assert denied == mavlink.MAV_RESULT_DENIED
        assert ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0) is None

    def test_request_message_sends_one_and_get_interval_reports(self):
        ep = self.vehicle()
        r = ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                              mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0)
        assert r == mavlink.MAV_RESULT_ACCEPTED
        (m,) = decode(ep.datagrams_to_send())
        assert m.get_type() == "AUTOPILOT_VERSION"
        ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 30), 0.0)
        (m,) = decode(ep.datagrams_to_send())
        assert (m.get_type(), m.message_id, m.interval_us) == ("MESSAGE_INTERVAL", 30, 100000)
        ep.handle_stream_command(self.cmd(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                                          mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0.0)
        (m,) = decode(ep.datagrams_to_send())
        assert m.interval_us == -1  # available on request, not streamed


class TestCommands:
    def setup_method(self):
        self.ep = gcs(heartbeat_interval_s=None, command_timeout_s=0.5, command_retries=2)
        self.v = Sender(1, 1)
        self.ep.receive_datagram(self.v.heartbeat(), VEHICLE, 0.0)

    def ack(self, command, result, now, progress=0):
        m = mavlink.MAVLink_command_ack_message(command, result, progress, 0, 255, 190)
        self.ep.receive_datagram(self.v.pack(m), VEHICLE, now)

    def test_ack_completes_the_command(self):
        p = self.ep.command_long(1, 1, 400, [1], now=1.0)
        (m,) = decode(self.ep.datagrams_to_send())
        assert (m.get_type(), m.command, m.param1, m.confirmation) == ("COMMAND_LONG", 400, 1.0, 0)
        results = []
        p.add_done_callback(results.append)
        self.ack(400, mavlink.MAV_RESULT_ACCEPTED, 1.25)
        assert p.done and results == [p.result]
        assert (p.result.outcome, p.result.attempts) == ("accepted", 1)
        assert p.result.elapsed_s == pytest.approx(0.25)
        assert self.ep.next_deadline() is None

    @pytest.mark.parametrize("result,outcome", [(mavlink.MAV_RESULT_DENIED, "denied"),
                                                (mavlink.MAV_RESULT_UNSUPPORTED, "unsupported"),
                                                (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, "temporarily_rejected"),
                                                (mavlink.MAV_RESULT_FAILED, "failed")])
    def test_refusals_are_reported(self, result, outcome):
        p = self.ep.command_long(1, 1, 400, [1], now=0.0)
        self.ack(400, result, 0.1)
        assert p.result.outcome == outcome and not p.result.accepted and p.result.mav_result == result

    def test_retries_with_confirmation_then_times_out(self):
        p = self.ep.command_long(1, 1, 400, [1], now=0.0)
        self.ep.datagrams_to_send()
        confirmations = []
        t = 0.0
        while not p.done and t < 10:
            t = self.ep.next_deadline()
            self.ep.handle_timers(t)
            confirmations += [m.confirmation for m in decode(self.ep.datagrams_to_send())]
        assert confirmations == [1, 2]
        assert p.result.outcome == "timed_out" and p.result.attempts == 3
        assert p.result.elapsed_s == pytest.approx(1.5)

    def test_ack_after_a_retry_counts_attempts(self):
        p = self.ep.command_long(1, 1, 400, [1], now=0.0)
        self.ep.handle_timers(0.5)
        self.ack(400, mavlink.MAV_RESULT_ACCEPTED, 0.6)
        assert (p.result.outcome, p.result.attempts) == ("accepted", 2)

    def test_in_progress_extends_the_wait_without_resending(self):
        p = self.ep.command_long(1, 1, 400, [1], now=0.0)
        self.ep.datagrams_to_send()
        self.ack(400, mavlink.MAV_RESULT_IN_PROGRESS, 0.4, progress=50)
        self.ep.handle_timers(0.6)
        assert self.ep.datagrams_to_send() == [] and not p.done
        self.ack(400, mavlink.MAV_RESULT_ACCEPTED, 0.8)
        assert p.result.outcome == "accepted" and p.result.progress == 50

    def test_ack_from_the_wrong_system_or_command_is_ignored(self):
        p = self.ep.command_long(1, 1, 400, [1], now=0.0)
        self.ack(176, mavlink.MAV_RESULT_ACCEPTED, 0.1)
        other = Sender(2, 1)
        self.ep.receive_datagram(other.pack(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190)), OTHER, 0.1)
        assert not p.done

    def test_broadcast_component_accepts_any_component_of_the_system(self):
        p = self.ep.command_long(1, 0, 400, [1], now=0.0)
        self.ack(400, mavlink.MAV_RESULT_ACCEPTED, 0.1)
        assert p.result.outcome == "accepted"

    def test_a_newer_request_supersedes_the_older(self):
        old = self.ep.command_long(1, 1, 400, [1], now=0.0)
        new = self.ep.command_long(1, 1, 400, [0], now=0.1)
        assert old.result.outcome == "cancelled" and not new.done

    def test_command_int_is_tracked_too(self):
        p = self.ep.command_int(1, 1, mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL, [-1, 0, 0, 0],
                                x=473977420, y=85455940, z=10.0, now=0.0)
        (m,) = decode(self.ep.datagrams_to_send())
        assert (m.get_type(), m.x, m.y, m.z) == ("COMMAND_INT", 473977420, 85455940, 10.0)
        self.ack(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_RESULT_ACCEPTED, 0.1)
        assert p.result.accepted

    def test_sending_an_ack_answers_the_sender(self):
        ep = Endpoint(EndpointConfig(1, 1, heartbeat_interval_s=None))
        g = Sender(255, 190)
        (cmd,) = ep.receive_datagram(g.pack(command_long_msg(1, 400, 1)), ("127.0.0.1", 14540), 0.0)
        ep.ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
        ((data, dst),) = ep.datagrams_to_send()
        (m,) = decode([(data, dst)])
        assert dst == ("127.0.0.1", 14540)
        assert (m.command, m.result, m.target_system, m.target_component) == (400, 0, 255, 190)


def test_one_forged_packet_does_not_redirect_a_live_route():
    """A second address claiming a live sysid is not followed; after the first goes quiet (a
    restart on a new port) the route moves."""
    from protocol.endpoint import ROUTE_HOLD_S
    ep = gcs()
    genuine, forger = Sender(1, 1), Sender(1, 1)
    ep.receive_datagram(genuine.heartbeat(), VEHICLE, 0.0)
    ep.receive_datagram(forger.heartbeat(), OTHER, 0.5)
    ep.send(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), target_system=1)
    assert [dst for _, dst in ep.datagrams_to_send()] == [VEHICLE]
    assert ep.drops["route_kept"] == 1
    ep.receive_datagram(genuine.heartbeat(), VEHICLE, 1.0)  # still alive
    ep.receive_datagram(forger.heartbeat(), OTHER, 1.0 + ROUTE_HOLD_S - 0.1)
    assert ep.address_of(1) == VEHICLE
    ep.receive_datagram(forger.heartbeat(), OTHER, 1.0 + ROUTE_HOLD_S + 0.1)  # the old one went quiet
    assert ep.address_of(1) == OTHER


def test_the_autopilot_takes_its_systems_route_from_another_component_at_once():
    """A companion computer (compid 191) heard first from its own address took sysid 1's route.
    The autopilot (compid 1), heard from another address, takes it at once; the companion does not
    take it back while the autopilot talks, and its messages are still delivered."""
    from protocol.endpoint import ROUTE_HOLD_S
    companion_address = ("127.0.0.1", 14591)
    ep = gcs()
    autopilot, companion = Sender(1, 1), Sender(1, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)

    def companion_heartbeat() -> bytes:
        return companion.heartbeat(mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER, autopilot=mavlink.MAV_AUTOPILOT_INVALID)

    assert len(ep.receive_datagram(companion_heartbeat(), companion_address, 0.0)) == 1
    assert ep.address_of(1) == companion_address
    assert len(ep.receive_datagram(autopilot.heartbeat(), VEHICLE, 0.05)) == 1
    assert ep.address_of(1) == VEHICLE
    ep.send(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=1), target_system=1)
    assert [dst for _, dst in ep.datagrams_to_send()] == [VEHICLE]
    for k in range(1, 61):  # 6 s: the companion at 10 Hz, the autopilot at 1 Hz (alive all along)
        t = 0.05 + 0.1 * k
        assert len(ep.receive_datagram(companion_heartbeat(), companion_address, t)) == 1
        if k % 10 == 0:
            ep.receive_datagram(autopilot.heartbeat(), VEHICLE, t)
        assert ep.address_of(1) == VEHICLE
    assert ep.drops == {"route_kept": 60}  # what it was for any other address: nothing new
    assert ep.peers[(1, 191)].received == 61 and ep.peers[(1, 1)].received == 7
    # The autopilot silent past the hold time: the companion's address is the one alive; the
    # autopilot heard again takes the route back at once.
    t += ROUTE_HOLD_S + 0.1
    ep.receive_datagram(companion_heartbeat(), companion_address, t)
    assert ep.address_of(1) == companion_address
    ep.receive_datagram(autopilot.heartbeat(), VEHICLE, t + 0.05)
    assert ep.address_of(1) == VEHICLE

    # An autopilot behind the companion's address (one router for both): the route is the
    # autopilot's there, and another address claiming compid 1 does not take it at once.
    ep = gcs()
    ep.receive_datagram(companion_heartbeat(), companion_address, 0.0)
    ep.receive_datagram(Sender(1, 1).heartbeat(), companion_address, 0.05)
    ep.receive_datagram(Sender(1, 1).heartbeat(), OTHER, 0.1)
    assert ep.address_of(1) == companion_address and ep.drops == {"route_kept": 1}


def test_at_a_vehicle_a_frame_claiming_compid_1_does_not_take_a_ground_stations_route():
    """A vehicle hears ground stations (compid 190), which have no autopilot: one forged frame
    claiming (255, 1) from another address must not redirect the vehicle's replies."""
    vehicle = Endpoint(EndpointConfig(1, 1, mav_type=mavlink.MAV_TYPE_QUADROTOR, heartbeat_interval_s=None))
    ground_station = ("127.0.0.1", 14540)
    vehicle.receive_datagram(Sender(255, 190).heartbeat(mav_type=mavlink.MAV_TYPE_GCS), ground_station, 0.0)
    vehicle.receive_datagram(Sender(255, 1).heartbeat(), OTHER, 0.1)
    assert vehicle.address_of(255) == ground_station and vehicle.drops == {"route_kept": 1}


def test_a_command_ack_counts_only_from_where_the_system_lives():
    ep = gcs()
    vehicle = Sender(1, 1)
    ep.receive_datagram(vehicle.heartbeat(), VEHICLE, 0.0)
    pending = ep.command_long(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], now=0.1)
    ack = mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED,
                                              0, 0, 255, 190)
    ep.receive_datagram(Sender(1, 1).pack(ack), OTHER, 0.2)  # forged from elsewhere
    assert pending.result is None and ep.drops["ack_wrong_source"] == 1
    ep.receive_datagram(vehicle.pack(ack), VEHICLE, 0.3)
    assert pending.result is not None and pending.result.outcome == "accepted"


def test_a_flood_from_spoofed_ports_does_not_grow_the_source_table():
    from protocol.peers import MAX_SOURCES
    ep = gcs()
    vehicle = Sender(1, 1)
    ep.receive_datagram(vehicle.heartbeat(), VEHICLE, 0.0)
    for port in range(MAX_SOURCES + 500):
        ep.receive_datagram(b"\xfd\x09garbage", ("10.9.9.9", port), 0.001)
    assert len(ep.addresses) <= MAX_SOURCES
    assert VEHICLE in ep.addresses  # the live route is never the one forgotten
    assert ep.malformed["forgotten_sources"] >= 500
    assert ep.malformed["truncated"] + ep.malformed["bad_prefix"] >= MAX_SOURCES + 500  # counts survive
    ep.receive_datagram(vehicle.heartbeat(), VEHICLE, 0.01)
    assert ep.peers[(1, 1)].received == 2
