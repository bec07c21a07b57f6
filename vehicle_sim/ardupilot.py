"""ArduPilot Copter behaviour (4.5, as its source has it) for the simulated autopilot
(`--autopilot ardupilot`).

Sources, in ArduPilot: `libraries/GCS_MAVLink/GCS_Common.cpp` (arming, mode, message-interval and
REQUEST_MESSAGE handling), `ArduCopter/GCS_MAVLink_Copter.cpp` (NAV_TAKEOFF, setpoints, stream
groups, heartbeat), `ArduCopter/mode_guided.cpp`, `takeoff.cpp`, `land_detector.cpp`, `motors.cpp`
(auto_disarm_check), `events.cpp` (GCS failsafe), `mode.h` (allows_arming), `AP_Arming_Copter.cpp`.

Modes by number (HEARTBEAT.custom_mode): GUIDED (4) takes setpoints; LOITER (5), POSHOLD (16),
BRAKE (17) hold position, ALT_HOLD (2) and, without RC, STABILIZE (0) hold the altitude; LAND (9),
RTL (6); AUTO (3) only while disarmed (no mission). Other Copter modes are refused ("not simulated").

* Streams: nothing is sent until asked but HEARTBEAT at 1 Hz, a TIMESYNC request every 10 s,
  STATUSTEXT, and event pushes (HOME_POSITION + GPS_GLOBAL_ORIGIN when home is set at boot and at
  arming, a HEARTBEAT on each mode change). REQUEST_DATA_STREAM sets ArduCopter's groups
  (EXTENDED_STATUS: SYS_STATUS; POSITION: GLOBAL_POSITION_INT, LOCAL_POSITION_NED; EXTRA1: ATTITUDE;
  the rest hold nothing we produce); EXTENDED_SYS_STATE, POSITION_TARGET_LOCAL_NED (sent in GUIDED
  only) and HOME_POSITION need SET_MESSAGE_INTERVAL. Unknown ids: SET_MESSAGE_INTERVAL DENIED,
  GET_MESSAGE_INTERVAL FAILED (interval 0), REQUEST_MESSAGE FAILED; a requested message follows its ACK.
* Takeoff: NAV_TAKEOFF (param7 = metres above home) needs armed, landed (land_complete), an
  altitude above the current one and GUIDED, LOITER or POSHOLD (ALT_HOLD with param3 != 0); refusals
  are FAILED without text. The motors spool up for MOT_SPOOL_TIME, then the throttle slews over
  TKOFF_SLEW_TIME (it lifts off once past MOT_THST_HOVER) into the climb at WPNAV_SPEED_UP.
* land_complete: true on the ground until lift-off; set again after 1 s of ground contact. While
  disarmed or land_complete every mode only does ground handling (motors at idle on the ground).
* Setpoints (GUIDED only; elsewhere silently dropped): frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED,
  BODY_OFFSET_NED (body frames turned by the yaw; 7, 8 and 9 relative to the current position); a vector
  is ignored if any of its mask bits is set. A setpoint replaces a takeoff at once, so one sent
  during the spool-up leaves the vehicle on the ground. An invalid one stops the vehicle (zero
  velocity), with no ACK or STATUSTEXT. GUID_TIMEOUT: velocity/acceleration targets stop; a position
  + velocity target keeps its position; a position target never times out.
* Arming: param1 exactly 1 or 0, else UNSUPPORTED; refusals FAILED with "Arm: <reason>" (LAND, RTL,
  SMART_RTL, BRAKE, CIRCLE, AUTO, ... "mode not armable"; "GCS failsafe on"). Disarming in flight
  without param2 = 21196: FAILED. DISARM_DELAY s on the ground at idle disarms in every mode; LAND
  and RTL's landing disarm as soon as land_complete.
* GCS failsafe: the GCS is the source sysid SYSID_MYGCS (255). FS_GCS_ENABLE != 0 and its heartbeat
  gone FS_GCS_TIMEOUT s (once seen): disarmed, arming is refused; armed and landed, disarm; else
  1 RTL, 2 RTL, 3 RTL (no SmartRTL here), 4 land, 5 land, 6 RTL, 7 brake.
* HEARTBEAT: base_mode STABILIZE | MANUAL_INPUT | CUSTOM_MODE (+ GUIDED_ENABLED in the position
  modes, + SAFETY_ARMED), system_status STANDBY while land_complete. Parameters are C-cast encoded.
"""
from __future__ import annotations

