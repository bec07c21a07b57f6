"""Hostile input at the ground station's fleet: NaN/Inf/1e30 telemetry never becomes a position, two
vehicles claiming one sysid are told apart and reported, a vehicle that reconnects from a new port is not one."""
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.fleet import REBIND_AFTER_S, Fleet
from protocol import layout
from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.netsim import VirtualNetwork
from tests.helpers import Sender
from vehicle_sim.host import HostConfig, VehicleHost


def fleet_with_track():
    sched = VirtualScheduler()
    fleet = Fleet(sched, spawn_offsets_ned_m={1: np.zeros(3)})
    ep = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
    vehicle = Sender(1, 1)
    source = ("127.0.0.1", 14580)

    def feed(msg):
        fleet.handle(ep.receive_datagram(vehicle.pack(msg), source, sched.time()), source, None)
    feed(mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3))
    feed(mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3))
    return fleet, feed


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30])
@pytest.mark.parametrize("field", range(6))
def test_nan_inf_1e30_telemetry_never_becomes_a_fleet_position(field, value):
    fleet, feed = fleet_with_track()
    values = [5.0, 5.0, -5.0, 0.0, 0.0, 0.0]
    values[field] = value
    feed(mavlink.MAVLink_local_position_ned_message(2000, *values))
    feed(mavlink.MAVLink_attitude_message(2000, value, 0.0, 0.0, 0.0, 0.0, 0.0))
    feed(mavlink.MAVLink_home_position_message(473977420, 85455940, 488000, value, 0.0, 0.0, [1, 0, 0, 0],
                                               0.0, 0.0, 0.0, 0))
    t = fleet.vehicles[1]
    assert t.p_local_ned_m.tolist() == [1.0, 2.0, -3.0]
    assert np.allclose(t.v_ned_m_s, [0.1, 0.2, 0.3]) and np.isfinite(t.attitude_rad).all()
    assert t.rejected["LOCAL_POSITION_NED"] == 1 and t.rejected["HOME_POSITION"] == 1
    assert t.rejected["ATTITUDE"] == 1
    p, v, _, _ = fleet.snapshot([1], 0.0)
    assert p.tolist() == [[1.0, 2.0]] and np.isfinite(v).all()


def two_vehicles_one_sysid(across_links: bool):
    """Two simulated vehicles that are both sysid 1, at 127.0.0.1 and 127.0.0.2 (spawned 10 m apart);
    the second sends to the first's ground-station port (one shared link) or to another one."""
    sched = VirtualScheduler()
    net = VirtualNetwork(sched, seed=1)
    a = VehicleHost(HostConfig(count=1), sched)
    a.attach_virtual(net, host="127.0.0.1")
    b = VehicleHost(HostConfig(count=1, spawn_ned=[[10.0, 0.0, 0.0]]), sched)
    ep_b = b.endpoints[0]
    ep_b.add_remote(("127.0.0.1", layout.gcs_port(1 if across_links else 0)))
    b.add_runner(net.attach(ep_b, ("127.0.0.2", layout.vehicle_port(0)), b.autopilots[0].on_messages, timers=False))
    fleet = Fleet(sched)
    for port in {layout.gcs_port(0), layout.gcs_port(1)}:
        runner = net.attach(Endpoint(EndpointConfig(255, 190)), ("127.0.0.1", port))
        runner.on_messages = fleet.runner_handler(runner)
    a.start()
    sched.run_for(0.05)  # a speaks first
    b.start()
    sched.run_for(5.0)
    return fleet, a


@pytest.mark.parametrize("across_links", [False, True], ids=["one_shared_link", "across_links"])
def test_two_vehicles_claiming_one_sysid(across_links):
    fleet, a = two_vehicles_one_sysid(across_links)
    assert fleet.duplicate_sysids == {1: ["127.0.0.1:14580", "127.0.0.2:14580"]}
    assert len(fleet.duplicate_sysid_warnings) == 1 and "sysid 1" in fleet.duplicate_sysid_warnings[0]
    t = fleet.vehicles[1]
    assert t.rejected["duplicate_sysid"] > 50  # everything the second one sent was kept out of the track
    lat, lon, _ = a.autopilots[0].origin.to_geodetic(0.0, 0.0, 0.0)
    assert t.home_geo[:2] == pytest.approx((lat, lon), abs=1e-7)  # the track still follows the first


