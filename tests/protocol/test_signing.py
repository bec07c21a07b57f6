"""MAVLink 2 signing: the spec's frame format against pymavlink's own implementation, key files,
the process timestamp, every rejected input at an endpoint (with genuine traffic still flowing),
the allow-list (what a frame accepted unsigned may and may not change), a signed formation flight
on the virtual clock, a ground station with the wrong key, and vehicle-sim over real UDP against a
client signing with pymavlink and an impostor without the key."""
import dataclasses
import hashlib
import io
import os
import stat
import struct
from pathlib import Path

import pytest

from gcs.progress import print_summary
from gcs.scenario import ScenarioError, SigningSpec, load
from protocol.clock import VirtualScheduler
from protocol.codec import DROP_REASONS, mavlink, new_mav
from protocol.endpoint import ROUTE_HOLD_S, Endpoint, EndpointConfig
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.signing import (MAVLINK_EPOCH_UNIX_S, NEW_STREAM_WINDOW_TICKS, KeyFileError, Signing,
                              SigningTimestamp, accepted_unsigned, create_key_file,
                              load_key_file, sign_frame, signature_fields)
from tests.helpers import Sender, command_long_msg, heartbeat_msg
from tests.simrig import SimRig
from tools.batch import run_batch

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(32))
OTHER_KEY = bytes(range(100, 132))
VEHICLE = ("127.0.0.1", 14580)
GCS = ("127.0.0.1", 14540)


def radio_status_msg():
    return mavlink.MAVLink_radio_status_message(200, 180, 90, 40, 35, 0, 0)


# ----------------------------------------------------------------------------- the frame format
def test_frame_signed_by_pymavlink_verifies_with_ours_and_is_byte_identical():
    sched = VirtualScheduler(10.0)
    verifier = Signing(KEY, sched, DEFAULT_EPOCH_S).verifier
    theirs = new_mav(1, 1)
    theirs.signing.secret_key, theirs.signing.sign_outgoing, theirs.signing.link_id = KEY, True, 7
    ts = verifier.timestamp.current()
    theirs.signing.timestamp = ts
    signed = heartbeat_msg().pack(theirs)
    assert verifier.check(signed) is None
    assert signature_fields(signed) == (7, ts)
    unsigned = heartbeat_msg().pack(new_mav(1, 1))
    assert sign_frame(unsigned, KEY, 7, ts) == signed


def test_frame_signed_by_us_verifies_with_pymavlink():
    sched = VirtualScheduler(3.0)
    link = Signing(KEY, sched, DEFAULT_EPOCH_S).link()
    tx = Endpoint(EndpointConfig(255, 190, remotes=(VEHICLE,), heartbeat_interval_s=None, signing=link))
    tx.send(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=1))
    (data, _), = tx.datagrams_to_send()
    assert data[2] & 0x01 and len(data) == 10 + data[1] + 2 + 13
    theirs = new_mav(0, 0)
    theirs.signing.secret_key = KEY
    msg = theirs.decode(bytearray(data))
    assert msg.get_type() == "COMMAND_LONG" and msg.param1 == 1.0
    assert theirs.signing.goodsig_count == 1 and theirs.signing.badsig_count == 0
    wrong = new_mav(0, 0)
    wrong.signing.secret_key = OTHER_KEY
    with pytest.raises(mavlink.MAVError, match="signature"):
        wrong.decode(bytearray(data))


def test_timestamp_units_and_epoch():
    # virtual t = 0 is DEFAULT_EPOCH_S in UNIX time; ticks are 10 µs since 2015-01-01.
    stamp = SigningTimestamp(VirtualScheduler(1.5), DEFAULT_EPOCH_S)
    assert stamp.current() == round((DEFAULT_EPOCH_S - MAVLINK_EPOCH_UNIX_S) * 100_000) + 150_000
    with pytest.raises(ValueError, match="2015"):
        SigningTimestamp(VirtualScheduler(), 0.0)


def test_sign_frame_refuses_what_it_cannot_sign():
    frame = heartbeat_msg().pack(new_mav(1, 1))
    with pytest.raises(ValueError, match="MAVLink 2"):
        sign_frame(heartbeat_msg().pack(new_mav(1, 1), force_mavlink1=True), KEY, 0, 1)
    with pytest.raises(ValueError, match="already signed"):
        sign_frame(sign_frame(frame, KEY, 0, 1), KEY, 0, 2)
    with pytest.raises(ValueError, match="32 bytes"):
        sign_frame(frame, KEY[:16], 0, 1)


