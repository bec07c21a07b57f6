"""The simulated PX4 autopilot at the MAVLink level, on the virtual clock (full MAVLink bytes)."""
import math
import struct

import numpy as np
import pytest

from protocol import modes
from protocol.codec import mavlink
from protocol.params import BYTEWISE, decode_value
from tests.simrig import SimRig
from vehicle_sim.setpoints import MASK_POSITION_VELOCITY, MASK_VELOCITY

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
HOME_AMSL = 488.0


def takeoff(rig, altitude_m=5.0):
    assert rig.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME_AMSL + altitude_m).accepted
    assert rig.command(ARM, 1).accepted
    rig.run(8.0)


def enter_offboard(rig, **sp):
    rig.stream(1.5, **sp)
    result = rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.0)
    rig.stream(0.5, **sp)
    return result


@pytest.fixture
def rig():
    r = SimRig()
    r.run(2.0)
    return r


def test_heartbeat_identifies_a_px4_quadrotor_in_hold(rig):
    hb = rig.msg("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    assert rig.mode() == "AUTO.LOITER" and not rig.armed()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert rig.count("HEARTBEAT") == 3  # t = 0, 1, 2


def test_default_telemetry_and_message_interval(rig):
    t0 = rig.now()
    rig.run(2.0)
    assert rig.count("LOCAL_POSITION_NED", since=t0) == 20  # 10 Hz default
    r = rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
    assert r.accepted
    t1 = rig.now()
    rig.run(2.0)
    assert rig.count("LOCAL_POSITION_NED", since=t1) == pytest.approx(100, abs=1)
    for kind in ("ATTITUDE", "SYS_STATUS", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "HOME_POSITION",
                 "POSITION_TARGET_LOCAL_NED"):
        assert rig.msg(kind) is not None, kind
    assert rig.msg("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_request_message_and_capabilities(rig):
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION).accepted
    v = rig.msg("AUTOPILOT_VERSION")
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert v.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN).accepted
    assert rig.msg("GPS_GLOBAL_ORIGIN").latitude == pytest.approx(473977420, abs=2)
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999).outcome == "unsupported"


def test_unknown_command_is_unsupported(rig):
    assert rig.command(mavlink.MAV_CMD_DO_PARACHUTE, 1).outcome == "unsupported"