import math

import numpy as np

from protocol.codec import mavlink
from protocol.params import C_CAST, INT32, REAL32, ParamSpec

from .autopilot import (FORCE_DISARM_MAGIC, NAV_ALTHOLD, NAV_EXTERNAL, NAV_HOLD, NAV_IDLE, NAV_LAND, NAV_RTL,
                        NO_ACK)
from .profile_base import ProfileBase
from .setpoints import Setpoint, in_local_frame, parse_local_ned_ardupilot

STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, CIRCLE, LAND = 0, 1, 2, 3, 4, 5, 6, 7, 9
DRIFT, SPORT, FLIP, AUTOTUNE, POSHOLD, BRAKE, THROW, AVOID_ADSB = 11, 13, 14, 15, 16, 17, 18, 19
GUIDED_NOGPS, SMART_RTL, FLOWHOLD, FOLLOW, ZIGZAG, SYSTEMID, AUTOROTATE, AUTO_RTL, TURTLE = \
    20, 21, 22, 23, 24, 25, 26, 27, 28
MODE_NAMES = {STABILIZE: "STABILIZE", ACRO: "ACRO", ALT_HOLD: "ALT_HOLD", AUTO: "AUTO", GUIDED: "GUIDED",
              LOITER: "LOITER", RTL: "RTL", CIRCLE: "CIRCLE", LAND: "LAND", DRIFT: "DRIFT", SPORT: "SPORT",
              FLIP: "FLIP", AUTOTUNE: "AUTOTUNE", POSHOLD: "POSHOLD", BRAKE: "BRAKE", THROW: "THROW",
              AVOID_ADSB: "AVOID_ADSB", GUIDED_NOGPS: "GUIDED_NOGPS", SMART_RTL: "SMARTRTL",
              FLOWHOLD: "FLOWHOLD", FOLLOW: "FOLLOW", ZIGZAG: "ZIGZAG", SYSTEMID: "SYSTEMID",
              AUTOROTATE: "AUTOROTATE", AUTO_RTL: "AUTO RTL", TURTLE: "TURTLE"}
_SIMULATED = {STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE}
_NAV_OF_MODE = {GUIDED: NAV_EXTERNAL, LOITER: NAV_HOLD, POSHOLD: NAV_HOLD, BRAKE: NAV_HOLD, ALT_HOLD: NAV_ALTHOLD,
                STABILIZE: NAV_ALTHOLD, RTL: NAV_RTL, LAND: NAV_LAND, AUTO: NAV_HOLD}
# mode.h allows_arming() false (AUTO: unless AUTO_OPTIONS bit 0, which we do not have)
_NOT_ARMABLE = {LAND, RTL, SMART_RTL, BRAKE, CIRCLE, FLIP, AUTOTUNE, AVOID_ADSB, FOLLOW, SYSTEMID, AUTO, AUTO_RTL}
# 4.5 GCS_MAVLINK_Copter::base_mode: GUIDED_ENABLED in these
_GUIDED_FLAG_MODES = {AUTO, RTL, LOITER, AVOID_ADSB, FOLLOW, GUIDED, CIRCLE, POSHOLD, BRAKE, SMART_RTL}
_TAKEOFF_MODES = {GUIDED, LOITER, POSHOLD}  # has_user_takeoff(), whatever param3 says
_TAKEOFF_MODES_NO_NAV = {ALT_HOLD, SPORT, FLOWHOLD}  # only with param3 != 0 ("need not navigate")
FS_GCS_ACTIONS = {1: "rtl", 2: "rtl", 3: "rtl", 4: "land", 5: "land", 6: "rtl", 7: "brake"}