# ----------------------------------------------------------------------------- key files
def test_keygen_file_is_32_private_bytes_and_never_overwritten(tmp_path):
    path = tmp_path / "fleet.key"
    old_umask = os.umask(0)  # even with nothing masked the file is created 0600
    try:
        key = create_key_file(path)
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert path.read_bytes() == key and len(key) == 32
    assert load_key_file(path) == key
    assert create_key_file(tmp_path / "other.key") != key
    with pytest.raises(KeyFileError, match="already exists"):
        create_key_file(path)
    assert path.read_bytes() == key


def test_formation_keygen_command(tmp_path):
    from tools.formation_cli import main
    path = tmp_path / "k"
    assert main(["keygen", str(path)]) == 0
    assert len(load_key_file(path)) == 32
    assert main(["keygen", str(path)]) == 2


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_key_file_readable_by_others_is_refused(tmp_path, mode):
    path = tmp_path / "fleet.key"
    path.write_bytes(KEY)
    path.chmod(mode)
    with pytest.raises(KeyFileError, match=r"group/others .*chmod 600"):
        load_key_file(path)


@pytest.mark.parametrize("size", [0, 31, 33, 64])
def test_key_file_of_wrong_size_is_refused(tmp_path, size):
    path = tmp_path / "fleet.key"
    path.write_bytes(b"k" * size)
    path.chmod(0o600)
    with pytest.raises(KeyFileError, match="exactly 32 bytes"):
        load_key_file(path)


def test_missing_key_file_says_how_to_make_one(tmp_path):
    with pytest.raises(KeyFileError, match="formation keygen"):
        load_key_file(tmp_path / "nope.key")


# ----------------------------------------------------------------------------- the timestamp
def test_timestamp_strictly_increasing_across_links_and_follows_the_clock():
    sched = VirtualScheduler(5.0)
    signing = Signing(KEY, sched, DEFAULT_EPOCH_S)
    links = [signing.link() for _ in range(3)]
    assert [link.link_id for link in links] == [0, 1, 2]
    frame = heartbeat_msg().pack(new_mav(1, 1))
    stamps = [signature_fields(links[k % 3].sign(frame))[1] for k in range(30)]  # all at one virtual instant
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[0] == signing.timestamp.clock_ticks()
    sched.run_for(2.0)
    later = signature_fields(links[1].sign(frame))[1]
    assert later == signing.timestamp.clock_ticks() and later > stamps[-1]


def test_local_timestamp_takes_a_verified_newer_timestamp_only():
    sched = VirtualScheduler(5.0)
    signing = Signing(KEY, sched, DEFAULT_EPOCH_S)
    now_ticks = signing.timestamp.current()
    frame = heartbeat_msg().pack(new_mav(1, 1))
    ahead = now_ticks + 500_000
    assert signing.verifier.check(sign_frame(frame, OTHER_KEY, 0, ahead + 10**9)) == "bad_signature"
    assert signing.timestamp.current() == now_ticks  # the forgery moved nothing
    assert signing.verifier.check(sign_frame(frame, KEY, 0, ahead)) is None
    assert signing.timestamp.current() == ahead
    assert signature_fields(signing.link().sign(frame))[1] == ahead + 1


# ----------------------------------------------------------------------------- endpoint level
class Pair:
    """A signed receiver (the vehicle) and a genuine signed sender (the ground station), each with
    its own Signing as two processes would have, on one virtual clock."""

    def __init__(self, allow_unsigned=("RADIO_STATUS",)) -> None:
        self.sched = VirtualScheduler(100.0)
        self.rx_signing = Signing(KEY, self.sched, DEFAULT_EPOCH_S, allow_unsigned)
        self.rx = Endpoint(EndpointConfig(1, 1, heartbeat_interval_s=None, signing=self.rx_signing.link()))
        self.tx_signing = Signing(KEY, self.sched, DEFAULT_EPOCH_S)
        self.tx = Endpoint(EndpointConfig(255, 190, remotes=(VEHICLE,), heartbeat_interval_s=None,
                                          signing=self.tx_signing.link()))
        self.param = 0.0

    def genuine(self) -> bytes:
        """A real signed COMMAND_LONG from the ground station's send path."""
        self.param += 1.0
        self.tx.send(command_long_msg(1, mavlink.MAV_CMD_REQUEST_MESSAGE, self.param, target_component=1))
        self.sched.run_for(0.01)
        (data, _), = self.tx.datagrams_to_send()
        return data

    def deliver(self, data: bytes) -> list:
        return self.rx.receive_datagram(data, GCS, self.sched.time())

    def accepts_genuine(self, n: int = 3) -> None:
        for _ in range(n):
            msgs = self.deliver(self.genuine())
            assert [m.param1 for m in msgs] == [self.param]

    def peer_received(self) -> int:
        peer = self.rx.peers.get((255, 190))
        return peer.received if peer else 0


