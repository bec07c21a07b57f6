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
GUIDED, LOITER, LAND, RTL, AUTO, ALT_HOLD = 4, 5, 9, 6, 3, 2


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


def landed_state(rig) -> int:
    return rig.autopilot().profile.landed_state(rig.now())


def test_only_heartbeats_and_event_pushes_until_streams_are_asked_for():
    rig = SimRig(autopilot="ardupilot")
    rig.run(11.0)
    kinds = {kind for (_, kind) in rig.received}
    assert rig.count("HEARTBEAT") == 11 + 1  # 1 Hz (t = 0..11) ...
    assert kinds == {"HEARTBEAT", "TIMESYNC", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}, kinds  # ... and pushes
    assert rig.count("HOME_POSITION") == 1 and rig.count("GPS_GLOBAL_ORIGIN") == 1  # home set
    assert rig.msg("TIMESYNC").tc1 == 0  # ArduPilot's own TIMESYNC request (every 10 s)
    assert rig.command(SET_MODE, CUSTOM, LOITER).accepted
    assert rig.count("HEARTBEAT") == 11 + 2  # a HEARTBEAT pushed on the mode change
    assert rig.command(ARM, 1).accepted
    assert rig.count("HOME_POSITION") == 2  # arming resets home


def test_request_data_stream_groups_are_arducopters():
    rig = SimRig(autopilot="ardupilot")
    rig.run(1.0)
    rig.send(mavlink.MAVLink_request_data_stream_message(0, 0, mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 10, 1))
    rig.send(mavlink.MAVLink_request_data_stream_message(0, 0, mavlink.MAV_DATA_STREAM_RAW_CONTROLLER, 10, 1))
    rig.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_EXTRA1, 10, 2))  # ignored
    rig.run(2.0)
    assert rig.count("SYS_STATUS") >= 19  # target_system 0 accepted
    for kind in ("EXTENDED_SYS_STATE", "POSITION_TARGET_LOCAL_NED", "ATTITUDE", "LOCAL_POSITION_NED"):
        assert rig.count(kind) == 0, kind
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 1e5)
    assert rig.count("POSITION_TARGET_LOCAL_NED") > 0
    assert rig.command(SET_MODE, CUSTOM, LOITER).accepted
    t0 = rig.now()
    rig.run(1.0)
    assert rig.count("POSITION_TARGET_LOCAL_NED", since=t0 + 0.01) == 0  # only while in a guided mode


def test_interval_and_request_message_results_are_arducopters(rig):
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e5).outcome == "denied"
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -2).outcome == "denied"
    assert rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 9999).outcome == "failed"
    assert (rig.msg("MESSAGE_INTERVAL").message_id, rig.msg("MESSAGE_INTERVAL").interval_us) == (9999, 0)
    assert rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).accepted
    assert rig.msg("MESSAGE_INTERVAL").interval_us == -1  # known, not streaming
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999).outcome == "failed"
    assert rig.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0).outcome == "failed"  # param1 must be 1
    start = len(rig.arrivals)
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).accepted
    order = [kind for _, kind in rig.arrivals[start:] if kind in ("COMMAND_ACK", "AUTOPILOT_VERSION")]
    assert order == ["COMMAND_ACK", "AUTOPILOT_VERSION"]  # the ACK first, the message queued after it


def test_takeoff_refusals_are_failed_and_silent(rig):
    texts = len(rig.statustexts())
    assert rig.command(SET_MODE, CUSTOM, LOITER).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5).outcome == "failed"  # not armed
    assert rig.command(ARM, 1).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 0).outcome == "failed"  # not above the current altitude
    assert rig.command(SET_MODE, CUSTOM, ALT_HOLD).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5).outcome == "failed"  # ALT_HOLD: only with param3 != 0
    int_frame6 = rig.gcs_runner.command_int(1, 1, TAKEOFF, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, z=5.0)
    rig.run(0.3)
    assert int_frame6.result.outcome == "denied"  # COMMAND_INT must be in frame 3
    assert [t for t in rig.statustexts()[texts:] if "Arm" not in t] == []
    assert rig.command(SET_MODE, CUSTOM, LOITER).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 4).accepted  # LOITER takes off too
    rig.run(8.0)
    assert rig.position()[2] == pytest.approx(-4.0, abs=0.2) and rig.mode() == "LOITER"
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 8).outcome == "failed"  # flying: not land_complete


