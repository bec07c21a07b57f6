"""PX4 behaviour (v1.14, as its source has it) for the simulated autopilot.

Sources, in PX4-Autopilot: `src/modules/commander/` (Commander.cpp handle_command, arm, disarm,
handleAutoDisarm, dataLinkCheck; UserModeIntention.cpp; HealthAndArmingChecks/checks/offboardCheck,
modeCheck, rcAndDataLinkCheck; failsafe/failsafe.cpp), `src/modules/mavlink/mavlink_receiver.cpp`
and `src/modules/navigator/takeoff.cpp`. Where PX4's docs and its source disagree, this follows
the source.

Modes and how each flies here: AUTO.LOITER (hold; the boot mode), AUTO.TAKEOFF (climb on arming,
then AUTO.LOITER), AUTO.LAND, AUTO.RTL, OFFBOARD; POSCTL (hold: centred sticks), ALTCTL and
STABILIZED (altitude held, no position hold), MANUAL, ACRO, AUTO.MISSION, AUTO.FOLLOW_TARGET,
AUTO.PRECLAND (selectable while disarmed only; there is no RC, mission or target to fly them).

* Mode changes: any mode is accepted while disarmed (the heartbeat shows it; arming is then refused
  where the mode cannot run). Armed, a mode is accepted only if it can run: OFFBOARD needs one valid
  setpoint newer than COM_OF_LOSS_T (no minimum rate or streaming time), manual modes need RC.
  A refusal is TEMPORARILY_REJECTED ("Switching to <mode> is currently not available" when the
  request came from compid 190). SET_MODE (msg 11) is handled as DO_SET_MODE and answered with
  COMMAND_ACK(176); target_system 0 is accepted there.
* Arming: refused (TEMPORARILY_REJECTED, "Arming denied: Resolve system health failures first") in
  AUTO.LAND/AUTO.RTL/FOLLOW/PRECLAND ("Mode not suitable for arming"), OFFBOARD without a fresh
  setpoint, manual modes, MISSION, and with NAV_DLL_ACT > 0 until a GCS heartbeat was seen. PX4 sends
  those reasons as MAVLink events; the sim, which speaks no events, sends them as STATUSTEXT too.
  param1 is rounded (lroundf): anything but 0 or 1 gets "Unsupported ARM_DISARM param" and no ACK.
  Disarming in the air needs param2 = 21196. After any disarm the mode returns to the last mode
  selected that allows arming.
* Auto-disarm (handleAutoDisarm): COM_DISARM_PRFLT s after arming without takeoff and COM_DISARM_LAND
  s after landing, in every mode; 0 or negative disables either.
* Offboard loss: COM_OF_LOSS_T without a setpoint in OFFBOARD -> at once COM_OBL_RC_ACT's mode (0
  POSCTL, also without RC; 1 ALTCTL; 2 STABILIZED; 3 RTL; 4 LAND; 5 hold; 6 terminate; 7 disarm),
  back to OFFBOARD as soon as setpoints resume.
* Datalink loss: no GCS heartbeat (MAV_TYPE_GCS, any sysid) for COM_DL_LOSS_T once one was seen ->
  NAV_DLL_ACT (1 hold, 2 RTL, 3 land, 5 terminate, 6 disarm; 4 is invalid). RTL and land hold for
  COM_FAIL_ACT_T first. Hold and land end when the link returns, RTL does not.
* Commands: target_system must be ours (0 only for REQUEST_AUTOPILOT_CAPABILITIES and
  REQUEST_PROTOCOL_VERSION), else FAILED. NAV_TAKEOFF is never refused for its altitude (param7
  AMSL; NaN: MIS_TAKEOFF_ALT above the current altitude; below it: no climb). REQUEST_MESSAGE for a
  message we cannot send: DENIED; SET_MESSAGE_INTERVAL for one: FAILED; GET_MESSAGE_INTERVAL for one:
  MESSAGE_INTERVAL 0 and ACCEPTED.
* Setpoints: target_system 0 or ours, target_component 0 or ours; MAV_FRAME_LOCAL_NED and BODY_NED
  (velocity and acceleration turned by the yaw, position ignored); other frames, force with
  acceleration, nothing used: refused with PX4's STATUSTEXT.
"""
from __future__ import annotations