def _check_dropped(pair: Pair, data: bytes, reason: str) -> None:
    received_before = pair.peer_received()
    streams_before = dict(pair.rx_signing.verifier.streams)
    assert pair.deliver(data) == []
    assert pair.rx.malformed[reason] >= 1 and reason in DROP_REASONS
    assert pair.rx.addresses[GCS].drops[reason] >= 1  # per address, where the other drops are
    # refused before any peer or stream state was touched
    assert pair.peer_received() == received_before
    assert pair.rx_signing.verifier.streams == streams_before


def test_forged_signature_dropped_genuine_keeps_flowing():
    pair = Pair()
    pair.accepts_genuine()
    frame = bytearray(pair.genuine())
    frame[-6:] = b"\x13\x37\xde\xad\xbe\xef"  # right structure (flag, link id, timestamp), garbage signature
    _check_dropped(pair, bytes(frame), "bad_signature")
    pair.accepts_genuine()


def test_tampered_payload_dropped():
    pair = Pair()
    frame = bytearray(pair.genuine())
    frame[10 + 4] ^= 0x40  # change param1 ...
    from protocol.codec import _x25
    crc = _x25(bytes(frame[1:-15]) + bytes((mavlink.MAVLink_command_long_message.crc_extra,)))
    frame[-15:-13] = crc.to_bytes(2, "little")  # ... and fix the CRC, as an attacker can
    _check_dropped(pair, bytes(frame), "bad_signature")
    pair.accepts_genuine()


def test_replayed_frame_dropped_genuine_keeps_flowing():
    pair = Pair()
    captured = pair.genuine()
    assert len(pair.deliver(captured)) == 1
    pair.accepts_genuine()
    _check_dropped(pair, captured, "replayed")  # an older genuine frame
    last = pair.genuine()
    assert len(pair.deliver(last)) == 1
    _check_dropped(pair, last, "replayed")  # the newest one again (equal timestamp)
    pair.accepts_genuine()


def test_replay_from_another_address_is_still_a_replay():
    pair = Pair()
    captured = pair.genuine()
    assert len(pair.deliver(captured)) == 1
    assert pair.rx.receive_datagram(captured, ("10.0.0.66", 5555), pair.sched.time()) == []
    assert pair.rx.addresses[("10.0.0.66", 5555)].drops["replayed"] == 1
    pair.accepts_genuine()


def test_unsigned_dropped_genuine_keeps_flowing():
    pair = Pair()
    unsigned = Sender(255, 190).pack(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0,
                                                      target_component=1))
    _check_dropped(pair, unsigned, "unsigned")
    pair.accepts_genuine()
    _check_dropped(pair, Sender(255, 190).pack(heartbeat_msg(), mavlink1=True), "unsigned")
    pair.accepts_genuine()


def test_wrong_key_dropped_genuine_keeps_flowing():
    pair = Pair()
    stranger = Signing(OTHER_KEY, pair.sched, DEFAULT_EPOCH_S)
    tx = Endpoint(EndpointConfig(255, 190, remotes=(VEHICLE,), heartbeat_interval_s=None, signing=stranger.link()))
    for _ in range(3):
        tx.send(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, target_component=1))
        (data, _), = tx.datagrams_to_send()
        _check_dropped(pair, data, "bad_signature")
        pair.accepts_genuine(1)
    assert pair.rx_signing.verifier.bad_signature_by_sysid == {255: 3}


def test_far_future_forgery_does_not_lock_out_the_genuine_sender():
    pair = Pair()
    pair.accepts_genuine()
    genuine_link = pair.tx.config.signing.link_id
    far = pair.rx_signing.timestamp.current() + 20 * 365 * 86400 * 100_000  # 20 years ahead
    unsigned = Sender(255, 190).pack(command_long_msg(1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0,
                                                      target_component=1))
    forged = bytearray(sign_frame(unsigned, OTHER_KEY, genuine_link, far))  # the genuine stream's id
    forged[-6:] = bytes(6)
    local_before = pair.rx_signing.timestamp.current()
    _check_dropped(pair, bytes(forged), "bad_signature")
    assert pair.rx_signing.timestamp.current() == local_before
    pair.accepts_genuine(5)