def test_takeoff_spools_up_slews_and_stays_on_ground_until_lift_off(rig):
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.command(ARM, 1, settle_s=1.0).accepted
    assert rig.msg("HEARTBEAT").system_status == mavlink.MAV_STATE_STANDBY  # armed, but landed
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5, settle_s=0.0).accepted
    t0 = rig.now()
    rig.run(0.45)  # MOT_SPOOL_TIME = 0.5 s
    assert rig.autopilot().p_local()[2] == pytest.approx(0.0, abs=1e-3)
    assert landed_state(rig) == mavlink.MAV_LANDED_STATE_ON_GROUND
    _run_until_airborne(rig, 3.0)
    lift_off_s = rig.now() - t0
    assert 0.6 < lift_off_s < 2.5  # after the spool-up, within the throttle slew
    assert landed_state(rig) == mavlink.MAV_LANDED_STATE_TAKEOFF
    rig.run(1.0)
    assert rig.autopilot().fleet.v_ned[0, 2] > -2.5 + 0.3 or rig.now() - t0 > 2.5  # still slewing up to 2.5 m/s
    rig.run(6.0)
    assert rig.position()[2] == pytest.approx(-5.0, abs=0.2)
    assert landed_state(rig) == mavlink.MAV_LANDED_STATE_IN_AIR
    assert rig.msg("HEARTBEAT").system_status == mavlink.MAV_STATE_ACTIVE


def test_a_repeated_takeoff_goes_on_where_the_first_one_is():
    # A COMMAND_LONG retried because its ACK was lost reaches the vehicle again during the spool-up
    # and the slew: _TakeOff::start only sets the target, the spool state and throttle go on.
    lift_off_s = []
    for repeats in (1, 4):
        rig = ardupilot_rig()
        assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
        assert rig.command(ARM, 1, settle_s=1.0).accepted
        t0 = rig.now()
        for _ in range(repeats):  # every 0.3 s while still on the ground: accepted each time
            assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5, settle_s=0.0).accepted
            rig.run(0.3)
        _run_until_airborne(rig, 3.0)
        lift_off_s.append(rig.now() - t0)
        rig.run(6.0)
        assert rig.position()[2] == pytest.approx(-5.0, abs=0.2)
    assert lift_off_s[1] == pytest.approx(lift_off_s[0], abs=0.05)  # not restarted by the repeats


def _run_until_airborne(rig, limit_s):
    end = rig.now() + limit_s
    while rig.autopilot().profile.land_complete and rig.now() < end:
        rig.run(0.01)


def test_setpoint_during_spool_up_cancels_the_takeoff_then_disarm_delay():
    rig = ardupilot_rig(params={"DISARM_DELAY": 5})
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.command(ARM, 1, settle_s=0.0).accepted
    assert rig.command(TAKEOFF, 0, 0, 0, 0, 0, 0, 5, settle_s=0.0).accepted
    rig.run(0.2)
    rig.setpoint(x=0.0, y=0.0, z=-5.0)  # before lift-off: replaces the TakeOff sub-mode
    rig.run(4.5)
    assert rig.autopilot().p_local()[2] == pytest.approx(0.0, abs=1e-3) and rig.autopilot().armed
    rig.stream(1.0, z=-5.0)  # setpoints cannot lift a landed vehicle
    assert rig.autopilot().p_local()[2] == pytest.approx(0.0, abs=1e-3)
    assert not rig.autopilot().armed  # DISARM_DELAY after the cancelled takeoff, in GUIDED


def test_setpoint_frames_target_0_and_invalid_setpoints_stop(rig):
    guided_takeoff(rig)
    rig.stream(5.0, x=2.0, y=0.0, z=-5.0, target_system=0)  # broadcast: taken
    assert math.dist(rig.position(), (2.0, 0.0, -5.0)) < 0.3
    rig.setpoint(x=0.0, y=3.0, z=0.0, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED)  # from where it is
    rig.run(6.0)
    assert math.dist(rig.position(), (2.0, 3.0, -5.0)) < 0.3
    rig.stream(1.0, vx=1.0, vy=0.0, vz=0.0, mask=MASK_VELOCITY)
    texts = len(rig.statustexts())
    rig.setpoint(mask=0x0E38)  # position + acceleration, no velocity: refused -> init(true), the vehicle stops
    rig.run(2.0)
    assert abs(rig.msg("LOCAL_POSITION_NED").vx) < 0.1 and len(rig.statustexts()) == texts  # and says nothing
    assert rig.autopilot().counters["setpoint_refused"] == 1


