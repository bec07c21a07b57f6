"""The ArduPilot Copter profile (GUIDED, C-cast parameters, GUID_TIMEOUT, GCS failsafe)."""
import math

import pytest

from protocol.codec import mavlink
from protocol.params import C_CAST, decode_value
from tests.simrig import SimRig
from vehicle_sim.setpoints import MASK_VELOCITY

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
GUIDED, LOITER, LAND, RTL, AUTO = 4, 5, 9, 6, 3


def request_streams(rig, hz: int = 10) -> None:
    """What a ground station does first with ArduCopter: every stream rate is 0 until asked."""
    rig.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL, hz, 1))
    for msg_id in (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
        rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, settle_s=0.0)
    rig.run(0.3)


def ardupilot_rig(**kw) -> SimRig:
    r = SimRig(autopilot="ardupilot", **kw)
    r.run(2.0)
    request_streams(r)
    return r


@pytest.fixture
def rig():
    return ardupilot_rig()


def guided_takeoff(rig, altitude_m=5.0):
    """ArduCopter's order: GUIDED, arm, NAV_TAKEOFF, the climb, and setpoints only after it."""
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.command(ARM, 1).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m).accepted
    rig.run(8.0)


def test_heartbeat_is_arducopter(rig):
    hb = rig.msg("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR,
                                                       mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
    assert rig.mode() == "STABILIZE"


def test_guided_takeoff_fly_land(rig):
    guided_takeoff(rig)
    assert rig.mode() == "GUIDED" and rig.armed()
    assert rig.position()[2] == pytest.approx(-5.0, abs=0.2)
    rig.stream(8.0, x=3.0, y=4.0, z=-5.0)
    assert math.dist(rig.position(), (3.0, 4.0, -5.0)) < 0.3
    assert rig.command(mavlink.MAV_CMD_NAV_LAND).accepted and rig.mode() == "LAND"
    rig.run(15.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)


def test_takeoff_outside_guided_or_disarmed_fails(rig):
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5).outcome == "failed"
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5).outcome == "failed"  # not armed


def test_setpoints_ignored_outside_guided(rig):
    guided_takeoff(rig)
    assert rig.command(SET_MODE, CUSTOM, LOITER).accepted
    before = rig.position()
    rig.stream(4.0, x=6.0, y=0.0, z=-5.0)
    assert math.dist(rig.position(), before) < 0.1
    assert rig.autopilot().counters["setpoint_ignored_not_guided"] > 0


def test_position_target_is_held_without_a_stream(rig):
    guided_takeoff(rig)
    rig.setpoint(x=2.0, y=2.0, z=-5.0)
    rig.run(12.0)  # well past GUID_TIMEOUT: position targets never time out
    assert math.dist(rig.position(), (2.0, 2.0, -5.0)) < 0.3
    assert rig.mode() == "GUIDED"


def test_velocity_target_stops_after_guid_timeout(rig):
    guided_takeoff(rig)
    rig.setpoint(vx=1.0, vy=0.0, vz=0.0, mask=MASK_VELOCITY)
    rig.run(2.0)
    assert rig.msg("LOCAL_POSITION_NED").vx == pytest.approx(1.0, abs=0.1)
    rig.run(3.0)  # GUID_TIMEOUT = 3 s after the only setpoint
    x_stop = rig.position()[0]
    rig.run(3.0)
    assert abs(rig.msg("LOCAL_POSITION_NED").vx) < 0.05
    assert rig.position()[0] == pytest.approx(x_stop, abs=0.6)


def test_arming_refused_in_land_mode(rig):
    assert rig.command(SET_MODE, CUSTOM, LAND).accepted
    assert rig.command(ARM, 1).outcome == "failed"  # ArduCopter: FAILED, never DENIED
    assert "Arm: LAND mode not armable" in rig.statustexts()
    assert rig.command(SET_MODE, CUSTOM, AUTO).accepted  # disarmed: init's checks are skipped
    assert rig.command(ARM, 1).outcome == "failed" and "Arm: AUTO mode not armable" in rig.statustexts()
    assert rig.command(SET_MODE, CUSTOM, 17).accepted  # BRAKE
    assert rig.command(ARM, 1).outcome == "failed" and "Arm: BRAKE mode not armable" in rig.statustexts()