def test_pymavlink_is_locked_out_by_the_same_forgery():
    """The pitfall we avoid: pymavlink records the stream's timestamp before checking the
    signature, so after one forged far-future frame it refuses the genuine sender."""
    pair = Pair()
    first = pair.genuine()
    theirs = new_mav(0, 0)
    theirs.signing.secret_key = KEY
    theirs.decode(bytearray(first))
    link_id, ts = signature_fields(first)
    forged = bytearray(sign_frame(Sender(255, 190).pack(heartbeat_msg()), OTHER_KEY, link_id, ts + 10**12))
    with pytest.raises(mavlink.MAVError):
        theirs.decode(forged)
    with pytest.raises(mavlink.MAVError):
        theirs.decode(bytearray(pair.genuine()))  # genuine, yet refused
    assert len(pair.deliver(first)) == 1
    assert pair.deliver(bytes(forged)) == []
    pair.accepts_genuine()  # ours is not


def test_new_stream_more_than_a_minute_behind_is_stale():
    pair = Pair()
    unsigned = Sender(255, 190).pack(heartbeat_msg())
    now_ticks = pair.rx_signing.timestamp.current()
    _check_dropped(pair, sign_frame(unsigned, KEY, 9, now_ticks - NEW_STREAM_WINDOW_TICKS - 1), "stale_timestamp")
    assert len(pair.deliver(sign_frame(unsigned, KEY, 9, now_ticks - NEW_STREAM_WINDOW_TICKS + 100))) == 1
    pair.accepts_genuine()


def test_forged_frame_in_a_datagram_does_not_hide_the_genuine_one_behind_it():
    pair = Pair()
    forged = bytearray(pair.genuine())
    forged[-1] ^= 0xFF
    msgs = pair.deliver(bytes(forged) + pair.genuine())
    assert [m.param1 for m in msgs] == [pair.param]
    assert pair.rx.malformed["bad_signature"] == 1


def test_allow_list_radio_status_unsigned_but_not_heartbeat():
    pair = Pair()
    radio = Sender(51, 68)
    msgs = pair.deliver(radio.pack(radio_status_msg()))
    assert [m.get_type() for m in msgs] == ["RADIO_STATUS"]
    assert pair.deliver(radio.pack(heartbeat_msg())) == []
    assert pair.rx.malformed == {"unsigned": 1}
    # a *signed* RADIO_STATUS must verify: the allow-list is for unsigned frames only
    bad = bytearray(sign_frame(radio.pack(radio_status_msg()), OTHER_KEY, 0, pair.rx_signing.timestamp.current()))
    assert pair.deliver(bytes(bad)) == []
    assert pair.rx.malformed["bad_signature"] == 1
    strict = Pair(allow_unsigned=())
    assert strict.deliver(radio.pack(radio_status_msg())) == []
    assert strict.rx.malformed == {"unsigned": 1}


ATTACKER = ("10.6.6.6", 14540)


def test_unsigned_allow_listed_frames_reach_the_application_and_move_no_route():
    """The ground station goes quiet for longer than ROUTE_HOLD_S (an outage); an attacker without
    the key sends unsigned RADIO_STATUS (allow-listed) as sysid 255 from another address. The
    vehicle hands the message to its application, marked, and believes nothing else of it: the
    reply route, the broadcast set and the peer table stay the genuine station's."""
    pair = Pair()
    tapped = []
    pair.rx.on_valid_packet = lambda frame, now: tapped.append(frame)
    pair.accepts_genuine()
    genuine = pair.rx.peers[(255, 190)]
    received, last_heard = genuine.received, genuine.last_heard_s
    pair.sched.run_for(ROUTE_HOLD_S + 1.0)
    for compid in (190, 191, 190):  # the genuine station's component, and one the vehicle never heard
        frame = Sender(255, compid).pack(radio_status_msg())
        msgs = pair.rx.receive_datagram(frame, ATTACKER, pair.sched.time())
        assert [m.get_type() for m in msgs] == ["RADIO_STATUS"] and accepted_unsigned(msgs[0])
        assert tapped[-1] == frame  # the tlog tap records what was received, as before
        pair.sched.run_for(0.5)
    assert pair.rx.address_of(255) == GCS
    assert pair.rx.destinations() == (GCS,)
    assert list(pair.rx.peers) == [(255, 190)]
    assert (genuine.address, genuine.received, genuine.last_heard_s) == (GCS, received, last_heard)
    assert pair.rx.drops == {}  # not refused: handed on
    # What the vehicle sends (telemetry to everyone, an ACK to 255) goes to the genuine station only.
    pair.rx.send(radio_status_msg())
    pair.rx.send(mavlink.MAVLink_command_ack_message(512, 0, 0, 0, 255, 190), 255)
    assert [dst for _, dst in pair.rx.datagrams_to_send()] == [GCS, GCS]
    # Verified frames are not marked, and the genuine station is followed as before.
    msgs = pair.deliver(pair.genuine())
    assert len(msgs) == 1 and not accepted_unsigned(msgs[0])
    assert genuine.received == received + 1