def test_parameters_read_set_and_refuse(rig):
    rig.send(mavlink.MAVLink_param_request_list_message(1, 1))
    rig.run(0.2)
    values = [m for _, m in rig.received[(1, "PARAM_VALUE")]]
    names = {m.param_id for m in values}
    assert {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "MIS_TAKEOFF_ALT", "MPC_XY_P"} <= names
    assert len(values) == values[0].param_count
    # INT32 travels bytewise (PX4)
    obl = next(m for m in values if m.param_id == "NAV_DLL_ACT")
    assert obl.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert decode_value(obl.param_value, obl.param_type, BYTEWISE) == 0
    # set a float in range
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 7.5, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.run(0.2)
    assert rig.msg("PARAM_VALUE").param_id == "MIS_TAKEOFF_ALT" and rig.msg("PARAM_VALUE").param_value == 7.5
    assert rig.autopilot().params["MIS_TAKEOFF_ALT"] == 7.5
    # out of range and wrong type: refused, value unchanged, reason given
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 500.0, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", 3.0, mavlink.MAV_PARAM_TYPE_INT32))
    rig.run(0.2)
    assert rig.autopilot().params["MIS_TAKEOFF_ALT"] == 7.5
    assert any("outside" in t for t in rig.statustexts()) and any("type" in t for t in rig.statustexts())
    # an int set bytewise
    wire = struct.unpack("<f", struct.pack("<i", 3))[0]
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"NAV_DLL_ACT", wire, mavlink.MAV_PARAM_TYPE_INT32))
    rig.send(mavlink.MAVLink_param_request_read_message(1, 1, b"NAV_DLL_ACT", -1))
    rig.run(0.2)
    assert rig.autopilot().params["NAV_DLL_ACT"] == 3
    # a controller gain reaches the fleet's per-vehicle gain arrays
    rig.send(mavlink.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.run(0.2)
    field = rig.autopilot().profile.gain_param_names()["MPC_XY_P"]
    assert rig.host.fleet.gains[field][0] == pytest.approx(0.5)


def test_arm_takeoff_offboard_fly_land_disarm(rig):
    takeoff(rig, 5.0)
    assert rig.position()[2] == pytest.approx(-5.0, abs=0.2)
    assert rig.mode() == "AUTO.LOITER" and rig.armed()
    assert rig.msg("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
    assert enter_offboard(rig, x=0.0, y=0.0, z=-5.0).accepted
    assert rig.mode() == "OFFBOARD"
    rig.stream(8.0, x=4.0, y=-3.0, z=-6.0)
    x, y, z = rig.position()
    assert math.dist((x, y, z), (4.0, -3.0, -6.0)) < 0.3
    target = rig.msg("POSITION_TARGET_LOCAL_NED")
    assert (target.x, target.y, target.z) == pytest.approx((4.0, -3.0, -6.0))
    assert rig.command(mavlink.MAV_CMD_NAV_LAND).accepted
    rig.run(15.0)
    assert rig.position()[2] == pytest.approx(0.0, abs=0.05)
    assert not rig.armed() and rig.mode() == "AUTO.LAND"
    assert rig.msg("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert any("Disarmed" in t for t in rig.statustexts())


def test_offboard_refused_without_a_setpoint_stream(rig):
    takeoff(rig)
    r = rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0)
    assert r.outcome == "temporarily_rejected" and rig.mode() == "AUTO.LOITER"
    rig.stream(0.5, z=-5.0)  # streamed, but not yet for a second
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.0).outcome == "temporarily_rejected"
    rig.stream(1.0, rate_hz=1.0, z=-5.0)  # 1 Hz is below PX4's 2 Hz
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.0).outcome == "temporarily_rejected"


def test_manual_modes_need_rc(rig):
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_POSCTL, 0).outcome == "denied"
    assert any("needs RC" in t for t in rig.statustexts())


def flying_offboard_then_silent(rig):
    """Take off, fly offboard for a second of setpoints, then stop streaming: (autopilot, last setpoint time)."""
    rig.run(2.0)
    takeoff(rig)
    enter_offboard(rig, z=-5.0)
    rig.stream(1.0, x=1.0, z=-5.0)
    ap = rig.autopilot()
    return ap, ap.last_setpoint_s


def test_offboard_loss_failsafe_timing_and_action():
    rig = SimRig(params={"COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": 3.0})  # land after 3 s of hold
    ap, last_setpoint_s = flying_offboard_then_silent(rig)
    while ap.failsafe is None and rig.now() < last_setpoint_s + 5:
        rig.run(0.01)
    loss_t = ap.params["COM_OF_LOSS_T"]
    assert ap.failsafe == "no offboard setpoints"
    assert last_setpoint_s + loss_t <= rig.now() <= last_setpoint_s + loss_t + 0.2
    assert ap.profile.mode == (modes.PX4_AUTO, modes.PX4_AUTO_LOITER)
    rig.run(2.5)
    assert ap.profile.mode == (modes.PX4_AUTO, modes.PX4_AUTO_LOITER)  # still holding
    rig.run(1.0)
    assert ap.profile.mode == (modes.PX4_AUTO, modes.PX4_AUTO_LAND)
    rig.run(15.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)
    assert rig.msg("HEARTBEAT").system_status == mavlink.MAV_STATE_CRITICAL or not ap.armed


def test_datalink_loss_lands_when_configured():
    rig = SimRig(params={"NAV_DLL_ACT": 3, "COM_DL_LOSS_T": 5, "COM_FAIL_ACT_T": 0.0})
    rig.run(2.0)
    takeoff(rig)
    ap = rig.autopilot()
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())  # the GCS goes silent
    last_hb = ap.last_gcs_heartbeat_s
    while ap.profile.mode != (modes.PX4_AUTO, modes.PX4_AUTO_LAND) and rig.now() < last_hb + 10:
        rig.run(0.01)
    assert ap.failsafe == "datalink lost"
    assert last_hb + 5 <= rig.now() <= last_hb + 5 + 0.5