# REQUEST_DATA_STREAM groups (GCS_MAVLink_Copter.cpp all_stream_entries) -> the messages we produce in each.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_RAW_SENSORS: (),
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS,),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: (),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                       mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_EXTRA2: (),
    mavlink.MAV_DATA_STREAM_EXTRA3: (),
}
TIMESYNC_REQUEST_S = 10.0
LAND_DETECTOR_TRIGGER_S = 1.0


class ArduPilotProfile(ProfileBase):
    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    param_encoding = C_CAST
    param_capability = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    sw_version = (4 << 24) | (5 << 16) | (0 << 8) | 0xFF  # ArduCopter 4.5.0 official
    landed_confirm_s = LAND_DETECTOR_TRIGGER_S
    armed_text = "Arming motors"

    def __init__(self, ap) -> None:
        super().__init__(ap)
        self.mode = STABILIZE
        self.land_complete = ap.on_ground
        self._spool_until_s: float | None = None  # NAV_TAKEOFF accepted: motors spooling up until then
        self._takeoff_alt_m = 0.0  # above home
        self._taking_off = False  # the TakeOff sub-mode (spool-up, slew, climb) is running
        self._idle_since_s: float | None = None  # DISARM_DELAY's timer
        self._gcs_failsafe = False
        self._guid_timed_out = False
        self._home_pending = True  # HOME_POSITION + GPS_GLOBAL_ORIGIN go out once home is set (first tick)
        ap.nav = ap.nav if ap.on_ground else NAV_HOLD

    def param_specs(self) -> list[ParamSpec]:
        return [
            ParamSpec("FS_GCS_ENABLE", INT32, 0, 0, 7, "GCS failsafe: 0 off, 1 RTL, 3 SmartRTL/RTL, "
                      "4 SmartRTL/land, 5 land, 6 DO_LAND_START/RTL, 7 brake/land"),
            ParamSpec("FS_GCS_TIMEOUT", REAL32, 5.0, 2.0, 120.0, "GCS heartbeat loss timeout, s"),
            ParamSpec("SYSID_MYGCS", INT32, 255, 1, 255, "the ground station's sysid (only its heartbeats count)"),
            ParamSpec("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0, "GUIDED velocity/accel target timeout, s"),
            ParamSpec("DISARM_DELAY", INT32, 10, 0, 127, "auto-disarm on the ground at idle, s (0 off)"),
            ParamSpec("MOT_SPOOL_TIME", REAL32, 0.5, 0.05, 2.0, "motor spool-up before a takeoff, s"),
            ParamSpec("TKOFF_SLEW_TIME", REAL32, 2.0, 0.25, 5.0, "takeoff throttle slew time, s"),
            ParamSpec("MOT_THST_HOVER", REAL32, 0.35, 0.125, 0.6875, "hover throttle (lift-off in the slew)"),
            ParamSpec("WPNAV_SPEED_UP", REAL32, 250.0, 10.0, 1000.0, "climb speed, cm/s"),
            ParamSpec("LAND_SPEED", REAL32, 50.0, 30.0, 200.0, "final landing descent speed, cm/s"),
            *self.gain_specs(),
        ]

    def takeoff_speed_m_s(self) -> float:
        return self.p("WPNAV_SPEED_UP") / 100.0

    def land_speed_m_s(self) -> float:
        return self.p("LAND_SPEED") / 100.0

    def takeoff_ramp(self, elapsed_s: float) -> tuple[float, float]:
        """The throttle slew (0 to full over TKOFF_SLEW_TIME): nothing rises until the throttle
        passes MOT_THST_HOVER, then the climb rate ramps up over the rest of the slew."""
        speed, slew_s = self.takeoff_speed_m_s(), self.p("TKOFF_SLEW_TIME")
        hover = self.p("MOT_THST_HOVER")
        climbing_s, ramp_s = elapsed_s - hover * slew_s, (1.0 - hover) * slew_s
        if climbing_s <= 0:
            return 0.0, 0.0
        if climbing_s < ramp_s:
            return 0.5 * speed * climbing_s * climbing_s / ramp_s, speed * climbing_s / ramp_s
        return speed * (climbing_s - 0.5 * ramp_s), speed

    def disarmed_text(self, reason: str) -> str:
        return "Disarming motors"

    def gain_param_names(self) -> dict[str, str]:
        """PX4's names for the gains, but ArduCopter's own for the horizontal position loop
        (AC_PosControl: PSC_POSXY_P, PSC_VELXY_P), which a ground station reads."""
        names = super().gain_param_names()
        for px4, ardupilot in (("MPC_XY_P", "PSC_POSXY_P"), ("MPC_XY_VEL_P_ACC", "PSC_VELXY_P")):
            names[ardupilot] = names.pop(px4)
        return names

    def default_rates_hz(self) -> dict[int, float]:
        return {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0}  # every SRx_ rate is 0 on Copter

    def register_streams(self, now: float) -> None:
        self.ap.ep.register_stream(mavlink.MAVLINK_MSG_ID_TIMESYNC, self._timesync_request, TIMESYNC_REQUEST_S, now)

    def _timesync_request(self, now: float):
        return mavlink.MAVLink_timesync_message(0, int(self.ap.since_boot_s(now) * 1e9))

    def _push_home(self, now: float) -> None:
        ap = self.ap
        ap._send_all(ap.home_position(now))
        ap._send_all(ap.gps_global_origin(now))

    # ------------------------------------------------------------------ heartbeat, landed state
    def heartbeat_fields(self, now: float):
        ap = self.ap
        base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                | mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if self.mode in _GUIDED_FLAG_MODES:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if ap.failsafe:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_STANDBY if self.land_complete else mavlink.MAV_STATE_ACTIVE
        return mavlink.MAV_TYPE_QUADROTOR, base, self.mode, status

    def landed_state(self, now: float) -> int:
        if self.land_complete:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.ap.nav == NAV_LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        if self._taking_off:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def sends_position_target(self, now: float) -> bool:
        return self.mode == GUIDED  # only while in_guided_mode()

    def is_gcs_heartbeat(self, m) -> bool:
        return m.get_srcSystem() == self.ap.params.values["SYSID_MYGCS"]  # its MAV type does not matter

    # ------------------------------------------------------------------ modes
    def set_mode(self, mode: int, now: float) -> int:
        ap = self.ap
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED
        name = MODE_NAMES.get(mode)
        if name is None:
            ap.say(mavlink.MAV_SEVERITY_WARNING, f"No such mode {mode}")
            return mavlink.MAV_RESULT_FAILED
        if mode not in _SIMULATED:
            ap.say(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {name} failed: not simulated")
            return mavlink.MAV_RESULT_FAILED
        if mode == AUTO and ap.armed:  # no mission: init fails (its checks are skipped while disarmed)
            ap.say(mavlink.MAV_SEVERITY_WARNING, "Mode change to AUTO failed: init failed")
            return mavlink.MAV_RESULT_FAILED
        self._enter(mode, now)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter(self, mode: int, now: float) -> None:
        ap = self.ap
        self.mode = mode
        self._cancel_takeoff()
        if mode == GUIDED:
            ap.setpoint = None  # GUIDED starts by holding where it is
        self._fly_mode(now)
        ap._send_all(ap.heartbeat(now))  # Copter::set_mode pushes a HEARTBEAT on every mode change (all links)

    def _fly_mode(self, now: float) -> None:
        ap = self.ap
        nav = _NAV_OF_MODE[self.mode]
        if (self.land_complete or not ap.armed) and nav != NAV_LAND:
            nav = NAV_IDLE  # ground handling (is_disarmed_or_landed)
        ap.set_nav(nav, now)

    def cmd_set_mode(self, cmd, now: float) -> int:
        if not all(math.isfinite(p) and abs(p) < 256 for p in (cmd.param1, cmd.param2)):
            return mavlink.MAV_RESULT_DENIED  # int() of NaN/inf raises; modes are small integers
        if not (int(cmd.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink.MAV_RESULT_DENIED
        return self.set_mode(int(cmd.param2), now)

    def set_mode_message(self, base_mode: int, custom_mode: int, now: float, source_component: int) -> None:
        if base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:  # without it: nothing (and no ACK)
            self.set_mode(int(custom_mode), now)
        return None

    def cmd_land(self, cmd, now: float) -> int:
        return self.set_mode(LAND, now)

    def cmd_rtl(self, cmd, now: float) -> int:
        return self.set_mode(RTL, now)

    def enter_failsafe_mode(self, action: str, now: float) -> None:
        self._enter({"hold": LOITER, "land": LAND, "rtl": RTL, "brake": BRAKE}[action], now)

    # ------------------------------------------------------------------ takeoff
    def cmd_takeoff(self, cmd, now: float) -> int:
        """handle_MAV_CMD_NAV_TAKEOFF -> Mode::do_user_takeoff: every refusal is FAILED, silent."""
        ap = self.ap
        if getattr(cmd, "frame", mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT) != mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            return mavlink.MAV_RESULT_DENIED  # COMMAND_INT in another frame
        if not ap.armed or not self.land_complete:
            return mavlink.MAV_RESULT_FAILED
        if self.mode not in _TAKEOFF_MODES and not (self.mode in _TAKEOFF_MODES_NO_NAV and cmd.param3 != 0):
            return mavlink.MAV_RESULT_FAILED
        altitude_m = float(cmd.param7)
        current_m = -float(ap.p_local()[2])  # above home (the spawn point)
        if not math.isfinite(altitude_m) or int(altitude_m * 100) <= int(current_m * 100):
            return mavlink.MAV_RESULT_FAILED
        self._takeoff_alt_m = altitude_m
        if self._taking_off:
            # A repeat (a retry whose first ACK was lost): _TakeOff::start only sets the new target;
            # the motors' spool state and the throttle slew go on where they are.
            if self._spool_until_s is None:  # climbing already: to the new altitude above home
                ap.takeoff_z_local = -altitude_m
            return mavlink.MAV_RESULT_ACCEPTED
        self._taking_off = True
        self._spool_until_s = now + self.p("MOT_SPOOL_TIME")  # THROTTLE_UNLIMITED requested: spool up first
        self._idle_since_s = None  # the spool-up resets DISARM_DELAY's timer
        ap.set_nav(NAV_IDLE, now)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cancel_takeoff(self) -> None:
        self._taking_off = False
        self._spool_until_s = None

    def takeoff_complete(self, now: float) -> None:
        ap = self.ap
        z_target = ap.takeoff_z_local
        self._taking_off = False
        if self.mode == GUIDED:
            ap.setpoint = None
        ap.set_nav(NAV_EXTERNAL if self.mode == GUIDED else NAV_HOLD, now)
        ap.hold_local[2] = z_target

    # ------------------------------------------------------------------ arming
    def _arm_refusal(self) -> str | None:
        if self.mode in _NOT_ARMABLE:
            return f"{MODE_NAMES[self.mode]} mode not armable"
        if self._gcs_failsafe:
            return "GCS failsafe on"
        return None

    def cmd_arm_disarm(self, cmd, now: float) -> int:
        ap = self.ap
        if cmd.param1 == 1.0:
            if ap.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            reason = self._arm_refusal()
            if reason:
                ap.say(mavlink.MAV_SEVERITY_CRITICAL, f"Arm: {reason}")
                return mavlink.MAV_RESULT_FAILED
            ap.arm(now)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd.param1 == 0.0:
            if ap.armed and not self.land_complete and cmd.param2 != FORCE_DISARM_MAGIC:
                return mavlink.MAV_RESULT_FAILED  # no text
            ap.disarm(now, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def on_armed(self, now: float) -> None:
        self._idle_since_s = None
        self._push_home(now)  # arming resets an unlocked home
        self._fly_mode(now)

    def on_disarmed(self, now: float) -> None:
        self._cancel_takeoff()
        self._idle_since_s = None

    def auto_disarm(self, now: float) -> None:
        """Copter::auto_disarm_check (armed, with ground contact): DISARM_DELAY s of land_complete at
        ground idle; LAND and RTL's landing at once."""
        ap = self.ap
        if not self.land_complete or self._taking_off:
            self._idle_since_s = None
            return
        if self.mode == LAND or (self.mode == RTL and ap.nav == NAV_LAND):
            ap.disarm(now, "landing")
            return
        delay_s = ap.params.values["DISARM_DELAY"]
        if delay_s <= 0:
            return
        if self._idle_since_s is None:
            self._idle_since_s = now
        elif now - self._idle_since_s >= delay_s:
            ap.disarm(now, "landing")

    # ------------------------------------------------------------------ commands and streams
    def cmd_capabilities(self, cmd, now: float):
        if cmd.param1 != 1:
            return mavlink.MAV_RESULT_FAILED
        self.ap.ep.ack(cmd, mavlink.MAV_RESULT_ACCEPTED)  # the version is queued: it follows the ACK
        self.ap._send(self.ap.autopilot_version(now), cmd.get_srcSystem())
        return NO_ACK

    def stream_command(self, cmd, now: float):
        """GCS_Common.cpp: set_message_interval, handle_command_get_message_interval,
        handle_command_request_message."""
        ap, command = self.ap, cmd.command
        ep = ap.ep
        msg_id = int(cmd.param1) if abs(cmd.param1) < 1 << 24 else -1
        provider = ep.streams.provider(msg_id)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            interval_us = cmd.param2
            if provider is None or cmd.param3 != 0 or not abs(interval_us) < 2 ** 31:
                return mavlink.MAV_RESULT_DENIED
            if interval_us < 0 and interval_us != -1:
                return mavlink.MAV_RESULT_DENIED
            if interval_us > 0:
                interval_us = min(max(interval_us, 1000.0), 60e6)
            ep.set_message_interval(msg_id, interval_us, now)
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if provider is None:
                ap._send(mavlink.MAVLink_message_interval_message(max(0, min(msg_id, 0xFFFF)), 0),
                         cmd.get_srcSystem())
                return mavlink.MAV_RESULT_FAILED
            return ep.handle_stream_command(cmd, now)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg = provider(now) if provider is not None else None
            if msg is None:
                return mavlink.MAV_RESULT_FAILED
            ep.ack(cmd, mavlink.MAV_RESULT_ACCEPTED)
            ap._send(msg, cmd.get_srcSystem())  # send_message() queues it on this link: after the ACK
            return NO_ACK
        return None

    def request_data_stream(self, stream_id: int, rate_hz: int, start: int, now: float) -> None:
        """GCS_Param.cpp handle_request_data_stream: start 0 stops, 1 sets the rate, others nothing."""
        if start not in (0, 1):
            return
        if stream_id == mavlink.MAV_DATA_STREAM_ALL:
            groups = DATA_STREAMS.values()
        elif stream_id in DATA_STREAMS:
            groups = (DATA_STREAMS[stream_id],)
        else:
            return
        interval_us = -1 if not start or rate_hz <= 0 else 1e6 / rate_hz
        for group in groups:
            for msg_id in group:
                self.ap.ep.set_message_interval(msg_id, interval_us, now)

    # ------------------------------------------------------------------ setpoints
    def parse_setpoint(self, msg, now: float):
        """GCS_MAVLINK_Copter::handle_message_set_position_target_local_ned."""
        ap = self.ap
        if self.mode != GUIDED:  # not in_guided_mode(): dropped before anything is read
            ap.counters["setpoint_ignored_not_guided"] += 1
            return None
        parsed = parse_local_ned_ardupilot(msg)
        if parsed.__class__ is str:
            ap.refuse_setpoint(parsed, now, say=False)
            return _STOP  # mode_guided.init(true): zero velocity, the vehicle stops
        frame = parsed.frame
        if frame != mavlink.MAV_FRAME_LOCAL_NED:
            body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
            parsed = in_local_frame(parsed, float(ap.fleet.euler_rad[ap.i, 2]), ap.p_local(), rotate_position=body,
                                    add_position=True, relative_yaw=body)  # 7, 8, 9: from where it is
        return parsed

    def on_setpoint(self, sp, now: float) -> None:
        ap = self.ap
        self._guid_timed_out = False
        self._cancel_takeoff()  # a setpoint replaces the TakeOff sub-mode at once
        if self.land_complete or not ap.armed:
            if ap.nav != NAV_IDLE:
                ap.set_nav(NAV_IDLE, now)  # ground handling: it stays on the ground
        elif ap.nav != NAV_EXTERNAL:
            ap.set_nav(NAV_EXTERNAL, now)

    def active_setpoint(self, now: float):
        return self.ap.setpoint

    # ------------------------------------------------------------------ per tick
    def update(self, now: float) -> None:
        ap = self.ap
        pv = ap.params.values  # read every tick: the live dict, not a call per parameter
        if self.land_complete:
            if ap.on_ground_since_s is None and ap.armed:
                self.land_complete = False  # lift-off detected
        elif ap.on_ground_since_s is not None and now - ap.on_ground_since_s >= LAND_DETECTOR_TRIGGER_S:
            self._landed(now)
        if self._spool_until_s is not None and now >= self._spool_until_s:
            self._spool_until_s = None  # spooled up: the throttle slews and the climb starts
            ap.start_takeoff(self._takeoff_alt_m + float(ap.p_local()[2]), now)
        if self._home_pending:
            self._home_pending = False
            self._push_home(now)
        sp = ap.setpoint
        if sp is not None and not self._guid_timed_out and now - ap.last_setpoint_s > pv["GUID_TIMEOUT"]:
            self._guid_timeout(sp, now)
        if pv["FS_GCS_ENABLE"] and ap.last_gcs_heartbeat_s is not None:
            lost = now - ap.last_gcs_heartbeat_s > pv["FS_GCS_TIMEOUT"]
            if lost != self._gcs_failsafe:
                self._gcs_failsafe_changed(lost, now)

    def _landed(self, now: float) -> None:
        """land_complete set (1 s of ground contact): ground handling from now on."""
        ap = self.ap
        self.land_complete = True
        self._cancel_takeoff()
        if ap.nav != NAV_LAND:
            ap.set_nav(NAV_IDLE, now)

    def _guid_timeout(self, sp: Setpoint, now: float) -> None:
        """GUID_TIMEOUT: velocity and acceleration go to zero; a position target stays."""
        ap = self.ap
        self._guid_timed_out = True
        v = sp.values
        if not sp.has_position:
            ap.setpoint = None  # VelAccel / Accel: stop where it is
            ap.hold_local = ap.p_local()
        elif any(x == x for x in v[3:9]):  # PosVelAccel: keep the position, zero the rest
            ap.setpoint = _position_only(sp)
        else:
            return  # Pos: never times out
        ap.setpoint_dirty = True

    def _gcs_failsafe_changed(self, lost: bool, now: float) -> None:
        """events.cpp failsafe_gcs_check / failsafe_gcs_on_event."""
        ap = self.ap
        self._gcs_failsafe = lost
        if not lost:
            ap.failsafe = None
            ap.say(mavlink.MAV_SEVERITY_INFO, "GCS Failsafe Cleared")  # the mode is not restored
            return
        if not ap.armed:
            ap.failsafe = "GCS lost"  # CRITICAL in the heartbeat, arming refused
            return
        if self.land_complete:
            ap.failsafe = "GCS lost"
            ap.say(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: GCS lost, disarm")
            ap.disarm(now, "failsafe")
            return
        action = FS_GCS_ACTIONS.get(int(self.p("FS_GCS_ENABLE")), "rtl")
        ap.apply_failsafe(action, "GCS lost", now)


def _position_only(sp: Setpoint) -> Setpoint:
    nan3 = [math.nan] * 3
    values = list(sp.values[0:3]) + nan3 + nan3
    return _setpoint(values, sp.yaw_rad, math.nan, sp.type_mask | 0x1F8)


def _setpoint(values, yaw_rad, yaw_rate, mask) -> Setpoint:
    return Setpoint(np.array(values[0:3]), np.array(values[3:6]), np.array(values[6:9]), yaw_rad, yaw_rate, mask,
                    mavlink.MAV_FRAME_LOCAL_NED)


_STOP = _setpoint([math.nan] * 3 + [0.0, 0.0, 0.0] + [math.nan] * 3, math.nan, math.nan, 0x0DC7)
