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


def now_mode(rig) -> str:
    """The mode the vehicle is in now (the heartbeat shows it within a second)."""
    return modes.PX4_MODE_NAMES.get(rig.autopilot().profile.mode, str(rig.autopilot().profile.mode))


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
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999).outcome == "denied"  # PX4: not sent -> DENIED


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
    # disarmed, PX4 returns to the last mode selected that allows arming (onDisarm)
    assert not rig.armed() and rig.mode() == "OFFBOARD"
    assert rig.msg("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    assert "Disarmed by landing" in rig.statustexts()


def test_offboard_refused_armed_without_a_fresh_setpoint(rig):
    takeoff(rig)
    r = rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0)
    assert r.outcome == "temporarily_rejected" and now_mode(rig) == "AUTO.LOITER"
    assert "Switching to Offboard is currently not available" in rig.statustexts()  # asked from compid 190
    rig.setpoint(z=-5.0)
    rig.run(1.0)  # COM_OF_LOSS_T = 1 s: that setpoint is no longer fresh
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.2).outcome == "temporarily_rejected"


def test_offboard_entered_with_one_setpoint_no_stream(rig):
    """offboardCheck.cpp: one valid setpoint newer than COM_OF_LOSS_T, no rate, no streaming time
    (MAVSDK's offboard.start() right after one set_position_ned)."""
    takeoff(rig)
    rig.setpoint(x=1.0, z=-5.0)
    rig.run(0.05)
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.1).accepted
    assert rig.autopilot().profile.mode == (modes.PX4_OFFBOARD, 0)


def test_offboard_while_disarmed_accepted_then_arming_needs_a_setpoint(rig):
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0).accepted  # any mode while disarmed
    assert now_mode(rig) == "OFFBOARD" and not rig.autopilot().armed
    assert rig.command(ARM, 1).outcome == "temporarily_rejected" and not rig.autopilot().armed
    texts = rig.statustexts()
    assert "Arming denied: Resolve system health failures first" in texts and "No offboard signal" in texts
    rig.setpoint(x=0.0, y=0.0, z=-3.0)
    assert rig.command(ARM, 1, settle_s=0.1).accepted
    rig.stream(6.0, z=-3.0)
    assert rig.position()[2] == pytest.approx(-3.0, abs=0.2) and now_mode(rig) == "OFFBOARD"


def test_manual_modes_selectable_disarmed_refused_armed(rig):
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_POSCTL, 0).accepted and now_mode(rig) == "POSCTL"
    assert rig.command(ARM, 1).outcome == "temporarily_rejected"  # no manual control input
    assert "No manual control input" in rig.statustexts()
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_AUTO, modes.PX4_AUTO_LOITER).accepted
    takeoff(rig)
    r = rig.command(SET_MODE, CUSTOM, modes.PX4_ALTCTL, 0)
    assert r.outcome == "temporarily_rejected" and now_mode(rig) == "AUTO.LOITER"
    assert "Switching to Altitude is currently not available" in rig.statustexts()


def test_do_set_mode_decoding_as_commander(rig):
    assert rig.command(SET_MODE, CUSTOM, 0, 0).accepted and now_mode(rig) == "AUTO.LOITER"  # unknown main: no-op
    assert rig.command(SET_MODE, CUSTOM, 9, 0).accepted and now_mode(rig) == "AUTO.LOITER"
    assert rig.command(SET_MODE, 0, modes.PX4_OFFBOARD, 0).accepted and now_mode(rig) == "AUTO.LOITER"  # no flag
    r = rig.command(SET_MODE, CUSTOM, modes.PX4_AUTO, modes.PX4_AUTO_READY)
    assert r.outcome == "temporarily_rejected" and "Unsupported auto mode" in rig.statustexts()
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_AUTO, 0).accepted and now_mode(rig) == "AUTO.MISSION"
    manual_guided = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    assert rig.command(SET_MODE, manual_guided, 0, 0).accepted and now_mode(rig) == "POSCTL"