import math

from protocol import modes as m
from protocol.codec import mavlink
from protocol.params import BYTEWISE, INT32, REAL32, ParamSpec

from .autopilot import FORCE_DISARM_MAGIC, NAV_ALTHOLD, NAV_EXTERNAL, NAV_HOLD, NAV_IDLE, NAV_LAND, NAV_RTL, NO_ACK
from .profile_base import ProfileBase
from .setpoints import in_local_frame, parse_local_ned, whole_vectors

MANUAL, ALTCTL, POSCTL, ACRO, STAB = (m.PX4_MANUAL, 0), (m.PX4_ALTCTL, 0), (m.PX4_POSCTL, 0), (m.PX4_ACRO, 0), \
    (m.PX4_STABILIZED, 0)
LOITER = (m.PX4_AUTO, m.PX4_AUTO_LOITER)
TAKEOFF = (m.PX4_AUTO, m.PX4_AUTO_TAKEOFF)
LAND = (m.PX4_AUTO, m.PX4_AUTO_LAND)
RTL = (m.PX4_AUTO, m.PX4_AUTO_RTL)
MISSION = (m.PX4_AUTO, m.PX4_AUTO_MISSION)
FOLLOW, PRECLAND = (m.PX4_AUTO, 8), (m.PX4_AUTO, 9)
OFFBOARD = (m.PX4_OFFBOARD, 0)
_MANUAL_MODES = {MANUAL, ALTCTL, POSCTL, ACRO, STAB}  # mode_req_manual_control
_PREVENTS_ARMING = {LAND, RTL, FOLLOW, PRECLAND}  # mode_req_prevent_arming (DESCEND, ORBIT, ... unreachable)
_NOT_SIMULATED = {MANUAL, ACRO, MISSION, FOLLOW, PRECLAND}  # selectable while disarmed, never flown
# DO_SET_MODE: main mode -> mode; AUTO sub modes (sub 0 is MISSION)
_MAIN_MODES = {m.PX4_MANUAL: MANUAL, m.PX4_ALTCTL: ALTCTL, m.PX4_POSCTL: POSCTL, m.PX4_ACRO: ACRO,
               m.PX4_STABILIZED: STAB, m.PX4_OFFBOARD: OFFBOARD}
_AUTO_SUBS = {0: MISSION, m.PX4_AUTO_LOITER: LOITER, m.PX4_AUTO_MISSION: MISSION, m.PX4_AUTO_RTL: RTL,
              m.PX4_AUTO_TAKEOFF: TAKEOFF, m.PX4_AUTO_LAND: LAND, 8: FOLLOW, 9: PRECLAND}
# mode_util::nav_state_names, for "Switching to %s is currently not available"
NAV_STATE_NAMES = {MANUAL: "Manual", ALTCTL: "Altitude", POSCTL: "Position", MISSION: "Mission", LOITER: "Hold",
                   RTL: "Return", OFFBOARD: "Offboard", STAB: "Stabilized", ACRO: "Acro", TAKEOFF: "Takeoff",
                   LAND: "Land", FOLLOW: "Follow Target", PRECLAND: "Precision Land"}
_NAV_OF_MODE = {LOITER: NAV_HOLD, POSCTL: NAV_HOLD, ALTCTL: NAV_ALTHOLD, STAB: NAV_ALTHOLD, LAND: NAV_LAND,
                RTL: NAV_RTL, OFFBOARD: NAV_EXTERNAL}