def test_an_unsigned_allow_listed_frame_does_not_keep_a_route_alive():
    """Liveness: unsigned frames from the route's own address do not hold the route for a sysid
    whose verified sender went quiet; a verified sender elsewhere takes it after ROUTE_HOLD_S."""
    pair = Pair()
    pair.accepts_genuine()
    for _ in range(int(ROUTE_HOLD_S / 0.5) + 2):
        pair.sched.run_for(0.5)
        pair.deliver(Sender(255, 190).pack(radio_status_msg()))  # from GCS's address, unsigned
    moved = pair.rx.receive_datagram(pair.genuine(), ("127.0.0.1", 14541), pair.sched.time())
    assert len(moved) == 1 and pair.rx.address_of(255) == ("127.0.0.1", 14541)
    assert pair.rx.drops["route_kept"] == 0


def test_an_unsigned_allow_listed_command_ack_completes_no_command():
    sched = VirtualScheduler(100.0)
    gcs = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None,
                                  signing=Signing(KEY, sched, DEFAULT_EPOCH_S, ("COMMAND_ACK",)).link()))
    vehicle = Signing(KEY, sched, DEFAULT_EPOCH_S).link()
    assert len(gcs.receive_datagram(vehicle.sign(Sender(1, 1).heartbeat()), VEHICLE, sched.time())) == 1
    pending = gcs.command_long(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1.0], sched.time())
    ack = mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 255, 190)
    (msg,) = gcs.receive_datagram(Sender(1, 1).pack(ack), VEHICLE, sched.time())  # from the vehicle's address
    assert accepted_unsigned(msg) and pending.result is None
    (msg,) = gcs.receive_datagram(vehicle.sign(Sender(1, 1).pack(ack)), VEHICLE, sched.time())
    assert not accepted_unsigned(msg) and pending.result.outcome == "accepted"


def adsb_vehicle_msg():
    return mavlink.MAVLink_adsb_vehicle_message(0xABCDEF, 473977420, 85455940, 0, 500000, 0, 0, 0,
                                                b"TEST1234", 0, 1, 0x0003, 0)


def test_accepted_unsigned_on_every_parse_path():
    pair = Pair(allow_unsigned=("RADIO_STATUS", "ADSB_VEHICLE"))
    # Datagrams of more than one frame take the general scan; ADSB_VEHICLE (a string field) is
    # decoded by pymavlink there, the others by fastcodec.
    data = pair.genuine() + Sender(255, 190).pack(radio_status_msg()) + Sender(255, 190).pack(adsb_vehicle_msg())
    msgs = pair.rx.receive_datagram(data, GCS, pair.sched.time())
    assert [(m.get_type(), accepted_unsigned(m)) for m in msgs] == [
        ("COMMAND_LONG", False), ("RADIO_STATUS", True), ("ADSB_VEHICLE", True)]
    (msg,) = pair.rx.receive_datagram(Sender(255, 190).pack(adsb_vehicle_msg()), GCS, pair.sched.time())
    assert accepted_unsigned(msg) and msg.callsign == "TEST1234"
    # Byte streams (TCP), through pymavlink's stream parser.
    pair = Pair()
    data = pair.genuine() + Sender(255, 190).pack(radio_status_msg())
    msgs = pair.rx.receive_bytes(data[:30], GCS, pair.sched.time()) + pair.rx.receive_bytes(data[30:], GCS,
                                                                                            pair.sched.time())
    assert [(m.get_type(), accepted_unsigned(m)) for m in msgs] == [("COMMAND_LONG", False), ("RADIO_STATUS", True)]
    # A stream takes a route at once (a new TCP connection): an unsigned frame on one must not.
    pair.rx.receive_bytes(Sender(255, 190).pack(radio_status_msg()), ATTACKER, pair.sched.time())
    assert pair.rx.address_of(255) == GCS and list(pair.rx.peers) == [(255, 190)]

    sched = VirtualScheduler(50.0)
    net = VirtualNetwork(sched)
    vehicles = Signing(KEY, sched, DEFAULT_EPOCH_S)
    shared = net.attach_shared(("127.0.0.1", 14550))
    got, endpoints = [], []
    for sysid in (1, 2):
        endpoints.append(Endpoint(EndpointConfig(sysid, 1, heartbeat_interval_s=None, signing=vehicles.link())))
        shared.add(endpoints[-1], lambda msgs, src: got.extend(msgs))
    net.inject(Sender(255, 190).pack(radio_status_msg()), ATTACKER, ("127.0.0.1", 14550))
    sched.run_for(0.1)
    assert [(m.get_type(), accepted_unsigned(m)) for m in got] == [("RADIO_STATUS", True)] * 2
    assert all(ep.peers == {} and ep.destinations() == () for ep in endpoints)


