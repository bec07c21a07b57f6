"""ArduPilot Copter behaviour (4.x semantics) for the simulated autopilot (`--autopilot ardupilot`).

Modes by number (HEARTBEAT.custom_mode): GUIDED (4) takes external setpoints and takeoff commands;
LAND (9), RTL (6); LOITER (5), POSHOLD (16), BRAKE (17), and without RC also STABILIZE (0) and
ALT_HOLD (2), hold position. Setpoints outside GUIDED are silently ignored; a position target is held
indefinitely, a velocity/acceleration target only for GUID_TIMEOUT. MAV_CMD_NAV_TAKEOFF works in
GUIDED while armed, param7 = altitude above home in metres. GCS failsafe: no GCS heartbeat for
FS_GCS_TIMEOUT -> FS_GCS_ENABLE action. Parameters are C-cast encoded.
"""
from __future__ import annotations

import math

from protocol import modes as m
from protocol.codec import mavlink
from protocol.params import C_CAST, INT32, REAL32, ParamSpec

from .autopilot import NAV_EXTERNAL, NAV_HOLD, NAV_LAND, NAV_RTL
from .profile_base import ProfileBase

STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE = 0, 2, 3, 4, 5, 6, 9, 16, 17
_HOLDING = {STABILIZE, ALT_HOLD, LOITER, POSHOLD, BRAKE}
FS_GCS_ACTIONS = {1: "rtl", 2: "rtl", 3: "rtl", 4: "land", 5: "land", 6: "rtl"}

# REQUEST_DATA_STREAM groups -> the messages we produce in each.
DATA_STREAMS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                                              mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    mavlink.MAV_DATA_STREAM_POSITION: (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                       mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (mavlink.MAVLINK_MSG_ID_ATTITUDE,),
    mavlink.MAV_DATA_STREAM_RAW_CONTROLLER: (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,),
}