def test_set_mode_message_is_acked_as_do_set_mode_and_takes_target_0(rig):
    rig.send(mavlink.MAVLink_set_mode_message(0, CUSTOM, modes.px4_custom_mode(modes.PX4_AUTO, modes.PX4_AUTO_LAND)))
    rig.run(0.2)
    ack = rig.msg("COMMAND_ACK")
    assert (ack.command, ack.result) == (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert now_mode(rig) == "AUTO.LAND"


def test_arming_refused_in_land_and_rtl(rig):
    for command, mode in ((mavlink.MAV_CMD_NAV_LAND, "AUTO.LAND"), (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, "AUTO.RTL")):
        assert rig.command(command).accepted and now_mode(rig) == mode  # accepted while disarmed
        assert rig.command(ARM, 1).outcome == "temporarily_rejected" and not rig.autopilot().armed
    assert "Mode not suitable for arming" in rig.statustexts()
    assert "Landing at current position" in rig.statustexts() and "Returning to launch" in rig.statustexts()


def test_arm_param1_is_rounded_and_others_get_no_ack(rig):
    assert rig.command(ARM, 0.6).accepted and rig.autopilot().armed  # lroundf(0.6) = 1
    assert rig.command(ARM, 0.4).accepted and not rig.autopilot().armed  # lroundf(0.4) = 0
    acks = rig.count("COMMAND_ACK")
    assert rig.command(ARM, 2.0, settle_s=1.5).outcome == "timed_out" and not rig.autopilot().armed
    assert rig.command(ARM, -1.0, settle_s=1.5).outcome == "timed_out"
    assert rig.count("COMMAND_ACK") == acks  # Commander leaves UNSUPPORTED unanswered
    assert "Unsupported ARM_DISARM param: 2.000" in rig.statustexts()


def test_commands_for_system_0_fail_except_the_two_requests(rig):
    t0 = rig.now()
    rig.send(mavlink.MAVLink_command_long_message(0, 0, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    rig.send(mavlink.MAVLink_command_long_message(0, 0, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0,
                                                  0, 0, 0, 0))
    rig.run(0.3)
    acks = {m.command: m.result for t, m in rig.received[(1, "COMMAND_ACK")] if t >= t0}
    assert acks == {ARM: mavlink.MAV_RESULT_FAILED, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                    mavlink.MAV_RESULT_ACCEPTED}
    assert not rig.autopilot().armed and rig.msg("AUTOPILOT_VERSION") is not None


def test_stream_command_results_as_px4(rig):
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100000).outcome == "failed"
    assert rig.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 100000).outcome == \
        "failed"
    assert rig.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 9999).accepted
    interval = rig.msg("MESSAGE_INTERVAL")
    assert (interval.message_id, interval.interval_us) == (9999, 0)
    assert rig.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999).outcome == "denied"


def test_takeoff_altitude_is_clamped_never_refused(rig):
    assert rig.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME_AMSL - 20.0).accepted
    assert now_mode(rig) == "AUTO.TAKEOFF"
    assert rig.command(ARM, 1).accepted
    rig.run(3.0)
    assert "Already higher than takeoff altitude" in rig.statustexts()
    assert rig.position()[2] == pytest.approx(0.0, abs=0.05) and now_mode(rig) == "AUTO.TAKEOFF"
    rig.run(8.0)
    assert not rig.autopilot().armed and "Disarmed by auto preflight disarming" in rig.statustexts()
    takeoff(rig, 4.0)
    assert rig.command(TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, HOME_AMSL + 6.0).accepted  # flying: too
    rig.run(4.0)
    assert rig.position()[2] == pytest.approx(-6.0, abs=0.2) and now_mode(rig) == "AUTO.LOITER"


def test_auto_disarm_in_every_mode_and_zero_disables():
    rig = SimRig(params={"COM_DISARM_PRFLT": 0.0})
    rig.run(1.0)
    assert rig.command(ARM, 1).accepted
    rig.run(15.0)
    assert rig.autopilot().armed  # 0 disables (PX4 tests > 0)
    rig = SimRig()
    rig.run(1.0)
    rig.setpoint(z=0.0)  # OFFBOARD on the ground: no takeoff
    assert rig.command(SET_MODE, CUSTOM, modes.PX4_OFFBOARD, 0, settle_s=0.0).accepted
    assert rig.command(ARM, 1, settle_s=0.1).accepted
    rig.stream(9.5, z=0.0)
    assert rig.autopilot().armed
    rig.stream(1.0, z=0.0)
    assert not rig.autopilot().armed and "Disarmed by auto preflight disarming" in rig.statustexts()


def test_land_disarm_after_landing_in_offboard(rig):
    takeoff(rig, 3.0)
    enter_offboard(rig, z=-3.0)
    rig.stream(6.0, z=0.5)  # below the ground: it lands, still in OFFBOARD
    assert now_mode(rig) == "OFFBOARD" and not rig.autopilot().armed
    assert "Disarmed by landing" in rig.statustexts()