def test_two_vehicles_claiming_one_sysid_reach_the_summary():
    from gcs.runlog import RunRecorder
    from gcs.scenario import load
    from gcs.station import GroundStation

    fleet, _ = two_vehicles_one_sysid(across_links=False)
    scenario = load(Path(__file__).resolve().parents[2] / "scenarios" / "paper_4_circle.toml")
    station = GroundStation(scenario, fleet.clock, fleet, lambda t: t.runner if t else None)
    summary = RunRecorder(None, scenario).summary(station, wall_time_s=1.0, clock="virtual")
    assert summary["duplicate_sysids"] == {"1": ["127.0.0.1:14580", "127.0.0.2:14580"]}


def test_a_vehicle_that_reconnects_from_a_new_port_is_not_a_duplicate():
    sched = VirtualScheduler()
    fleet = Fleet(sched)
    ep = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
    vehicle = Sender(1, 1)
    hb = mavlink.MAVLink_heartbeat_message(2, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    for source in (("127.0.0.1", 14580), ("127.0.0.1", 14999)):
        fleet.handle(ep.receive_datagram(vehicle.pack(hb), source, sched.time()), source, None)
        sched.run_for(REBIND_AFTER_S + 0.5)
    assert fleet.duplicate_sysids == {} and fleet.vehicles[1].address == ("127.0.0.1", 14999)




# ---------------------------------------------------------------------------- clocks (TIMESYNC)


def test_timesync_answers_to_requests_we_never_sent_are_not_our_round_trips():
    fleet, feed = fleet_with_track()
    track = fleet.vehicles[1]
    ages, horizons = fleet.timing([1], 0.0)
    assert math.isnan(horizons[0])  # no clock yet: no uplink known (not a latency of 0)
    feed(mavlink.MAVLink_timesync_message(5_000_000_000, 123))  # nobody asked with ts1 = 123
    assert track.clock.not_ours == 1 and track.clock.offset_s is None
    fleet.timesync_sent(777, 0.0)
    fleet.clock.run_for(0.1)
    feed(mavlink.MAVLink_timesync_message(int(30.05e9), 777))  # its clock 30.05 s at our 0.05 s
    assert track.clock.offset_s == pytest.approx(30.0) and track.rtt_s == pytest.approx(0.1)
    # A replay of that answer later is no round trip of 0.1 s, and a forged clock is not believed.
    fleet.clock.run_for(20.0)
    feed(mavlink.MAVLink_timesync_message(int(99e9), 777))
    assert track.clock.offset_s == pytest.approx(30.0)


def test_a_reboot_seen_in_the_stamps_forgets_the_clock_a_wrap_does_not():
    fleet, feed = fleet_with_track()
    track = fleet.vehicles[1]
    fleet.timesync_sent(1, 0.0)
    feed(mavlink.MAVLink_timesync_message(int(1.0e9), 1))
    assert track.clock.offset_s is not None
    feed(mavlink.MAVLink_local_position_ned_message(500, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))  # 1000 ms -> 500: reordering
    assert track.out_of_order == 1 and track.clock.offset_s is not None
    feed(mavlink.MAVLink_local_position_ned_message(20, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))  # still within 10 s: reordering
    feed(mavlink.MAVLink_local_position_ned_message(600_000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))  # 10 min up
    assert track.clock.offset_s is not None
    feed(mavlink.MAVLink_local_position_ned_message(40, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))  # 10 min -> 40 ms: rebooted
    assert track.clock.offset_s is None and track.clock.resets == 1
    # 49.7 days up: time_boot_ms wraps round, the (64-bit) TIMESYNC clock does not.
    wrap_s = 2 ** 32 / 1000.0
    fleet.timesync_sent(2, 0.0)
    feed(mavlink.MAVLink_timesync_message(int((wrap_s + 3.0) * 1e9), 2))  # its clock 3 s past the wrap
    feed(mavlink.MAVLink_local_position_ned_message(0xFFFFFFFF - 5_000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    feed(mavlink.MAVLink_local_position_ned_message(2_900, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    assert track.clock.resets == 1  # not a reboot
    assert track.position_taken_s(0.0) == pytest.approx(-0.1 + 0.0005, abs=1e-6)  # taken 0.1 s ago