def test_body_frame_setpoints_turn_with_the_yaw(rig):
    guided_takeoff(rig)
    rig.stream(3.0, x=0.0, y=0.0, z=-5.0, yaw=math.pi / 2, mask=0x09F8)  # face east
    rig.stream(2.0, vx=1.0, vy=0.0, vz=0.0, mask=MASK_VELOCITY, frame=mavlink.MAV_FRAME_BODY_NED)
    lp = rig.msg("LOCAL_POSITION_NED")
    assert lp.vy == pytest.approx(1.0, abs=0.1) and abs(lp.vx) < 0.1


def test_guid_timeout_keeps_the_position_of_a_position_velocity_target(rig):
    guided_takeoff(rig)
    rig.setpoint(x=6.0, y=0.0, z=-5.0, vx=1.0, mask=0x0DC0)
    rig.run(10.0)  # past GUID_TIMEOUT: velocity zeroed, the position kept
    assert math.dist(rig.position(), (6.0, 0.0, -5.0)) < 0.3
    assert abs(rig.msg("LOCAL_POSITION_NED").vx) < 0.05


def test_arming_param1_exact_and_disarm_in_flight(rig):
    assert rig.command(ARM, 0.6).outcome == "unsupported" and not rig.autopilot().armed
    guided_takeoff(rig)
    texts = len(rig.statustexts())
    assert rig.command(ARM, 0).outcome == "failed" and rig.autopilot().armed
    assert rig.statustexts()[texts:] == []  # no text
    assert rig.command(ARM, 0, 21196).accepted and not rig.autopilot().armed


def test_disarm_delay_after_landing_in_guided(rig):
    guided_takeoff(rig, 3.0)
    rig.stream(7.0, z=0.5)  # below the ground: it lands in GUIDED
    ap = rig.autopilot()
    assert ap.armed and ap.profile.land_complete and ap.profile.mode == GUIDED
    assert landed_state(rig) == mavlink.MAV_LANDED_STATE_ON_GROUND
    rig.run(3.0)
    assert ap.armed
    rig.run(9.0)  # DISARM_DELAY = 10 s at ground idle
    assert not ap.armed


def test_heartbeat_base_mode_is_arducopters(rig):
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.msg("HEARTBEAT").base_mode == 89  # STABILIZE | MANUAL_INPUT | GUIDED | CUSTOM, no AUTO
    assert rig.command(ARM, 1).accepted
    rig.run(1.0)
    assert rig.msg("HEARTBEAT").base_mode == 217
    assert rig.command(SET_MODE, CUSTOM, LAND).accepted
    assert not rig.msg("HEARTBEAT").base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED


def test_the_gcs_is_who_has_sysid_mygcs():
    rig = ardupilot_rig(params={"FS_GCS_ENABLE": 5, "SYSID_MYGCS": 200})  # our GCS (255) is not it
    guided_takeoff(rig)
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())
    rig.run(8.0)
    assert rig.autopilot().failsafe is None and rig.autopilot().last_gcs_heartbeat_s is None
    rig = ardupilot_rig(params={"FS_GCS_ENABLE": 5}, gcs_heartbeat=False)
    rig.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, 0, 0, 0, 0, 3))  # type is ignored
    rig.run(0.1)
    assert rig.autopilot().last_gcs_heartbeat_s is not None


def test_gcs_failsafe_armed_on_the_ground_disarms_and_blocks_arming():
    rig = ardupilot_rig(params={"FS_GCS_ENABLE": 1, "FS_GCS_TIMEOUT": 3.0, "DISARM_DELAY": 0})
    assert rig.command(SET_MODE, CUSTOM, GUIDED).accepted
    assert rig.command(ARM, 1).accepted
    heartbeat = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    rig.gcs.streams.set_interval(heartbeat, -1, rig.now())
    rig.run(4.5)
    assert not rig.autopilot().armed and rig.autopilot().profile.mode == GUIDED  # disarmed, no RTL
    assert rig.command(ARM, 1).outcome == "failed" and "Arm: GCS failsafe on" in rig.statustexts()
    assert rig.msg("HEARTBEAT").system_status == mavlink.MAV_STATE_CRITICAL
    rig.gcs.streams.set_interval(heartbeat, 1e6, rig.now())
    rig.run(1.5)
    assert "GCS Failsafe Cleared" in rig.statustexts() and rig.command(ARM, 1).accepted