def test_accepted_unsigned_is_false_without_signing():
    rx = Endpoint(EndpointConfig(1, 1, heartbeat_interval_s=None))
    msgs = rx.receive_datagram(Sender(255, 190).pack(radio_status_msg()), GCS, 0.0)
    msgs += rx.receive_datagram(Sender(255, 190).pack(mavlink.MAVLink_param_value_message(b"X", 1.0, 9, 1, 0)),
                                GCS, 0.0)  # pymavlink's decode path, not fastcodec's
    assert [accepted_unsigned(m) for m in msgs] == [False, False]
    assert rx.address_of(255) == GCS  # and unsigned traffic moves routes as it always did


def test_an_unsigned_gcs_heartbeat_is_not_datalink_liveness_even_if_allow_listed():
    """The datalink-loss failsafes watch the ground station's HEARTBEAT; a user may allow HEARTBEAT
    unsigned, but one that did not verify must not keep a vehicle from failing safe."""
    rig = SimRig(count=1, signing_key=KEY, gcs_signing_key=KEY, gcs_heartbeat=False,
                 allow_unsigned=("RADIO_STATUS", "HEARTBEAT"))
    rig.run(0.5)
    gcs_heartbeat = heartbeat_msg(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)
    rig.net.inject(Sender(255, 190).pack(gcs_heartbeat), ATTACKER, ("127.0.0.1", 14580))
    rig.run(0.1)
    assert rig.host.signing.verifier.accepted_unsigned == 1  # delivered, not refused ...
    assert rig.autopilot(1).last_gcs_heartbeat_s is None  # ... but not liveness
    rig.send(gcs_heartbeat)
    rig.run(0.1)
    assert rig.autopilot(1).last_gcs_heartbeat_s is not None


def test_endpoint_without_signing_still_accepts_unsigned():
    rx = Endpoint(EndpointConfig(1, 1, heartbeat_interval_s=None))
    assert len(rx.receive_datagram(Sender(255, 190).heartbeat(), GCS, 0.0)) == 1


def test_stream_transport_verifies_too():
    pair = Pair()
    data = pair.genuine() + Sender(255, 190).heartbeat() + pair.genuine()
    msgs = pair.rx.receive_bytes(data[:20], GCS, pair.sched.time()) + pair.rx.receive_bytes(data[20:], GCS,
                                                                                            pair.sched.time())
    assert [m.get_type() for m in msgs] == ["COMMAND_LONG", "COMMAND_LONG"]
    assert pair.rx.malformed == {"unsigned": 1}


def test_shared_link_verifies_each_frame_once():
    sched = VirtualScheduler(50.0)
    net = VirtualNetwork(sched)
    vehicles = Signing(KEY, sched, DEFAULT_EPOCH_S)
    shared = net.attach_shared(("127.0.0.1", 14550))
    got = {1: [], 2: []}
    for sysid in (1, 2):
        ep = Endpoint(EndpointConfig(sysid, 1, heartbeat_interval_s=None, signing=vehicles.link()))
        shared.add(ep, lambda msgs, src, s=sysid: got[s].extend(msgs))
    gcs_signing = Signing(KEY, sched, DEFAULT_EPOCH_S)
    gcs = Endpoint(EndpointConfig(255, 190, remotes=(("127.0.0.1", 14550),), heartbeat_interval_s=None,
                                  signing=gcs_signing.link()))
    gcs_runner = net.attach(gcs, GCS)
    gcs_runner.send(heartbeat_msg(mavlink.MAV_TYPE_GCS))  # to everyone on the link
    gcs.send(heartbeat_msg(mavlink.MAV_TYPE_GCS))
    (captured, dst), = gcs.datagrams_to_send()
    net.inject(captured, GCS, dst)
    net.inject(captured, GCS, dst)  # replayed
    sched.run_for(0.1)
    assert len(got[1]) == len(got[2]) == 2
    assert vehicles.verifier.accepted_signed == 2  # once per frame, not once per endpoint
    assert vehicles.verifier.drops == {"replayed": 1}
    assert shared.addresses[GCS].drops == {"replayed": 1}
    with pytest.raises(ValueError, match="same signing"):
        shared.add(Endpoint(EndpointConfig(3, 1, heartbeat_interval_s=None)))


