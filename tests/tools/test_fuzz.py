"""The fuzzer's CI run (tools/fuzz/run.py, shorter and seeded) and properties of the vehicle's command
and setpoint handling and of the ground station's telemetry handling (hypothesis)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gcs.fleet import Fleet
from protocol.clock import VirtualScheduler
from protocol.codec import FrameParser, mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from tests.helpers import Sender
from tests.simrig import SimRig
from tools.fuzz.run import HOLD_LOCAL_NED, GcsTarget, VehicleTarget, main, obeyable, run
from tools.fuzz.generate import SETPOINT_FRAMES, VEHICLE_COMMANDS
from vehicle_sim.px4 import lround

SCENARIO = "scenarios/paper_4_circle.toml"
OTHER = ("10.9.9.9", 7777)  # unguarded: everything the endpoint accepts reaches the autopilot
FLOAT32 = st.floats(width=32, allow_nan=True, allow_infinity=True) | st.sampled_from(
    [math.nan, math.inf, -math.inf, 1e30, -1e30, 0.0, 1.0, -5.0])


def assert_clean(r: dict) -> None:
    assert r["exceptions"] == 0, r["tracebacks"][:1]
    assert r["hangs"] == 0 and r["generator_errors"] == 0
    assert r["crc_valid_fraction"] >= 0.5
    assert r["invariants"]["ok"], r["invariants"]
    assert r["ok"]


@pytest.mark.parametrize("autopilot, datagrams", [("px4", 20_000), ("ardupilot", 10_000)])
def test_seeded_fuzz_run_against_a_flying_vehicle(autopilot, datagrams):
    r = run(VehicleTarget(seed=5, autopilot=autopilot), datagrams, seed=5, rate_hz=2000.0)
    assert_clean(r)
    inv = r["invariants"]
    assert inv["during_run"]["probes"] >= 1 and inv["final"]["answers_command"]
    # The datagrams got past the checksum and into the handlers, not just the parser. (ArduCopter
    # obeys every setpoint in GUIDED, a bad one by stopping: the hostile ones are all withheld.)
    counters = inv["vehicle_counters"]
    if autopilot == "px4":
        assert counters["setpoint_refused"] > datagrams // 100
    # PX4 answers commands for sysid 0 FAILED before looking at them
    assert counters["unsupported_command"] + counters.get("command_not_for_us", 0) > datagrams // 100
    assert inv["obeyable_withheld"] > 0
    assert {"bad_crc", "truncated", "bad_incompat_flags", "empty_payload", "unknown_msgid", "mavlink1",
            "bad_prefix"} <= set(inv["hostile_address"]["drops"])


def test_seeded_fuzz_run_against_the_ground_station():
    datagrams = 20_000
    r = run(GcsTarget(seed=6, scenario_path=SCENARIO, duration_s=datagrams / 2000.0 + 5.0), datagrams, seed=6,
            rate_hz=2000.0)
    assert_clean(r)
    inv = r["invariants"]
    assert inv["during_run"]["samples"] >= 5 and inv["mission_phase"] == "formation"
    assert inv["tracks"] > 20  # hostile heartbeats made tracks of their own, which took the rest


def test_same_seed_same_datagrams_and_counts():
    a = run(VehicleTarget(seed=2), 3000, seed=2, rate_hz=2000.0)
    b = run(VehicleTarget(seed=2), 3000, seed=2, rate_hz=2000.0)
    for key in ("crc_valid_frames", "frames", "mutations"):
        assert a[key] == b[key]
    assert a["invariants"]["vehicle_counters"] == b["invariants"]["vehicle_counters"]


def test_command_line_writes_json_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "fuzz.json"
    assert main(["--target", "vehicle", "--datagrams", "2000", "--seed", "3", "--json", str(out),
                 "--crash-dir", str(tmp_path / "crashes")]) == 0
    assert '"exceptions": 0' in out.read_text() and "valid-CRC datagrams" in capsys.readouterr().out
    assert main(["--datagrams", "0"]) == 2
    assert main(["--udp", "nonsense"]) == 2
    from tools.formation_cli import main as formation
    assert formation(["fuzz", "--target", "gcs", "--datagrams", "500", "--crash-dir", str(tmp_path)]) == 0


# ---------------------------------------------------------------------- vehicle properties
@pytest.fixture(scope="module")
def flying():
    return VehicleTarget(seed=8)


@settings(max_examples=300, deadline=None)
@given(frame=st.sampled_from(SETPOINT_FRAMES) | st.integers(0, 255), mask=st.sampled_from(
    [0x0DF8, 0x0DC7, 0x0DC0, 0x0FFF, 0x0200]) | st.integers(0, 0xFFFF), values=st.lists(FLOAT32, min_size=11,
                                                                                         max_size=11))
def test_a_setpoint_replaces_the_current_one_exactly_when_it_is_well_formed(flying, frame, mask, values):
    t = flying
    data = Sender(255, 190).pack(mavlink.MAVLink_set_position_target_local_ned_message(
        0, t.sysid, 1, frame, mask, *values))
    decoded = FrameParser().feed(data)[0]
    ap = t.ap
    before, counters = ap.setpoint, ap.counters.copy()
    t.net.inject(data, OTHER, t.vehicle_address)
    if obeyable(decoded, t.sysid, ap.params.specs):
        assert ap.setpoint is not before and ap.setpoint.frame == mavlink.MAV_FRAME_LOCAL_NED  # BODY_NED: turned
        position = (decoded.x, decoded.y, decoded.z)
        if frame == mavlink.MAV_FRAME_LOCAL_NED:
            assert all(ap.setpoint.pos_ned[k] == position[k] for k in range(3) if not mask & (1 << k))
        else:
            assert np.isnan(ap.setpoint.pos_ned).all()  # PX4 ignores a position in BODY_NED
        t.net.inject(Sender(255, 190).pack(mavlink.MAVLink_set_position_target_local_ned_message(
            0, t.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, *HOLD_LOCAL_NED, 0, 0, 0, 0, 0, 0, 0, 0)),
            OTHER, t.vehicle_address)  # back to the hold setpoint
    else:
        assert ap.setpoint is before  # unchanged, and refused with a reason
        assert ap.counters["setpoint_refused"] == counters["setpoint_refused"] + 1
    assert np.allclose(ap.setpoint.pos_ned, HOLD_LOCAL_NED)


@pytest.fixture(scope="module")
def grounded():
    rig = SimRig()
    rig.run(0.5)
    return rig


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from(VEHICLE_COMMANDS) | st.integers(0, 65535),
       params=st.lists(FLOAT32, min_size=7, max_size=7), as_int=st.booleans(),
       xy=st.tuples(st.integers(-2 ** 31, 2 ** 31 - 1), st.integers(-2 ** 31, 2 ** 31 - 1)))
def test_every_command_gets_exactly_one_ack_with_a_valid_result(grounded, command, params, as_int, xy):
    rig = grounded
    acks = rig.received[(1, "COMMAND_ACK")]
    n = len(acks)
    if as_int:
        msg = mavlink.MAVLink_command_int_message(1, 1, 0, command, 0, 0, *params[:4], *xy, params[6])
    else:
        msg = mavlink.MAVLink_command_long_message(1, 1, command, 0, *params)
    rig.send(msg)  # delivered and answered at once: there is no link delay
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and lround(params[0]) not in (0, 1):
        assert len(acks) == n  # PX4's Commander leaves an unsupported ARM_DISARM param1 unanswered
        return
    assert len(acks) == n + 1
    ack = acks[-1][1]
    assert ack.command == command and ack.result in mavlink.enums["MAV_RESULT"]
    assert (ack.target_system, ack.target_component) == (255, 190)


# ---------------------------------------------------------------------- ground-station properties
def tracked_vehicle():
    sched = VirtualScheduler()
    fleet = Fleet(sched, spawn_offsets_ned_m={1: np.zeros(3)})
    ep = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
    source = ("127.0.0.1", 14580)

    def deliver(datagram):
        fleet.handle(ep.receive_datagram(datagram, source, sched.time()), source, None)
    vehicle = Sender(1, 1)
    deliver(vehicle.pack(mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)))
    return fleet, ep, vehicle, deliver


@settings(max_examples=300, deadline=None)
@given(values=st.lists(FLOAT32, min_size=6, max_size=6))
def test_local_position_with_nan_inf_or_absurd_values_never_becomes_a_fleet_position(values):
    fleet, _, vehicle, deliver = tracked_vehicle()
    deliver(vehicle.pack(mavlink.MAVLink_local_position_ned_message(100, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)))
    deliver(vehicle.pack(mavlink.MAVLink_local_position_ned_message(200, *values)))
    t = fleet.vehicles[1]
    wire = np.array(values, np.float32).astype(float)
    if np.isfinite(wire).all() and (np.abs(wire[:3]) <= 1e5).all() and (np.abs(wire[3:]) <= 1e3).all():
        assert t.p_local_ned_m.tolist() == wire[:3].tolist()
    else:
        assert t.p_local_ned_m.tolist() == [1.0, 2.0, -3.0] and t.rejected["LOCAL_POSITION_NED"] == 1
    p, v, _, _ = fleet.snapshot([1], 1.0)
    assert np.isfinite(p).all() and np.isfinite(v).all()


@settings(max_examples=200, deadline=None)
@given(steps_ms=st.lists(st.integers(1, 300), min_size=1, max_size=30), data=st.data())
def test_out_of_order_and_duplicate_packets_keep_the_newest_position(steps_ms, data):
    fleet, ep, vehicle, deliver = tracked_vehicle()
    times = np.cumsum(steps_ms).tolist()  # within 10 s: reordering, not a reboot
    packets = [vehicle.pack(mavlink.MAVLink_local_position_ned_message(t, t / 1000.0, 0.0, -5.0, 0, 0, 0))
               for t in times]  # sent in order: sequence numbers follow time
    order = data.draw(st.permutations(range(len(packets))))  # a reordering link...
    extra = data.draw(st.lists(st.sampled_from(range(len(packets))), max_size=5))  # ...that duplicates
    for k in list(order) + extra:
        deliver(packets[k])
    t = fleet.vehicles[1]
    assert t.p_local_ned_m[0] == pytest.approx(times[-1] / 1000.0)
    assert t.position_time_boot_ms == times[-1]
    peer = ep.peers[(1, 1)]
    assert peer.received == 1 + len(order) + len(extra)
    if not extra:
        assert peer.lost == 0  # every gap was filled by a late packet
    assert 0.0 <= peer.loss_ratio <= 1.0