def test_datalink_loss_blocks_arming_until_a_gcs_heartbeat():
    rig = SimRig(gcs_heartbeat=False, params={"NAV_DLL_ACT": 2})
    rig.run(1.0)
    assert rig.command(ARM, 1).outcome == "temporarily_rejected"
    assert "Preflight Fail: No connection to the ground control station" in rig.statustexts()
    rig.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    rig.run(0.2)
    assert rig.command(ARM, 1).accepted


def test_datalink_action_4_is_invalid_and_hold_ends_when_the_link_returns():
    rig = SimRig(params={"NAV_DLL_ACT": 4, "COM_DL_LOSS_T": 5})
    rig.run(2.0)
    takeoff(rig)
    rig.gcs.streams.set_interval(mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1, rig.now())
    rig.run(8.0)
    assert rig.autopilot().failsafe is None and now_mode(rig) == "AUTO.LOITER"
    rig = SimRig(params={"NAV_DLL_ACT": 1, "COM_DL_LOSS_T": 5})
    rig.run(2.0)
    takeoff(rig)
    enter_offboard(rig, z=-5.0)
    heartbeat = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    rig.gcs.streams.set_interval(heartbeat, -1, rig.now())
    rig.stream(6.5, z=-5.0)
    assert now_mode(rig) == "AUTO.LOITER" and rig.autopilot().failsafe == "datalink lost"
    rig.gcs.streams.set_interval(heartbeat, 1e6, rig.now())
    rig.stream(1.5, z=-5.0)
    assert now_mode(rig) == "OFFBOARD" and rig.autopilot().failsafe is None  # hold ends with the link back


def flying_offboard_then_silent(rig):
    """Take off, fly offboard for a second of setpoints, then stop streaming: (autopilot, last setpoint time)."""
    rig.run(2.0)
    takeoff(rig)
    enter_offboard(rig, z=-5.0)
    rig.stream(1.0, x=1.0, z=-5.0)
    ap = rig.autopilot()
    return ap, ap.last_setpoint_s


def test_offboard_loss_failsafe_timing_and_action():
    """failsafe.cpp checkModeFallback: COM_OBL_RC_ACT at once after COM_OF_LOSS_T (no COM_FAIL_ACT_T
    hold: the fallback allows user takeover 'Always')."""
    rig = SimRig(params={"COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": 3.0})
    ap, last_setpoint_s = flying_offboard_then_silent(rig)
    while ap.failsafe is None and rig.now() < last_setpoint_s + 5:
        rig.run(0.01)
    loss_t = ap.params["COM_OF_LOSS_T"]
    assert ap.failsafe == "no offboard setpoints"
    assert last_setpoint_s + loss_t <= rig.now() <= last_setpoint_s + loss_t + 0.2
    assert ap.profile.mode == (modes.PX4_AUTO, modes.PX4_AUTO_LAND)
    rig.run(15.0)
    assert not rig.armed() and rig.position()[2] == pytest.approx(0.0, abs=0.05)


def test_offboard_loss_goes_to_position_mode_and_back_when_setpoints_resume():
    rig = SimRig()  # COM_OBL_RC_ACT = 0: POSCTL, also without RC
    ap, last_setpoint_s = flying_offboard_then_silent(rig)
    _run_until(rig, lambda: ap.profile.mode != (modes.PX4_OFFBOARD, 0), 2.0)
    assert ap.profile.mode == (modes.PX4_POSCTL, 0) and rig.now() <= last_setpoint_s + 1.2
    assert _statustext_time(rig, "Failsafe: no offboard setpoints, Position", last_setpoint_s) is not None
    held = rig.autopilot().p_local().copy()
    rig.run(3.0)
    assert math.dist(rig.autopilot().p_local(), held) < 0.3  # centred sticks: it holds
    rig.setpoint(x=2.0, z=-5.0)
    rig.run(0.05)
    assert ap.profile.mode == (modes.PX4_OFFBOARD, 0) and ap.failsafe is None  # the user still meant OFFBOARD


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
    """Issue 9: the configured action (COM_OBL_RC_ACT = 4, land) within COM_OF_LOSS_T + 0.2 s of the
    last setpoint, whatever COM_FAIL_ACT_T is (PX4's offboard loss has no hold delay); non-default
    timeouts, so a fixed one would fail."""
    rig = SimRig(params={"COM_OF_LOSS_T": loss_t, "COM_OBL_RC_ACT": 4, "COM_FAIL_ACT_T": act_t})
    ap, last_setpoint_s = flying_offboard_then_silent(rig)
    hold, land = (modes.PX4_AUTO, modes.PX4_AUTO_LOITER), (modes.PX4_AUTO, modes.PX4_AUTO_LAND)
    _run_until(rig, lambda: ap.profile.mode != (modes.PX4_OFFBOARD, 0), loss_t + 1.0)
    held_at = rig.now()
    assert last_setpoint_s + loss_t <= held_at <= last_setpoint_s + loss_t + 0.2
    # PX4: the offboard-loss action starts at once, COM_FAIL_ACT_T does not apply to it
    assert ap.profile.mode == land and hold != land
    said = _statustext_time(rig, "Failsafe: no offboard setpoints, Land", last_setpoint_s)
    assert said is not None and said <= last_setpoint_s + loss_t + 0.2  # the ground station is told at once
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
    assert rig.command(ARM, 0).outcome == "temporarily_rejected" and rig.armed()
    assert "Disarming denied! Not landed" in rig.statustexts()
    assert rig.command(ARM, 0, 21196).accepted and not rig.autopilot().armed  # forced: motors stop


