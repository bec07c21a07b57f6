"""Hostile input at a flying simulated vehicle, end to end (issue 9's list): cut payloads, a length-0
setpoint, NaN/Inf/1e30 command parameters, a flood of valid-CRC junk; the vehicle answers, counts
and keeps holding its setpoint.

Covered elsewhere: inflated length byte, unknown incompat flags, length 0 at the codec
(tests/protocol/test_malformed.py); NaN/Inf/1e30 setpoint fields and wrong target_system at the vehicle
(tests/vehicle_sim/test_px4_profile.py::test_bad_setpoints_are_refused_and_the_vehicle_keeps_flying); sysid 0
(tests/protocol/test_endpoint.py::test_sysid_zero_and_our_own_echo_are_dropped).
"""
import math
import struct

import numpy as np
import pytest

from protocol import layout
from protocol.codec import mavlink, new_mav
from tests.helpers import command_long_msg
from tests.simrig import SimRig
from tests.protocol.test_malformed import with_valid_crc
from tools.fuzz.run import HOLD_LOCAL_NED, HOSTILE, VehicleTarget
from tools.fuzz.generate import DatagramFactory, FastRandom, Generator

OTHER = ("10.9.9.9", 7777)  # a second, unguarded source address on the vehicle's link


@pytest.fixture(scope="module")
def flying():
    """A PX4 vehicle holding HOLD_LOCAL_NED in OFFBOARD, a genuine GCS streaming that setpoint."""
    return VehicleTarget(seed=3)


def far_setpoint(target_system: int = 1):
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, target_system, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, 30.0, 30.0, -20.0, 0, 0, 0, 0, 0, 0, 0, 0)


def with_payload_cut(msg, length: int) -> bytes:
    """`msg` packed as the GCS with its payload cut to `length` bytes and a checksum that fits."""
    data = bytearray(msg.pack(new_mav(255, 190)))
    header = bytearray(data[:10])
    header[1] = length
    return with_valid_crc(header + data[10:10 + length] + b"\0\0", msg.crc_extra)


def assert_still_holding(t: VehicleTarget) -> None:
    t.advance(0.5)
    assert np.allclose(t.ap.setpoint.pos_ned, HOLD_LOCAL_NED)
    assert t.error_m() < 0.3 and t.ap.armed and t._external()


@pytest.mark.parametrize("length", [1, 12, 48, 50, 51, 52])
def test_truncated_payload(flying, length):
    # MAVLink 2 drops trailing zero bytes and receivers zero-fill them, so a cut payload with a fixed
    # checksum decodes: here x, y survive while type_mask, target and frame read 0 (frame 0 = GLOBAL).
    # Whatever it decodes as, it must not become the setpoint.
    refused = flying.ap.counters["setpoint_refused"] + flying.ap.counters["setpoint_not_for_us"]
    flying.net.inject(with_payload_cut(far_setpoint(), length), OTHER, flying.vehicle_address)
    assert flying.ap.counters["setpoint_refused"] + flying.ap.counters["setpoint_not_for_us"] == refused + 1
    assert_still_holding(flying)


def test_length_0_set_position_target_local_ned_is_not_flown_to_0_0_0(flying):
    # Length 0 would decode as all zeros: fly to 0,0,0 in frame 0. The codec refuses it outright.
    before = flying.ap.counters.copy()
    flying.net.inject(with_payload_cut(far_setpoint(), 0), OTHER, flying.vehicle_address)
    assert flying.host.endpoints[0].addresses[OTHER].drops["empty_payload"] == 1
    assert flying.ap.counters["setpoint_refused"] == before["setpoint_refused"]  # never reached the autopilot
    assert_still_holding(flying)


@pytest.mark.parametrize("kind", ["COMMAND_LONG", "COMMAND_INT"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30])
def test_nan_inf_1e30_command_params_are_answered_not_raised(kind, value):
    # Found by the fuzzer: int(NaN) in the mode and disarm handlers, COMMAND_INT without param5-7,
    # int(inf) and out-of-range intervals in the message-interval commands.
    rig = SimRig()
    rig.run(0.5)  # the ground station learns where the vehicle is
    commands = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_TAKEOFF,
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL,
                mavlink.MAV_CMD_REQUEST_MESSAGE)
    sent = 0
    for command in commands:
        for k in range(7):
            params = [0.0] * 7
            params[k] = value
            if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and k != 1:
                params[0] = 0.0  # disarm: param2 is the force flag
            if kind == "COMMAND_LONG":
                msg = command_long_msg(1, command, *params, target_component=1)
            else:
                msg = mavlink.MAVLink_command_int_message(1, 1, 0, command, 0, 0, *params[:4], 0, 0, params[6])
            rig.send(msg)
            sent += 1
    rig.run(0.1)
    acks = [m for _, m in rig.received[(1, "COMMAND_ACK")]]
    assert len(acks) == sent
    assert all(a.result in mavlink.enums["MAV_RESULT"] for a in acks)


def test_floods():
    # 20,000 valid-CRC junk datagrams in 4 s from one hostile address (5 kHz, 50 per control tick),
    # none claiming the ground station's id: the 20 Hz genuine stream still gets through.
    t = VehicleTarget(seed=4)  # a fresh one: the peer statistics below start clean
    ep = t.host.endpoints[0]
    genuine = ("127.0.0.1", layout.gcs_port(0))
    rng = FastRandom(np.random.default_rng(11))
    factory = DatagramFactory(Generator(rng, 1, (), "vehicle", HOLD_LOCAL_NED, protected=(255,)), rng,
                              p_fix_crc=1.0)
    setpoints_before, genuine_before = t.ap.counters["setpoints"], ep.addresses[genuine].datagrams
    hostile_before = ep.addresses[HOSTILE].datagrams if HOSTILE in ep.addresses else 0
    peer = ep.peers[(255, 190)]
    lost_before, reordered_before = peer.lost, peer.reordered
    for _ in range(400):
        for _ in range(50):
            t.deliver(factory.datagram(), t.vehicle_address)
        t.advance(0.01)
    assert factory.crc_valid_fraction > 0.85  # the rest: random bytes, datagrams cut short
    assert ep.addresses[HOSTILE].datagrams - hostile_before == 20_000  # the flood, accounted to its address
    assert sum(ep.addresses[HOSTILE].drops.values()) > 1000
    assert ep.addresses[genuine].datagrams - genuine_before >= 80  # 4 s of 20 Hz setpoints (+ heartbeats)
    assert sum(ep.addresses[genuine].drops.values()) == 0
    assert (peer.lost, peer.reordered) == (lost_before, reordered_before)  # the genuine sequence is intact
    assert t.ap.counters["setpoints"] - setpoints_before >= 78  # 20 Hz for 4 s, give or take the phase
    assert_still_holding(t)


def test_valid_crc_helper_matches_pymavlink():
    # The regression frames above rely on with_valid_crc producing checksums pymavlink accepts.
    frame = with_payload_cut(far_setpoint(), 53)
    msg = new_mav(0, 0).decode(bytearray(frame))
    assert (msg.x, msg.coordinate_frame) == (30.0, mavlink.MAV_FRAME_LOCAL_NED)
    assert struct.unpack("<H", frame[-2:])[0] == mavlink.x25crc(frame[1:-2] + bytes((msg.crc_extra,))).crc
