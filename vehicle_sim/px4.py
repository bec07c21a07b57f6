"""PX4 behaviour (v1.14-era semantics) for the simulated autopilot.

Modes: AUTO.LOITER (hold; the boot mode, as there is no RC), AUTO.TAKEOFF (then AUTO.LOITER),
AUTO.LAND, AUTO.RTL, OFFBOARD. Manual modes need RC and are refused. OFFBOARD may be entered (or
armed in) only while setpoints stream above 2 Hz and have for a second. Failsafes:
* offboard loss: no setpoint for COM_OF_LOSS_T -> hold, then COM_OBL_RC_ACT after COM_FAIL_ACT_T;
* datalink loss: no GCS heartbeat for COM_DL_LOSS_T (once one was seen) -> NAV_DLL_ACT.
Without RC, the RC-dependent actions (position/altitude/manual) fall back to hold.
"""
from __future__ import annotations

import math

from protocol import modes as m
from protocol.codec import mavlink
from protocol.params import BYTEWISE, INT32, REAL32, ParamSpec

from .autopilot import NAV_EXTERNAL, NAV_HOLD, NAV_LAND, NAV_RTL, NAV_TAKEOFF
from .profile_base import ProfileBase

OBL_ACTIONS = {0: "hold", 1: "hold", 2: "hold", 3: "rtl", 4: "land", 5: "hold", 6: "terminate", 7: "disarm"}
DLL_ACTIONS = {1: "hold", 2: "rtl", 3: "land", 4: "land", 5: "terminate", 6: "disarm"}

LOITER = (m.PX4_AUTO, m.PX4_AUTO_LOITER)
TAKEOFF = (m.PX4_AUTO, m.PX4_AUTO_TAKEOFF)
LAND = (m.PX4_AUTO, m.PX4_AUTO_LAND)
RTL = (m.PX4_AUTO, m.PX4_AUTO_RTL)
OFFBOARD = (m.PX4_OFFBOARD, 0)
_NEEDS_RC = {m.PX4_MANUAL, m.PX4_ALTCTL, m.PX4_POSCTL, m.PX4_ACRO, m.PX4_STABILIZED}