def _statustext_time(rig, needle: str, since: float) -> float | None:
    """When the ground-station side received the first STATUSTEXT containing `needle` after `since`."""
    return next((t for t, m in rig.received[(1, "STATUSTEXT")] if t >= since and needle in m.text), None)


def _run_until(rig, done, limit_s: float, step_s: float = 0.01) -> None:
    end = rig.now() + limit_s
    while not done() and rig.now() < end:
        rig.run(step_s)


@pytest.mark.parametrize("loss_t, act_t", [(2.5, 0.0), (0.4, 1.5), (1.0, 4.0)])
def test_offboard_loss_holds_within_loss_time_then_lands(loss_t, act_t):
    """Issue 9: hold within COM_OF_LOSS_T + 0.2 s of the last setpoint, then the configured action
    (COM_OBL_RC_ACT = 4, land) after COM_FAIL_ACT_T; non-default timeouts, so a fixed one would fail."""
    rig = SimRig(params={"COM_OF_LOSS_T": loss_t, "COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": act_t})
    ap, last_setpoint_s = flying_offboard_then_silent(rig)
    hold, land = (modes.PX4_AUTO, modes.PX4_AUTO_LOITER), (modes.PX4_AUTO, modes.PX4_AUTO_LAND)
    _run_until(rig, lambda: ap.profile.mode != (modes.PX4_OFFBOARD, 0), loss_t + 1.0)
    held_at = rig.now()
    assert last_setpoint_s + loss_t <= held_at <= last_setpoint_s + loss_t + 0.2
    assert ap.profile.mode == (land if act_t == 0 else hold)
    said = _statustext_time(rig, "Failsafe: no offboard setpoints, hold", last_setpoint_s)
    assert said is not None and said <= last_setpoint_s + loss_t + 0.2  # the ground station is told at once
    _run_until(rig, lambda: ap.profile.mode == land, act_t + 1.0)
    step_s = 0.02  # held_at and now are observed at the loop's steps, each up to one step late
    assert held_at + act_t - step_s <= rig.now() <= held_at + act_t + 0.2
    assert _statustext_time(rig, "Failsafe: no offboard setpoints, land", last_setpoint_s) is not None
    rig.run(12.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)


@pytest.mark.parametrize("dl_loss_t, act_t", [(7, 0.0), (5, 2.0)])
def test_gcs_heartbeat_loss_lands_within_timeout(dl_loss_t, act_t):
    """Issue 9: no GCS heartbeat for COM_DL_LOSS_T -> land (NAV_DLL_ACT = 3) within the timeout
    (+ COM_FAIL_ACT_T) + 0.5 s, with the timeout's value read from the parameter."""
    rig = SimRig(params={"NAV_DLL_ACT": 3, "COM_DL_LOSS_T": dl_loss_t, "COM_FAIL_ACT_T": act_t})
    rig.run(2.0)
    takeoff(rig)
    ap = rig.autopilot()
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())  # the GCS goes silent
    last_hb = ap.last_gcs_heartbeat_s
    land = (modes.PX4_AUTO, modes.PX4_AUTO_LAND)
    _run_until(rig, lambda: ap.profile.mode == land, dl_loss_t + act_t + 3.0)
    assert ap.failsafe == "datalink lost"
    assert last_hb + dl_loss_t + act_t <= rig.now() <= last_hb + dl_loss_t + act_t + 0.5
    rig.run(12.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)


def test_preflight_auto_disarm_and_disarm_in_flight_refused(rig):
    assert rig.command(ARM, 1).accepted
    rig.run(9.0)
    assert rig.armed()
    rig.run(2.0)
    assert not rig.armed()  # COM_DISARM_PRFLT = 10 s without takeoff
    takeoff(rig)
    assert rig.command(ARM, 0).outcome == "denied" and rig.armed()
    assert rig.command(ARM, 0, 21196).accepted and not rig.autopilot().armed  # forced: motors stop