class ArduPilotProfile(ProfileBase):
    name = "ardupilot"
    mav_autopilot = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    param_encoding = C_CAST
    param_capability = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    sw_version = (4 << 24) | (5 << 16) | (0 << 8) | 0xFF  # ArduCopter 4.5.0 official
    setpoint_frames = (mavlink.MAV_FRAME_LOCAL_NED,)

    def __init__(self, ap) -> None:
        super().__init__(ap)
        self.mode = STABILIZE
        ap.nav = ap.nav if ap.on_ground else NAV_HOLD

    def param_specs(self) -> list[ParamSpec]:
        return [
            ParamSpec("FS_GCS_ENABLE", INT32, 0, 0, 7, "GCS failsafe: 0 off, 1 RTL, 5 land"),
            ParamSpec("FS_GCS_TIMEOUT", REAL32, 5.0, 2.0, 120.0, "GCS heartbeat loss timeout, s"),
            ParamSpec("GUID_TIMEOUT", REAL32, 3.0, 0.1, 5.0, "GUIDED velocity/accel target timeout, s"),
            ParamSpec("DISARM_DELAY", INT32, 10, 0, 127, "auto-disarm on the ground, s (0 off)"),
            ParamSpec("WPNAV_SPEED_UP", REAL32, 250.0, 10.0, 1000.0, "climb speed, cm/s"),
            ParamSpec("LAND_SPEED", REAL32, 50.0, 30.0, 200.0, "final landing descent speed, cm/s"),
            *self.gain_specs(),
        ]

    def disarm_after_land_s(self) -> float:
        return 0.0  # LAND disarms as soon as the land detector is sure

    def disarm_preflight_s(self) -> float:
        v = self.p("DISARM_DELAY")
        return math.inf if v <= 0 else v

    def takeoff_speed_m_s(self) -> float:
        return self.p("WPNAV_SPEED_UP") / 100.0

    def land_speed_m_s(self) -> float:
        return self.p("LAND_SPEED") / 100.0

    def heartbeat_fields(self, now: float):
        return (mavlink.MAV_TYPE_QUADROTOR, self.base_mode(self.mode in (GUIDED, AUTO, RTL, LAND)), self.mode,
                self.system_status())

    # ------------------------------------------------------------------ modes
    def set_mode(self, mode: int, now: float) -> int:
        ap = self.ap
        if mode not in _HOLDING | {GUIDED, RTL, LAND}:
            ap.say(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {m.ARDUCOPTER_MODES.get(mode, mode)} failed")
            return mavlink.MAV_RESULT_FAILED
        if mode != self.mode:
            self._enter(mode, now)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter(self, mode: int, now: float) -> None:
        ap = self.ap
        self.mode = mode
        if mode == GUIDED:
            ap.setpoint = None  # GUIDED starts by holding where it is
            ap.set_nav(NAV_EXTERNAL if not ap.on_ground else ap.nav, now)
        elif mode == LAND:
            ap.set_nav(NAV_LAND, now)
        elif mode == RTL:
            ap.set_nav(NAV_RTL, now)
        else:
            ap.set_nav(NAV_HOLD, now)

    def cmd_set_mode(self, cmd, now: float) -> int:
        if not all(math.isfinite(p) and abs(p) < 256 for p in (cmd.param1, cmd.param2)):
            return mavlink.MAV_RESULT_DENIED  # int() of NaN/inf raises; modes are small integers
        if not (int(cmd.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink.MAV_RESULT_DENIED
        return self.set_mode(int(cmd.param2), now)

    def set_mode_message(self, base_mode: int, custom_mode: int, now: float) -> None:
        self.set_mode(int(custom_mode), now)

    def enter_mode_named(self, name: str, now: float) -> int:
        return self.set_mode({"land": LAND, "rtl": RTL, "hold": LOITER}[name], now)

    def cmd_takeoff(self, cmd, now: float) -> int:
        ap = self.ap
        if self.mode != GUIDED or not ap.armed or not ap.on_ground:
            ap.say(mavlink.MAV_SEVERITY_WARNING, "Takeoff needs GUIDED, armed, on the ground")
            return mavlink.MAV_RESULT_FAILED
        altitude = cmd.param7
        if not math.isfinite(altitude) or altitude <= 0:
            return mavlink.MAV_RESULT_DENIED
        ap.start_takeoff(float(altitude), now)
        return mavlink.MAV_RESULT_ACCEPTED

    def on_armed(self, now: float) -> None:
        pass

    def takeoff_complete(self, now: float) -> None:
        ap = self.ap
        z_target = ap.takeoff_z_local
        ap.setpoint = None
        ap.set_nav(NAV_EXTERNAL if self.mode == GUIDED else NAV_HOLD, now)
        ap.hold_local[2] = z_target

    def prearm_problem(self, now: float) -> str | None:
        if not self.ap.on_ground:
            return "not on the ground"
        if self.mode in (LAND, RTL, AUTO):
            return "Mode not armable"
        return None

    # ------------------------------------------------------------------ setpoints
    def on_setpoint(self, sp, now: float) -> None:
        if self.mode != GUIDED:
            self.ap.counters["setpoint_ignored_not_guided"] += 1
            return
        if self.ap.nav != NAV_EXTERNAL and not self.ap.on_ground and self.ap.nav != "takeoff":
            self.ap.set_nav(NAV_EXTERNAL, now)

    def active_setpoint(self, now: float):
        ap = self.ap
        sp = ap.setpoint
        if sp is None:
            return None
        if not sp.has_position and now - ap.last_setpoint_s > ap.params.values["GUID_TIMEOUT"]:
            return None  # a velocity target timed out: stop and hold
        return sp

    # ------------------------------------------------------------------ failsafes and streams
    def update(self, now: float) -> None:
        ap = self.ap
        pv = ap.params.values  # read every tick: the live dict, not a call per parameter
        action = FS_GCS_ACTIONS.get(int(pv["FS_GCS_ENABLE"]))
        if (action and ap.armed and not ap.on_ground and ap.last_gcs_heartbeat_s is not None
                and now - ap.last_gcs_heartbeat_s > pv["FS_GCS_TIMEOUT"] and ap.failsafe != "GCS lost"):
            ap.apply_failsafe(action, "GCS lost", now)
        if ap.nav == NAV_EXTERNAL and ap.setpoint is not None and self.active_setpoint(now) is None:
            ap.hold_local = ap.p_local()  # GUID_TIMEOUT: stop where it is
            ap.setpoint = None
            ap.setpoint_dirty = True

    def enter_failsafe_mode(self, action: str, now: float) -> None:
        self._enter({"hold": LOITER, "land": LAND, "rtl": RTL}[action], now)

    def request_data_stream(self, stream_id: int, rate_hz: int, start: int, now: float) -> None:
        groups = DATA_STREAMS.values() if stream_id == mavlink.MAV_DATA_STREAM_ALL else \
            [DATA_STREAMS.get(stream_id, ())]
        interval_us = -1 if not start or rate_hz <= 0 else 1e6 / rate_hz
        for group in groups:
            for msg_id in group:
                self.ap.ep.set_message_interval(msg_id, interval_us, now)