# failsafe.cpp fromOffboardLossActParam / fromNavDllOrRclActParam
OBL_FALLBACK = {0: POSCTL, 1: ALTCTL, 2: STAB, 3: RTL, 4: LAND, 5: LOITER, 6: "terminate", 7: "disarm"}
_FALLBACK_COUNTERS = {POSCTL: "position", ALTCTL: "altitude", STAB: "stabilized", RTL: "rtl", LAND: "land",
                      LOITER: "hold"}  # Autopilot.counters["failsafe_<this>"]
DLL_ACTIONS = {1: "hold", 2: "rtl", 3: "land", 5: "terminate", 6: "disarm"}  # 4 is not a valid value
_DLL_MODES = {"hold": LOITER, "rtl": RTL, "land": LAND}

_ANY_SYSTEM_COMMANDS = (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION)
_SETPOINT_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED)
_DISARMED_BY = {"command": "external command", "landing": "landing", "preflight": "auto preflight disarming",
                "failsafe": "failsafe"}
ARM_DENIED = "Arming denied: Resolve system health failures first"


def lround(x: float) -> int | None:
    """C lroundf (half away from zero); None where it is undefined (NaN, inf, huge)."""
    if not math.isfinite(x) or abs(x) > 2 ** 31:
        return None
    return int(math.floor(abs(x) + 0.5)) * (1 if x >= 0 else -1)