def test_parameters_are_c_cast(rig):
    rig.send(mavlink.MAVLink_param_request_read_message(1, 1, b"DISARM_DELAY", -1))
    rig.run(0.2)
    pv = rig.msg("PARAM_VALUE")
    assert pv.param_id == "DISARM_DELAY" and pv.param_value == 10.0
    assert decode_value(pv.param_value, pv.param_type, C_CAST) == 10
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"FS_GCS_ENABLE", 5.0, mavlink.MAV_PARAM_TYPE_INT32))
    rig.run(0.2)
    assert rig.autopilot().params["FS_GCS_ENABLE"] == 5


def test_request_data_stream_sets_rates():
    rig = SimRig(autopilot="ardupilot")
    rig.run(2.0)
    rig.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 25, 1))
    rig.run(0.1)
    t0 = rig.now()
    rig.run(2.0)
    assert rig.count("LOCAL_POSITION_NED", since=t0) == pytest.approx(50, abs=1)
    rig.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 0, 0))
    rig.run(0.1)
    t1 = rig.now()
    rig.run(2.0)
    assert rig.count("LOCAL_POSITION_NED", since=t1) == 0


def test_gcs_failsafe_lands():
    rig = ardupilot_rig(params={"FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": 3.0})
    guided_takeoff(rig)
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())
    last = rig.autopilot().last_gcs_heartbeat_s
    profile = rig.autopilot().profile
    while profile.mode != LAND and rig.now() < last + 8:
        rig.run(0.02)
    assert profile.mode == LAND and rig.autopilot().failsafe == "GCS lost"
    assert last + 3.0 <= rig.now() <= last + 3.5


@pytest.mark.parametrize("timeout_s", [2.5, 9.0])
def test_gcs_failsafe_lands_within_its_timeout(timeout_s):
    """Issue 9: FS_GCS_ENABLE = 5 (land) within FS_GCS_TIMEOUT + 0.5 s of the last GCS heartbeat, for
    non-default timeouts; the vehicle then lands and disarms."""
    rig = ardupilot_rig(params={"FS_GCS_ENABLE": 5, "FS_GCS_TIMEOUT": timeout_s})
    guided_takeoff(rig)
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())
    ap = rig.autopilot()
    last = ap.last_gcs_heartbeat_s
    while ap.profile.mode != LAND and rig.now() < last + timeout_s + 3:
        rig.run(0.01)
    assert ap.profile.mode == LAND and ap.failsafe == "GCS lost"
    assert last + timeout_s <= rig.now() <= last + timeout_s + 0.5
    rig.run(15.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)


def test_shared_link_serves_several_vehicles():
    from protocol.clock import VirtualScheduler
    from protocol.endpoint import Endpoint, EndpointConfig
    from protocol.netsim import VirtualNetwork
    from vehicle_sim.host import HostConfig, VehicleHost

    sched = VirtualScheduler()
    net = VirtualNetwork(sched)
    host = VehicleHost(HostConfig(count=3), sched)
    gcs_addr = ("127.0.0.1", 14550)
    host.attach_virtual_shared(net, ("127.0.0.1", 14555), gcs_addr)
    gcs = Endpoint(EndpointConfig(255, 190, command_timeout_s=0.3))
    runner = net.attach(gcs, gcs_addr)
    host.start()
    sched.run_until(2.0)
    assert sorted(gcs.peers) == [(1, 1), (2, 1), (3, 1)]
    assert {p.address for p in gcs.peers.values()} == {("127.0.0.1", 14555)}
    pending = runner.command_long(2, 1, ARM, [1])
    sched.run_until(2.5)
    assert pending.result.accepted
    assert [ap.armed for ap in host.autopilots] == [False, True, False]