# ----------------------------------------------------------------------------- scenario surface
def test_scenario_signing_table(tmp_path):
    key = tmp_path / "fleet.key"
    create_key_file(key)
    base = (ROOT / "scenarios" / "paper_4_circle.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(base + '\n[signing]\nkey_file = "fleet.key"\nallow_unsigned = ["RADIO_STATUS", "ADSB_VEHICLE"]\n')
    s = load(path)
    assert s.signing == SigningSpec(str(key), ("RADIO_STATUS", "ADSB_VEHICLE"))
    assert s.as_dict()["signing"]["key_file"] == str(key)  # the path, never the key
    for extra, message in (('key_file = "missing.key"', r"signing\.key_file: .*cannot read"),
                           ('key_file = "fleet.key"\nallow_unsigned = ["NOPE"]', r"signing\.allow_unsigned: .*'NOPE'"),
                           ('key_file = "fleet.key"\nallow_unsigned = "RADIO_STATUS"', r"signing\.allow_unsigned: expected"),
                           ('key = "fleet.key"', r"signing\.key: unknown key")):
        path.write_text(base + "\n[signing]\n" + extra + "\n")
        with pytest.raises(ScenarioError, match=message):
            load(path)
    key.chmod(0o644)
    path.write_text(base + '\n[signing]\nkey_file = "fleet.key"\n')
    with pytest.raises(ScenarioError, match=r"signing\.key_file: .*chmod 600"):
        load(path)


# ----------------------------------------------------------------------------- whole flights
def _short_scenario(tmp_path, key_path, **mission):
    s = load(ROOT / "scenarios" / "paper_4_circle.toml").with_overrides(duration_s=4.0)
    if mission:
        s = s.with_overrides(mission=dataclasses.replace(s.mission, **mission))
    return s.with_signing_key(key_path)


def _pcap_datagrams(path: Path) -> list[bytes]:
    buf = path.read_bytes()
    out, offset = [], 24  # pcap file header
    while offset < len(buf):
        incl_len = struct.unpack_from("<I", buf, offset + 8)[0]
        record = buf[offset + 16:offset + 16 + incl_len]
        out.append(record[14 + 20 + 8:])  # Ethernet + IPv4 + UDP headers
        offset += 16 + incl_len
    return out


def test_signed_formation_flight_on_the_virtual_clock(tmp_path):
    key_path = tmp_path / "fleet.key"
    key = create_key_file(key_path)
    result = run_batch(_short_scenario(tmp_path, key_path), tmp_path / "run", pcap=True)
    s = result.summary
    assert s["mission"]["phase"] == "done", s["mission"]
    assert s["formation_rms_error_m"] < 1.0 and s["max_components"] == 1
    datagrams = _pcap_datagrams(tmp_path / "run" / "flight.pcap")
    assert len(datagrams) > 1000
    link_ids = set()
    for frame in datagrams:  # every frame on the wire, both directions: one signed MAVLink 2 frame
        assert frame[0] == 0xFD and frame[2] & 0x01 and len(frame) == 10 + frame[1] + 2 + 13
        assert hashlib.sha256(key + frame[:-6]).digest()[:6] == frame[-6:]
        link_ids.add((frame[5], frame[-13]))
    assert {(255, k) for k in range(4)} | {(k + 1, k) for k in range(4)} == link_ids
    assert s["signing"]["enabled"] and s["signing"]["drops"] == {}
    assert s["signing"]["accepted_signed"] > 500 and s["signing"]["vehicles"]["drops"] == {}


def test_ground_station_with_the_wrong_key_is_reported_clearly(tmp_path):
    key_path = tmp_path / "gcs.key"
    create_key_file(key_path)
    scenario = _short_scenario(tmp_path, key_path, wait_timeout_s=5.0)
    result = run_batch(scenario, write=False, vehicle_signing_key=bytes(range(200, 232)))
    s = result.summary
    assert s["mission"]["phase"] == "aborted" and "not heard" in s["mission"]["abort_reason"]
    assert not any(ap.armed for ap in result.host.autopilots)
    # it heard every vehicle, believed none, and says why
    assert s["signing"]["drops"]["bad_signature"] > 4 and s["signing"]["accepted_signed"] == 0
    assert "sysids 1, 2, 3, 4" in s["signing"]["hint"] and "same key file" in s["signing"]["hint"]
    assert s["signing"]["vehicles"]["accepted_signed"] == 0
    events = [text for _, text in s["mission"]["events"]]
    assert any("signing: refusing frames (bad_signature)" in text for text in events)
    out = io.StringIO()
    print_summary(s, None, out)
    assert "refused: bad_signature" in out.getvalue() and "same key file" in out.getvalue()


def test_vehicle_refuses_commands_signed_with_the_wrong_key():
    """A ground station that sends to the vehicle's address (udpout) with another key: nothing it
    sends is accepted, the vehicle does not arm; with the right key the same commands work."""
    results = {}
    for name, gcs_key in (("wrong", OTHER_KEY), ("right", KEY)):
        rig = SimRig(count=1, signing_key=KEY, gcs_signing_key=gcs_key)
        rig.gcs.add_remote(("127.0.0.1", 14580))  # udpout: it need not hear the vehicle first
        rig.run(1.0)
        arm = rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, settle_s=1.5)
        results[name] = (arm, rig.autopilot(1).armed, rig.host.signing.verifier.drops.get("bad_signature", 0),
                         rig.gcs_signing.verifier.drops.get("bad_signature", 0))
    arm, armed, vehicle_refused, gcs_refused = results["wrong"]
    assert arm is not None and arm.outcome == "timed_out" and not armed
    assert vehicle_refused >= 4 and gcs_refused >= 1  # heartbeats + ARM and its retries; its telemetry
    arm, armed, vehicle_refused, gcs_refused = results["right"]
    assert arm is not None and arm.accepted and armed and vehicle_refused == 0 and gcs_refused == 0