def test_bad_setpoints_are_refused_and_the_vehicle_keeps_flying(rig):
    takeoff(rig)
    enter_offboard(rig, x=1.0, y=1.0, z=-5.0)
    rig.stream(4.0, x=1.0, y=1.0, z=-5.0)
    ap = rig.autopilot()
    before = ap.counters["setpoint_refused"]
    for bad in (dict(x=math.nan), dict(x=math.inf), dict(z=-1e30), dict(vx=1e6, mask=MASK_VELOCITY),
                dict(frame=mavlink.MAV_FRAME_GLOBAL), dict(mask=0x0FFF), dict(mask=0x0DF8 | (1 << 9))):
        rig.setpoint(**{"x": 1.0, "y": 1.0, "z": -5.0, **bad})
        rig.run(0.05)
    assert ap.counters["setpoint_refused"] == before + 7
    texts = rig.statustexts()
    assert any("not finite" in t for t in texts) and any("out of range" in t for t in texts)
    assert any("frame" in t for t in texts) and any("force" in t for t in texts)
    rig.setpoint(x=50.0, target_system=7)  # for another vehicle
    rig.setpoint(x=50.0, target_system=0)  # broadcast: PX4 takes setpoints addressed to it only
    rig.run(0.05)
    assert ap.counters["setpoint_not_for_us"] == 1
    assert rig.gcs.peers[(1, 1)] and rig.autopilot().ep.drops["not_for_us"] >= 1
    rig.stream(1.0, x=1.0, y=1.0, z=-5.0)
    assert math.dist(rig.position(), (1.0, 1.0, -5.0)) < 0.3
    assert rig.mode() == "OFFBOARD"


def test_random_bytes_are_counted_and_commands_still_work(rig):
    takeoff(rig)
    rng = np.random.default_rng(3)
    vehicle_address = ("127.0.0.1", 14580)
    for _ in range(300):
        junk = rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8).tobytes()
        rig.net.inject(junk, ("127.0.0.1", 14540), vehicle_address)
    assert sum(rig.autopilot().ep.malformed.values()) >= 300
    assert rig.command(mavlink.MAV_CMD_NAV_LAND).accepted


def test_velocity_and_position_velocity_setpoints(rig):
    takeoff(rig)
    enter_offboard(rig, z=-5.0)
    rig.stream(3.0, vx=1.0, vy=0.0, vz=0.0, mask=MASK_VELOCITY)
    vel = rig.msg("LOCAL_POSITION_NED")
    assert vel.vx == pytest.approx(1.0, abs=0.05) and abs(vel.vy) < 0.05
    # position + velocity feed-forward along a line: x = t, tracked with little lag
    t0 = rig.now()
    for k in range(100):
        t = rig.now() - t0
        rig.setpoint(x=5.0 + t, y=0.0, z=-5.0, vx=1.0, mask=MASK_POSITION_VELOCITY)
        rig.run(0.05)
    x, _, _ = rig.position()
    assert x == pytest.approx(5.0 + (rig.now() - t0), abs=0.15)


def test_own_local_frame_and_geodetic_position():
    rig = SimRig(spawn_ned=[[10.0, -4.0, 0.0]])
    rig.run(2.0)
    assert rig.position() == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)  # local origin = where it started
    from protocol.geo import GeoOrigin
    g = rig.msg("GLOBAL_POSITION_INT")
    north, east, down = GeoOrigin().to_ned(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
    assert (north, east) == pytest.approx((10.0, -4.0), abs=0.02)
    home = rig.msg("HOME_POSITION")
    assert (home.latitude, home.longitude) == (g.lat, g.lon)


def test_timesync_is_answered(rig):
    rig.send(mavlink.MAVLink_timesync_message(0, 123456789))
    rig.run(0.1)
    ts = rig.msg("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 > 0