class PX4Profile(ProfileBase):
    name = "px4"
    mav_autopilot = mavlink.MAV_AUTOPILOT_PX4
    param_encoding = BYTEWISE
    param_capability = mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    sw_version = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF  # 1.14.0 release
    setpoint_frames = (mavlink.MAV_FRAME_LOCAL_NED,)

    def __init__(self, ap) -> None:
        super().__init__(ap)
        self.mode = LOITER
        self._failsafe_action: str | None = None
        self._failsafe_action_at_s = math.inf
        self._takeoff_alt_m = 0.0
        ap.nav = NAV_HOLD if not ap.on_ground else ap.nav

    def param_specs(self) -> list[ParamSpec]:
        return [
            ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, "offboard setpoint loss timeout, s"),
            ParamSpec("COM_OBL_RC_ACT", INT32, 0, 0, 7, "offboard loss action"),
            ParamSpec("COM_DL_LOSS_T", INT32, 10, 5, 300, "GCS heartbeat (datalink) loss timeout, s"),
            ParamSpec("NAV_DLL_ACT", INT32, 0, 0, 6, "datalink loss action: 0 off, 1 hold, 2 RTL, 3 land"),
            ParamSpec("COM_FAIL_ACT_T", REAL32, 5.0, 0.0, 25.0, "hold this long before a failsafe action, s"),
            ParamSpec("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, "auto-disarm after landing, s (-1 off)"),
            ParamSpec("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 20.0, "auto-disarm without takeoff, s (-1 off)"),
            ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 80.0, "takeoff altitude above home, m"),
            ParamSpec("MPC_TKO_SPEED", REAL32, 1.5, 0.5, 5.0, "takeoff climb rate, m/s"),
            ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, 0.3, 3.0, "landing descent rate, m/s"),
            *self.gain_specs(),
        ]

    # ------------------------------------------------------------------ parameters the core asks for
    def disarm_after_land_s(self) -> float:
        v = self.p("COM_DISARM_LAND")
        return math.inf if v < 0 else v

    def disarm_preflight_s(self) -> float:
        v = self.p("COM_DISARM_PRFLT")
        return math.inf if v < 0 else v

    def takeoff_speed_m_s(self) -> float:
        return self.p("MPC_TKO_SPEED")

    def land_speed_m_s(self) -> float:
        return self.p("MPC_LAND_SPEED")

    # ------------------------------------------------------------------ heartbeat
    def heartbeat_fields(self, now: float):
        guided = self.mode[0] in (m.PX4_AUTO, m.PX4_OFFBOARD)
        return (mavlink.MAV_TYPE_QUADROTOR, self.base_mode(guided), m.px4_custom_mode(*self.mode),
                self.system_status())

    # ------------------------------------------------------------------ modes
    def set_mode(self, mode: tuple[int, int], now: float) -> int:
        ap = self.ap
        if mode[0] in _NEEDS_RC:
            ap.say(mavlink.MAV_SEVERITY_WARNING, f"{m.PX4_MODE_NAMES.get(mode, mode)} needs RC: refused")
            return mavlink.MAV_RESULT_DENIED
        if mode not in (LOITER, TAKEOFF, LAND, RTL, OFFBOARD):
            ap.say(mavlink.MAV_SEVERITY_WARNING, f"mode {mode} not available")
            return mavlink.MAV_RESULT_DENIED
        if mode == OFFBOARD and not ap.setpoint_stream_ok(now):
            ap.say(mavlink.MAV_SEVERITY_WARNING, "Offboard refused: no setpoint stream")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode != self.mode or mode in (TAKEOFF,):
            self._enter(mode, now)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter(self, mode: tuple[int, int], now: float, altitude_m: float | None = None) -> None:
        ap = self.ap
        self.mode = mode
        ap.failsafe = None if mode == OFFBOARD else ap.failsafe
        if mode == LOITER:
            ap.set_nav(NAV_HOLD, now)
        elif mode == TAKEOFF:
            self._takeoff_alt_m = altitude_m if altitude_m is not None else self.p("MIS_TAKEOFF_ALT")
            ap.start_takeoff(self._takeoff_alt_m, now)
        elif mode == LAND:
            ap.set_nav(NAV_LAND, now)
        elif mode == RTL:
            ap.set_nav(NAV_RTL, now)
        elif mode == OFFBOARD:
            ap.set_nav(NAV_EXTERNAL, now)

    def cmd_set_mode(self, cmd, now: float) -> int:
        if not all(math.isfinite(p) and abs(p) < 256 for p in (cmd.param1, cmd.param2, cmd.param3)):
            return mavlink.MAV_RESULT_DENIED  # int() of NaN/inf raises; modes are small integers
        if not (int(cmd.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink.MAV_RESULT_DENIED
        return self.set_mode((int(cmd.param2), int(cmd.param3)), now)

    def set_mode_message(self, base_mode: int, custom_mode: int, now: float) -> None:
        if base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.set_mode(m.px4_decode(custom_mode), now)

    def enter_mode_named(self, name: str, now: float) -> int:
        return self.set_mode({"land": LAND, "rtl": RTL, "hold": LOITER}[name], now)

    def cmd_takeoff(self, cmd, now: float) -> int:
        ap = self.ap
        altitude = self.p("MIS_TAKEOFF_ALT")
        if math.isfinite(cmd.param7):  # PX4 takes an AMSL altitude here
            altitude = cmd.param7 - ap.origin.alt_amsl_m
            if altitude <= 0.5:
                ap.say(mavlink.MAV_SEVERITY_WARNING, "Takeoff altitude below home")
                return mavlink.MAV_RESULT_DENIED
        if not ap.on_ground and ap.armed:
            ap.say(mavlink.MAV_SEVERITY_WARNING, "Takeoff refused: already flying")
            return mavlink.MAV_RESULT_DENIED
        self._enter(TAKEOFF, now, altitude)
        return mavlink.MAV_RESULT_ACCEPTED

    def on_armed(self, now: float) -> None:
        if self.mode == TAKEOFF:  # armed in AUTO.TAKEOFF: the climb starts now
            self.ap.start_takeoff(self._takeoff_alt_m, now)

    def takeoff_complete(self, now: float) -> None:
        z_target = self.ap.takeoff_z_local
        self._enter(LOITER, now)
        self.ap.hold_local[2] = z_target  # hold the commanded altitude, not where the check fired

    def prearm_problem(self, now: float) -> str | None:
        ap = self.ap
        if not ap.on_ground:
            return "not on the ground"
        if self.mode == OFFBOARD and not ap.setpoint_stream_ok(now):
            return "offboard without setpoints"
        return None

    # ------------------------------------------------------------------ setpoints
    def on_setpoint(self, sp, now: float) -> None:
        pass

    def active_setpoint(self, now: float):
        return self.ap.setpoint

    # ------------------------------------------------------------------ failsafes
    def update(self, now: float) -> None:
        ap = self.ap
        pv = ap.params.values  # read every tick: the live dict, not a call per parameter
        if self.mode == OFFBOARD and now - ap.last_setpoint_s > pv["COM_OF_LOSS_T"]:
            self._trigger("no offboard setpoints", OBL_ACTIONS[int(pv["COM_OBL_RC_ACT"])], now)
        dll = DLL_ACTIONS.get(int(pv["NAV_DLL_ACT"]))
        if (dll and ap.armed and not ap.on_ground and ap.last_gcs_heartbeat_s is not None
                and now - ap.last_gcs_heartbeat_s > pv["COM_DL_LOSS_T"] and ap.failsafe != "datalink lost"):
            self._trigger("datalink lost", dll, now)
        if self._failsafe_action is not None and now >= self._failsafe_action_at_s:
            action, self._failsafe_action = self._failsafe_action, None
            if ap.failsafe is not None and action != "hold":
                ap.apply_failsafe(action, ap.failsafe, now)

    def _trigger(self, reason: str, action: str, now: float) -> None:
        """Hold at once; carry out `action` after COM_FAIL_ACT_T (PX4's failsafe delay)."""
        ap = self.ap
        ap.apply_failsafe("hold", reason, now)
        if action in ("terminate", "disarm") or self.p("COM_FAIL_ACT_T") <= 0:
            if action != "hold":
                ap.apply_failsafe(action, reason, now)
            return
        self._failsafe_action = action
        self._failsafe_action_at_s = now + self.p("COM_FAIL_ACT_T")

    def enter_failsafe_mode(self, action: str, now: float) -> None:
        self._enter({"hold": LOITER, "land": LAND, "rtl": RTL}[action], now)