# ----------------------------------------------------------------------------- real UDP, pymavlink peer


def test_the_ground_station_believes_no_vehicle_state_from_frames_accepted_unsigned():
    """The ground station's side: with HEARTBEAT allow-listed (a user's choice), an unsigned
    heartbeat claiming a vehicle's autopilot discovers nothing, and after the genuine vehicle went
    quiet (longer than the fleet's rebind time) unsigned frames from elsewhere neither take the
    vehicle's address nor keep it alive."""
    from gcs.fleet import REBIND_AFTER_S, Fleet
    sched = VirtualScheduler(100.0)
    gcs_signing = Signing(KEY, sched, DEFAULT_EPOCH_S, ("RADIO_STATUS", "HEARTBEAT"))
    gcs = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None, signing=gcs_signing.link()))
    fleet = Fleet(sched)
    vehicle_signing = Signing(KEY, sched, DEFAULT_EPOCH_S)
    vehicle = Endpoint(EndpointConfig(1, 1, remotes=(GCS,), heartbeat_interval_s=None,
                                      mav_type=mavlink.MAV_TYPE_QUADROTOR, autopilot=mavlink.MAV_AUTOPILOT_PX4,
                                      signing=vehicle_signing.link()))

    def receive(data, source):
        fleet.handle(gcs.receive_datagram(data, source, sched.time()), source, None)

    armed_hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                 mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3)
    receive(Sender(2, 1).pack(armed_hb), ATTACKER)  # unsigned, sysid 2: no such vehicle appears
    assert 2 not in fleet.vehicles and fleet.components == {}
    vehicle.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 3, 3))
    (data, _), = vehicle.datagrams_to_send()
    receive(data, VEHICLE)
    track = fleet.vehicles[1]
    heard = track.last_heard_s
    sched.run_for(REBIND_AFTER_S + 1.0)
    forger = Sender(1, 1)
    for _ in range(3):
        receive(forger.pack(armed_hb), ATTACKER)
        receive(forger.pack(radio_status_msg()), VEHICLE)
        sched.run_for(0.5)
    assert track.address == VEHICLE and track.last_heard_s == heard and not track.armed
    assert fleet.duplicate_sysids == {}