class PX4Profile(ProfileBase):
    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    param_encoding = BYTEWISE
    param_capability = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    sw_version = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF  # 1.14.0 release
    armed_text = "Armed by external command"

    def __init__(self, ap) -> None:
        super().__init__(ap)
        self.mode = LOITER  # what the heartbeat shows (nav_state)
        self.user_mode = LOITER  # what was last selected (nav_state_user_intention)
        self._after_disarm = LOITER  # the mode to return to after a disarm
        self._takeoff_amsl_m = math.nan  # NAV_TAKEOFF param7 (NaN: MIS_TAKEOFF_ALT above the current altitude)
        self._offboard_lost = False  # the offboard fallback is active
        self._gcs_lost = False  # the datalink-loss failsafe has fired (a GCS was seen, then went silent)
        self._dll_action: str | None = None  # the datalink-loss action in force
        self._dll_pending_at_s = math.inf  # when a held datalink action (RTL, land) starts
        self._last_reject_s = -math.inf
        ap.nav = NAV_HOLD if not ap.on_ground else ap.nav

    def param_specs(self) -> list[ParamSpec]:
        return [
            ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "offboard setpoint loss timeout, s"),
            ParamSpec("COM_OBL_RC_ACT", INT32, 0, 0, 7, "offboard loss action: 0 position, 1 altitude, "
                      "2 stabilized, 3 return, 4 land, 5 hold, 6 terminate, 7 disarm"),
            ParamSpec("COM_DL_LOSS_T", INT32, 10, 5, 300, "GCS heartbeat (datalink) loss timeout, s"),
            ParamSpec("NAV_DLL_ACT", INT32, 0, 0, 6, "datalink loss action: 0 off, 1 hold, 2 return, 3 land, "
                      "5 terminate, 6 disarm (4 invalid)"),
            ParamSpec("COM_FAIL_ACT_T", REAL32, 5.0, 0.0, 25.0, "hold this long before a return/land failsafe, s"),
            ParamSpec("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "auto-disarm after landing, s (0 or less: off)"),
            ParamSpec("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0, "auto-disarm without takeoff, s (0 or less: off)"),
            ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 80.0, "default takeoff altitude above the current one, m"),
            ParamSpec("MPC_TKO_SPEED", REAL32, 1.5, 0.5, 5.0, "takeoff climb rate, m/s"),
            ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, 0.3, 3.0, "landing descent rate, m/s"),
            *self.gain_specs(),
        ]

    # ------------------------------------------------------------------ parameters the core asks for
    def takeoff_speed_m_s(self) -> float:
        return self.p("MPC_TKO_SPEED")

    def land_speed_m_s(self) -> float:
        return self.p("MPC_LAND_SPEED")

    def disarmed_text(self, reason: str) -> str:
        return f"Disarmed by {_DISARMED_BY.get(reason, reason)}"

    # ------------------------------------------------------------------ heartbeat
    def heartbeat_fields(self, now: float):
        guided = self.mode[0] in (m.PX4_AUTO, m.PX4_OFFBOARD)
        return (mavlink.MAV_TYPE_QUADROTOR, self.base_mode(guided), m.px4_custom_mode(*self.mode),
                self.system_status())

    # ------------------------------------------------------------------ modes
    def offboard_signal_ok(self, now: float) -> bool:
        """offboardCheck.cpp: one valid setpoint newer than COM_OF_LOSS_T (no rate, no duration)."""
        return now < self.ap.last_setpoint_s + self.ap.params.values["COM_OF_LOSS_T"]

    def _can_run(self, mode, now: float) -> bool:
        if mode == OFFBOARD:
            return self.offboard_signal_ok(now)
        return mode not in _MANUAL_MODES and mode not in _NOT_SIMULATED  # no RC, mission or target here

    def _user_change(self, mode, now: float) -> bool:
        """UserModeIntention::change: always while disarmed, else only if the mode can run."""
        if self.ap.armed and not self._can_run(mode, now):
            return False
        changed = mode != self.user_mode or mode != self.mode
        self.user_mode = mode
        if mode not in _PREVENTS_ARMING:
            self._after_disarm = mode
        self._end_failsafes()  # the user took over
        if changed or mode == TAKEOFF:
            self._show(mode, now)
        return True

    def _show(self, mode, now: float) -> None:
        """Fly `mode` (the user's or a failsafe's) and show it in the heartbeat."""
        ap = self.ap
        self.mode = mode
        if mode == TAKEOFF:
            if ap.armed:
                self._start_climb(now)
            else:
                ap.set_nav(NAV_IDLE if ap.on_ground else NAV_HOLD, now)  # the climb starts on arming
            return
        nav = _NAV_OF_MODE.get(mode)
        if nav is None:  # selectable only while disarmed: nothing flies it
            nav = NAV_IDLE if ap.on_ground else NAV_HOLD
        ap.set_nav(nav, now)

    def _print_reject(self, mode, now: float) -> None:
        if now - self._last_reject_s > 1.0:
            self._last_reject_s = now
            self.ap.say(mavlink.MAV_SEVERITY_CRITICAL,
                        f"Switching to {NAV_STATE_NAMES.get(mode, mode)} is currently not available")

    def _decode(self, base_mode: int, main: int, sub: int):
        """Commander's DO_SET_MODE decoding: a mode, None (no change: ACCEPTED) or "unsupported"."""
        if base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if main == m.PX4_AUTO:
                return _AUTO_SUBS.get(sub, "unsupported")
            return _MAIN_MODES.get(main)  # unknown main modes change nothing
        if base_mode & mavlink.MAV_MODE_FLAG_AUTO_ENABLED:
            return MISSION
        if base_mode & mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
            if base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED:
                return POSCTL
            return STAB if base_mode & mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED else MANUAL
        return None

    def _set_mode(self, base_mode: int, main: int, sub: int, now: float, source_component: int) -> int:
        desired = self._decode(base_mode, main, sub)
        if desired == "unsupported":
            self.ap.say(mavlink.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if desired is None or self._user_change(desired, now):
            return mavlink.MAV_RESULT_ACCEPTED
        if source_component == mavlink.MAV_COMP_ID_MISSIONPLANNER:
            self._print_reject(desired, now)
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    def cmd_set_mode(self, cmd, now: float) -> int:
        if not all(math.isfinite(p) and abs(p) < 256 for p in (cmd.param1, cmd.param2, cmd.param3)):
            return mavlink.MAV_RESULT_DENIED  # PX4 casts to uint8 (undefined for these); we refuse them
        return self._set_mode(int(cmd.param1), int(cmd.param2), int(cmd.param3), now, cmd.get_srcComponent())

    def set_mode_message(self, base_mode: int, custom_mode: int, now: float, source_component: int) -> int:
        main, sub = m.px4_decode(custom_mode)
        return self._set_mode(base_mode, main, sub, now, source_component)

    def _nav_command(self, mode, text: str, now: float) -> int:
        if self._user_change(mode, now):
            if text:
                self.ap.say(mavlink.MAV_SEVERITY_INFO, text)
            return mavlink.MAV_RESULT_ACCEPTED
        self._print_reject(mode, now)
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    def cmd_land(self, cmd, now: float) -> int:
        return self._nav_command(LAND, "Landing at current position", now)

    def cmd_rtl(self, cmd, now: float) -> int:
        return self._nav_command(RTL, "Returning to launch", now)

    def cmd_takeoff(self, cmd, now: float) -> int:
        """Commander switches to AUTO.TAKEOFF (also while disarmed, also in flight); the navigator
        takes param7 (AMSL) when the climb starts and never refuses it."""
        self._takeoff_amsl_m = float(cmd.param7)
        return self._nav_command(TAKEOFF, "", now)

    def _start_climb(self, now: float) -> None:
        """takeoff.cpp set_takeoff_position: param7, else MIS_TAKEOFF_ALT above the current altitude;
        below the current altitude: no climb."""
        ap = self.ap
        current_amsl = ap.origin.alt_amsl_m - float(ap.p_local()[2])
        target = self._takeoff_amsl_m
        if not math.isfinite(target):
            target = current_amsl + self.p("MIS_TAKEOFF_ALT")
            ap.say(mavlink.MAV_SEVERITY_INFO, "Using default takeoff altitude")
        if target < current_amsl:
            target = current_amsl
            ap.say(mavlink.MAV_SEVERITY_INFO, "Already higher than takeoff altitude")
        ap.start_takeoff(target - current_amsl, now)

    def on_armed(self, now: float) -> None:
        if self.mode == TAKEOFF:  # armed in AUTO.TAKEOFF: the climb starts now
            self._start_climb(now)
        elif self.mode == OFFBOARD:
            self.ap.set_nav(NAV_EXTERNAL, now)

    def takeoff_complete(self, now: float) -> None:
        ap = self.ap
        if ap.on_ground:  # "finished" needs the vehicle in the air: a climb of 0 m stays in AUTO.TAKEOFF
            return
        z_target = ap.takeoff_z_local
        self._user_change(LOITER, now)  # Commander: takeoff done -> AUTO.LOITER
        ap.hold_local[2] = z_target  # hold the commanded altitude, not where the check fired

    # ------------------------------------------------------------------ arming
    def _gcs_missing(self, now: float) -> bool:
        hb = self.ap.last_gcs_heartbeat_s
        return hb is None or now - hb > self.p("COM_DL_LOSS_T")  # gcs_connection_lost: true from boot

    def arming_problems(self, now: float) -> list[tuple[str, bool]]:
        """Why arming is refused now: (text, whether PX4 sends it as STATUSTEXT; else an event)."""
        problems = []
        if self.p("NAV_DLL_ACT") > 0 and self._gcs_missing(now):
            problems.append(("Preflight Fail: No connection to the ground control station", True))
        mode = self.mode
        if mode in _PREVENTS_ARMING:
            problems.append(("Mode not suitable for arming", False))
        if mode == OFFBOARD and not self.offboard_signal_ok(now):
            problems.append(("No offboard signal", False))
        if mode in _MANUAL_MODES:
            problems.append(("No manual control input", False))
        if mode == MISSION:
            problems.append(("No valid mission available", False))
        return problems

    def cmd_arm_disarm(self, cmd, now: float):
        ap = self.ap
        action = lround(cmd.param1)
        if action not in (0, 1):
            ap.say(mavlink.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {cmd.param1:.3f}")
            return NO_ACK  # cmd_result stays UNSUPPORTED, which Commander does not answer
        forced = lround(cmd.param2) == FORCE_DISARM_MAGIC
        if action == 1:
            if ap.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            problems = self.arming_problems(now)  # forced or not: checks run for external commands
            if problems:
                for text, _ in problems:
                    ap.say(mavlink.MAV_SEVERITY_CRITICAL, text)
                ap.say(mavlink.MAV_SEVERITY_CRITICAL, ARM_DENIED)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            ap.arm(now)
            return mavlink.MAV_RESULT_ACCEPTED
        if ap.armed and not forced and not ap.landed(now):
            ap.say(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied! Not landed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        ap.disarm(now, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def on_disarmed(self, now: float) -> None:
        """UserModeIntention::onDisarm: back to the last mode that allows arming; no failsafe while
        disarmed."""
        self._end_failsafes()
        self.user_mode = self._after_disarm
        self._show(self.user_mode, now)

    def auto_disarm(self, now: float) -> None:
        """Commander::handleAutoDisarm (armed, with ground contact): every mode; > 0 enables."""
        ap = self.ap
        pv = ap.params.values
        if ap.took_off:
            land_s = pv["COM_DISARM_LAND"]
            if land_s > 0 and now - ap.on_ground_since_s >= self.landed_confirm_s + land_s:
                ap.disarm(now, "landing")
        else:
            preflight_s = pv["COM_DISARM_PRFLT"]
            if preflight_s > 0 and now - ap.armed_since_s >= preflight_s:
                ap.disarm(now, "preflight")

    # ------------------------------------------------------------------ commands
    def command_target_refusal(self, cmd) -> int | None:
        """mavlink_receiver evaluate_target_ok: our sysid, or 0 for two REQUEST_* commands (the
        endpoint already dropped other systems and, for ours, other components)."""
        if cmd.target_system == self.ap.system_id or cmd.command in _ANY_SYSTEM_COMMANDS:
            return None
        return mavlink.MAV_RESULT_FAILED

    def stream_command(self, cmd, now: float):
        ep, command = self.ap.ep, cmd.command
        msg_id = int(cmd.param1) if abs(cmd.param1) < 1 << 24 else -1  # NaN, inf, absurd -> invalid
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if ep.streams.provider(msg_id) is None:  # PX4: interval 0, ACCEPTED
                self.ap._send(mavlink.MAVLink_message_interval_message(max(0, min(msg_id, 0xFFFF)), 0),
                              cmd.get_srcSystem())
                return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return mavlink.MAV_RESULT_FAILED
        result = ep.handle_stream_command(cmd, now)
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            return mavlink.MAV_RESULT_DENIED if command == mavlink.MAV_CMD_REQUEST_MESSAGE else mavlink.MAV_RESULT_FAILED
        return result

    # ------------------------------------------------------------------ setpoints
    def parse_setpoint(self, msg, now: float):
        """mavlink_receiver handle_message_set_position_target_local_ned."""
        ap = self.ap
        tc = msg.target_component
        if tc != 0 and tc != ap.ep.component_id:
            ap.counters["setpoint_not_for_us"] += 1
            return None
        if msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED:
            parsed = parse_local_ned(msg, _SETPOINT_FRAMES, whole_vectors(int(msg.type_mask)) | 0x7)
            if parsed.__class__ is not str:
                parsed = in_local_frame(parsed, float(ap.fleet.euler_rad[ap.i, 2]), None, rotate_position=False,
                                        add_position=False, relative_yaw=False)
        else:
            parsed = parse_local_ned(msg, _SETPOINT_FRAMES)
        if parsed.__class__ is str:
            ap.refuse_setpoint(parsed, now)
            return None
        return parsed

    def on_setpoint(self, sp, now: float) -> None:
        pass

    def active_setpoint(self, now: float):
        return self.ap.setpoint

    # ------------------------------------------------------------------ failsafes
    def update(self, now: float) -> None:
        ap = self.ap
        pv = ap.params.values  # read every tick: the live dict, not a call per parameter
        if self.user_mode is OFFBOARD and ap.armed:  # modes are this module's tuples: `is` is the cheap test
            lost = now >= ap.last_setpoint_s + pv["COM_OF_LOSS_T"]
            if lost != self._offboard_lost:
                self._offboard_signal_changed(lost, now)
        hb = ap.last_gcs_heartbeat_s
        if hb is not None:
            lost = now - hb > pv["COM_DL_LOSS_T"]
            if lost != self._gcs_lost:
                self._gcs_link_changed(lost, now)
        if now >= self._dll_pending_at_s:
            self._dll_pending_at_s = math.inf
            if self._dll_action is not None:
                ap.counters[f"failsafe_{self._dll_action}"] += 1
                ap.say(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: datalink lost, {self._dll_action}")
                self._show(_DLL_MODES[self._dll_action], now)

    def _offboard_signal_changed(self, lost: bool, now: float) -> None:
        """failsafe.cpp checkModeFallback: the fallback starts as soon as the signal is lost (no
        COM_FAIL_ACT_T hold) and ends as soon as it is back."""
        ap = self.ap
        self._offboard_lost = lost
        if self._dll_action is not None:
            return  # the datalink failsafe flies the vehicle; the user mode stays OFFBOARD
        if lost:
            fallback = OBL_FALLBACK.get(int(self.p("COM_OBL_RC_ACT")), POSCTL)
            if fallback in ("terminate", "disarm"):
                ap.apply_failsafe(fallback, "no offboard setpoints", now)
                return
            ap.counters[f"failsafe_{_FALLBACK_COUNTERS[fallback]}"] += 1
            ap.failsafe = "no offboard setpoints"
            ap.say(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: no offboard setpoints, {NAV_STATE_NAMES[fallback]}")
            self._show(fallback, now)
        else:
            ap.failsafe = None
            ap.counters["offboard_regained"] += 1  # back in OFFBOARD: the user's mode all along
            self._show(OFFBOARD, now)

    def _gcs_link_changed(self, lost: bool, now: float) -> None:
        ap = self.ap
        self._gcs_lost = lost
        if lost:
            action = DLL_ACTIONS.get(int(self.p("NAV_DLL_ACT")))
            if action is None or not ap.armed or self.user_mode in (LAND, PRECLAND):
                return
            if action in ("terminate", "disarm"):
                ap.apply_failsafe(action, "datalink lost", now)
                return
            self._dll_action = action
            ap.failsafe = "datalink lost"
            if action == "hold" or self.p("COM_FAIL_ACT_T") <= 0:
                ap.counters[f"failsafe_{action}"] += 1
                ap.say(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: datalink lost, {action}")
                self._show(_DLL_MODES[action], now)
            else:  # RTL and land hold for COM_FAIL_ACT_T first
                ap.counters["failsafe_hold"] += 1
                ap.say(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: datalink lost, hold")
                self._show(LOITER, now)
                self._dll_pending_at_s = now + self.p("COM_FAIL_ACT_T")
        elif self._dll_action is not None and (self._dll_action != "rtl" or self._dll_pending_at_s < math.inf):
            # Hold and land end when the link is back (RTL only by a mode change or a disarm)
            ap.say(mavlink.MAV_SEVERITY_INFO, "Data link regained")
            self._dll_action, self._dll_pending_at_s = None, math.inf
            self._resume_user_mode(now)

    def _resume_user_mode(self, now: float) -> None:
        ap = self.ap
        if self.user_mode == OFFBOARD and ap.armed and not self.offboard_signal_ok(now):
            self._offboard_lost = False
            self._offboard_signal_changed(True, now)
            return
        ap.failsafe = None
        self._offboard_lost = False
        if self.user_mode == OFFBOARD:
            ap.counters["offboard_regained"] += 1
        self._show(self.user_mode, now)

    def _end_failsafes(self) -> None:
        self.ap.failsafe = None
        self._offboard_lost = False
        self._dll_action, self._dll_pending_at_s = None, math.inf

    def enter_failsafe_mode(self, action: str, now: float) -> None:
        self._show({"hold": LOITER, "land": LAND, "rtl": RTL}[action], now)