def test_bad_setpoints_are_refused_and_the_vehicle_keeps_flying(rig):
    takeoff(rig)
    enter_offboard(rig, x=1.0, y=1.0, z=-5.0)
    rig.stream(4.0, x=1.0, y=1.0, z=-5.0)
    ap = rig.autopilot()
    before = ap.counters["setpoint_refused"]
    force_with_accel = 0x0C3F | (1 << 9)  # acceleration used, as a force
    for bad in (dict(x=math.nan), dict(x=math.inf), dict(z=-1e30), dict(vx=1e6, mask=MASK_VELOCITY),
                dict(frame=mavlink.MAV_FRAME_GLOBAL), dict(frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED),
                dict(frame=mavlink.MAV_FRAME_BODY_OFFSET_NED), dict(mask=0x0FFF), dict(mask=0x09FF),
                dict(mask=force_with_accel)):
        rig.setpoint(**{"x": 1.0, "y": 1.0, "z": -5.0, **bad})
        rig.run(0.05)
    assert ap.counters["setpoint_refused"] == before + 10
    texts = rig.statustexts()
    assert any("not finite" in t for t in texts) and any("out of range" in t for t in texts)
    assert "SET_POSITION_TARGET_LOCAL_NED coordinate frame 7 unsupported" in texts
    assert "SET_POSITION_TARGET_LOCAL_NED coordinate frame 9 unsupported" in texts
    assert "SET_POSITION_TARGET_LOCAL_NED force not supported" in texts
    assert "SET_POSITION_TARGET_LOCAL_NED invalid" in texts  # nothing used, even with yaw used
    rig.setpoint(x=1.0, y=1.0, z=-5.0, mask=0x0DF8 | (1 << 9))  # force bit, acceleration unused: taken
    rig.setpoint(x=50.0, target_system=7)  # for another vehicle
    rig.run(0.05)
    assert ap.counters["setpoint_refused"] == before + 10
    assert rig.gcs.peers[(1, 1)] and rig.autopilot().ep.drops["not_for_us"] >= 1
    rig.stream(1.0, x=1.0, y=1.0, z=-5.0)
    assert math.dist(rig.position(), (1.0, 1.0, -5.0)) < 0.3
    assert rig.mode() == "OFFBOARD"


def test_long_statustext_goes_out_in_chunks(rig):
    rig.setpoint(frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    rig.run(0.1)
    chunks = [m for _, m in rig.received[(1, "STATUSTEXT")] if m.id != 0]
    assert [c.chunk_seq for c in chunks] == [0, 1] and chunks[0].id == chunks[1].id
    assert "".join(c.text for c in chunks) == "SET_POSITION_TARGET_LOCAL_NED coordinate frame 7 unsupported"


def test_setpoints_for_system_0_and_in_the_body_frame(rig):
    takeoff(rig)
    enter_offboard(rig, z=-5.0)
    rig.stream(4.0, x=3.0, y=0.0, z=-5.0, target_system=0)  # broadcast: PX4 takes it
    assert math.dist(rig.position(), (3.0, 0.0, -5.0)) < 0.3
    rig.stream(2.0, x=3.0, y=0.0, z=-5.0, yaw=math.pi / 2, mask=0x09F8)  # position and yaw: face east
    # BODY_NED: velocity turned by the yaw (forward = east now); a position in it is ignored
    rig.stream(2.0, x=100.0, vx=1.0, vy=0.0, vz=0.0, mask=0x0DC0, frame=mavlink.MAV_FRAME_BODY_NED)
    lp = rig.msg("LOCAL_POSITION_NED")
    assert lp.vy == pytest.approx(1.0, abs=0.1) and abs(lp.vx) < 0.1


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
