"""One simulated vehicle's autopilot at the MAVLink level: commands, modes, setpoints, telemetry,
parameters and failsafes, on top of its row of the fleet arrays.

The autopilot-specific rules (PX4 or ArduPilot: mode encoding, which mode takes external setpoints,
takeoff semantics, failsafe parameters) live in a profile (`px4.py`, `ardupilot.py`); this module is
what both share. Navigation is a small set of behaviours the profiles map their modes onto:

    idle      on the ground, motors stopped or at idle
    takeoff   climb to a target altitude above the takeoff point, then hold
    hold      hold a captured position
    althold   hold the altitude, no position hold (centred sticks in an altitude mode)
    external  follow the ground station's setpoints (PX4 OFFBOARD, ArduPilot GUIDED)
    land      descend at the landing speed; disarm once landed
    rtl       fly to home at the current altitude, then land
"""
from __future__ import annotations

import math
from collections import Counter, deque
from typing import Callable

import numpy as np

from protocol.clock import Clock
from protocol.codec import mavlink
from protocol.endpoint import Endpoint
from protocol.geo import GeoOrigin
from protocol.params import ParamServer
from protocol.signing import accepted_unsigned

from .setpoints import Setpoint

NAV_IDLE, NAV_TAKEOFF, NAV_HOLD, NAV_EXTERNAL, NAV_LAND, NAV_RTL = "idle", "takeoff", "hold", "external", "land", "rtl"
NAV_ALTHOLD = "althold"

TAKEOFF_DONE_M = 0.2  # within this of the takeoff altitude = takeoff complete
RTL_ARRIVED_M = 0.5
FORCE_DISARM_MAGIC = 21196  # COMPONENT_ARM_DISARM param2: disarm even in flight
STATUSTEXT_MAX = 50
STATUSTEXTS_KEPT = 200


class StateRows:
    """The fleet's state as Python floats, for the telemetry providers (no numpy scalars).

    A host converts the whole state once per tick for every provider (`rows = fleet.state.tolist()`
    while its endpoints are polled, None otherwise); without that, a row is converted live, so a
    write to the state between ticks is always seen."""

    def __init__(self, state) -> None:
        self._state = state
        self.rows: list[list[float]] | None = None

    def row(self, i: int) -> list[float]:
        rows = self.rows
        return rows[i] if rows is not None else self._state[i].tolist()


class Autopilot:
    """Vehicle `index` of `fleet`, speaking MAVLink through `endpoint`; its telemetry reads the state
    through `state_rows` (the host's per-tick conversion; default: live reads).

    Optionally a second link, the onboard link (`attach_onboard`): its own endpoint (own sequence
    numbers and stream table, as each PX4 MAVLink instance has), for a companion computer. Requests
    and commands are answered on the link they came on (`ep` is that link's endpoint while its
    messages are handled, the main link's otherwise); STATUSTEXT goes out on every link; setpoints
    and GCS heartbeats count from either."""

    def __init__(self, index: int, fleet, endpoint: Endpoint, clock: Clock, profile_cls,
                 geo_origin: GeoOrigin = GeoOrigin(), param_overrides: dict[str, float] | None = None,
                 state_rows: StateRows | None = None, vehicle_clock: tuple[float, float] = (0.0, 0.0)) -> None:
        self.i = index
        self.fleet = fleet
        self._state_rows = state_rows if state_rows is not None else StateRows(fleet.state)
        self.ep = endpoint  # the link being answered: the main one but while onboard messages are handled
        self.main_ep = endpoint
        self.onboard_ep: Endpoint | None = None
        self.links: tuple[Endpoint, ...] = (endpoint,)
        self.clock = clock
        self.boot_s = clock.time()
        # Its own clock (time_boot_ms, TIMESYNC): booted `booted_before_s` earlier, drifting by `drift_ppm`.
        booted_before_s, drift_ppm = vehicle_clock
        self._clock_zero_s = self.boot_s - booted_before_s
        self._clock_rate = 1.0 + drift_ppm * 1e-6
        # Geodetic origin of this vehicle's local frame: where it was spawned (its EKF origin).
        north, east, down = (float(v) for v in fleet.spawn_ned[index])
        self._spawn_ned = (north, east, down)  # the local frame's origin, fixed like `origin`
        self.origin = GeoOrigin(*geo_origin.to_geodetic(north, east, down))
        self.armed = False
        self.nav = NAV_IDLE
        self.hold_local = np.zeros(3)
        self.yaw_sp_rad = float(fleet.euler_rad[index, 2])
        self.takeoff_z_local = 0.0
        self.takeoff_start_s = 0.0
        self.took_off = False
        self.on_ground_since_s: float | None = self.boot_s if fleet.on_ground[index] else None
        self.armed_since_s = 0.0
        self.setpoint: Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.last_gcs_heartbeat_s: float | None = None
        self.failsafe: str | None = None  # why the vehicle is in a failsafe, for the heartbeat/statustext
        self.setpoint_dirty = True  # the fleet arrays need rewriting (behaviour or target changed)
        self.counters: Counter[str] = Counter()
        # The latest STATUSTEXTs (bounded: a flood of refused requests must not grow memory).
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=STATUSTEXTS_KEPT)
        self._said_at: dict[str, float] = {}
        self._statustext_id = 0  # the id of the last chunked STATUSTEXT
        self.profile = profile_cls(self)
        self.params = ParamServer(self.profile.param_specs(), self.profile.param_encoding, self._send,
                                  self._param_changed)
        for name, value in (param_overrides or {}).items():
            if name not in self.params.specs:
                raise ValueError(f"unknown parameter {name!r} for {self.profile.name}")
            self.params.set_local(name, value)
        self._register_streams()
        self._commands: dict[int, Callable] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_NAV_TAKEOFF: self.profile.cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_DO_SET_MODE: self.profile.cmd_set_mode,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_capabilities,
        }
        self._handlers: dict[str, Callable] = {
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "HEARTBEAT": self._on_heartbeat,
            "SET_MODE": self._on_set_mode,
            "TIMESYNC": self._on_timesync,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "PARAM_REQUEST_LIST": self._on_param,
            "PARAM_REQUEST_READ": self._on_param,
            "PARAM_SET": self._on_param,
        }

    # ------------------------------------------------------------------ small helpers
    @property
    def system_id(self) -> int:
        return self.ep.system_id

    def now(self) -> float:
        return self.clock.time()

    def since_boot_s(self, now: float) -> float:
        """Its own clock at scheduler time `now` (what PX4's hrt_absolute_time() is to PX4)."""
        return (now - self._clock_zero_s) * self._clock_rate

    def time_boot_ms(self, now: float) -> int:
        return int(self.since_boot_s(now) * 1000) & 0xFFFFFFFF

    def _send(self, msg, target_system: int | None = None) -> None:
        """On the link being answered (see the class docstring)."""
        self.ep.send(msg, target_system)

    def _send_all(self, msg, target_system: int | None = None) -> None:
        """On every link (what PX4 and ArduPilot send to all their MAVLink instances)."""
        for ep in self.links:
            ep.send(msg, target_system)

    def say(self, severity: int, text: str) -> None:
        """STATUSTEXT to everyone on the link (and kept for tests and logs). A text longer than the
        50 characters a STATUSTEXT holds goes out in chunks with one id, as PX4 and ArduPilot send
        theirs (a receiver that ignores id and chunk_seq sees several texts)."""
        self.statustexts.append((self.now(), severity, text))
        raw = text.encode("ascii", "replace")
        if len(raw) <= STATUSTEXT_MAX:
            self._send_all(mavlink.MAVLink_statustext_message(severity, raw))
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for seq, start in enumerate(range(0, len(raw) + 1, STATUSTEXT_MAX)):  # the last chunk ends in NUL
            self._send_all(mavlink.MAVLink_statustext_message(severity, raw[start:start + STATUSTEXT_MAX],
                                                              self._statustext_id, seq))

    def p_local(self) -> np.ndarray:
        """This vehicle's position in its own local frame (a fresh (3,) array)."""
        return self.fleet.p_ned[self.i] - self.fleet.spawn_ned[self.i]

    @property
    def on_ground(self) -> bool:
        return bool(self.fleet.on_ground[self.i])

    def landed(self, now: float) -> bool:
        """The land detector's verdict: ground contact for the profile's confirmation time."""
        return self.on_ground_since_s is not None and now - self.on_ground_since_s >= self.profile.landed_confirm_s

    def say_once_a_second(self, severity: int, text: str, now: float) -> None:
        """STATUSTEXT, each text at most once a second (a flood of refused requests stays a trickle)."""
        if now - self._said_at.get(text, -math.inf) >= 1.0:
            if len(self._said_at) > 64:
                self._said_at.clear()
            self._said_at[text] = now
            self.say(severity, text)

    def _param_changed(self, name: str, value: float) -> None:
        self.profile.param_changed(name, value)

    # ------------------------------------------------------------------ navigation
    def set_nav(self, nav: str, now: float) -> None:
        """Enter a behaviour; hold and land capture the current position as their target."""
        if nav in (NAV_HOLD, NAV_LAND, NAV_RTL, NAV_TAKEOFF) or nav != self.nav:
            self.hold_local = self.p_local()
            self.yaw_sp_rad = float(self.fleet.euler_rad[self.i, 2])
        self.nav = nav
        self.setpoint_dirty = True

    def start_takeoff(self, altitude_above_ground_m: float, now: float) -> None:
        self.set_nav(NAV_TAKEOFF, now)
        self.setpoint_dirty = True
        self.takeoff_z_local = float(self.p_local()[2]) - altitude_above_ground_m
        self.takeoff_start_s = now

    def arm(self, now: float) -> None:
        if not self.armed:
            self.armed = True
            self.armed_since_s = now
            self.took_off = not self.on_ground  # armed in the air counts as taken off (PX4 Commander)
            self.say(mavlink.MAV_SEVERITY_INFO, self.profile.armed_text)
            self.profile.on_armed(now)

    def disarm(self, now: float, reason: str = "command") -> None:
        """reason: command, landing, preflight, failsafe (the profile words it as its autopilot does)."""
        if self.armed:
            self.armed = False
            self.say(mavlink.MAV_SEVERITY_INFO, self.profile.disarmed_text(reason))
            if self.on_ground:
                self.nav = NAV_IDLE
            self.profile.on_disarmed(now)
        elif self.on_ground:
            self.nav = NAV_IDLE

    def apply_failsafe(self, action: str, reason: str, now: float) -> None:
        """action: hold, land, rtl, terminate, disarm."""
        self.failsafe = reason
        self.counters[f"failsafe_{action}"] += 1
        self.say(mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: {reason}, {action}")
        if action == "terminate" or action == "disarm":
            self.armed = False
            self.nav = NAV_IDLE
            self.profile.on_disarmed(now)
        else:
            self.profile.enter_failsafe_mode(action, now)

    def update(self, now: float, on_ground: bool | None = None) -> None:
        """Periodic logic (the host calls this at its control rate): land detection, behaviour
        progress, failsafes, and the setpoint written into the fleet arrays. `on_ground`: the
        fleet's on_ground[i] as a bool, if the caller has it (the host converts the array once)."""
        if on_ground is None:
            on_ground = bool(self.fleet.on_ground[self.i])
        if on_ground:
            if self.on_ground_since_s is None:
                self.on_ground_since_s = now
        else:
            self.on_ground_since_s = None
            if self.armed:
                self.took_off = True
        self.profile.update(now)
        if self.armed and self.on_ground_since_s is not None:  # every auto-disarm needs ground contact
            self.profile.auto_disarm(now)
        nav = self.nav
        if nav == NAV_TAKEOFF or nav == NAV_RTL:  # the behaviours that progress by position
            self._progress_nav(now)
        self._write_fleet_setpoint(now, on_ground)  # the autopilot logic never moves the vehicle

    def _progress_nav(self, now: float) -> None:
        if self.nav == NAV_TAKEOFF and self.armed:
            if abs(float(self.p_local()[2]) - self.takeoff_z_local) < TAKEOFF_DONE_M:
                self.profile.takeoff_complete(now)
        elif self.nav == NAV_RTL:
            if np.hypot(*self.p_local()[:2]) < RTL_ARRIVED_M:
                self.set_nav(NAV_LAND, now)

    def _write_fleet_setpoint(self, now: float, on_ground: bool | None = None) -> None:
        f, i, nav = self.fleet, self.i, self.nav
        if on_ground is None:
            on_ground = bool(f.on_ground[i])
        f.armed[i] = self.armed and not (on_ground and (nav == NAV_IDLE or nav == NAV_HOLD)) \
            and not (nav == NAV_LAND and self.landed(now))
        # Static targets are written once; moving ones (takeoff ramp, yaw rate) every tick.
        sp = self.setpoint if nav == NAV_EXTERNAL else None
        moving = nav == NAV_TAKEOFF or (sp is not None and math.isfinite(sp.yaw_rate_rad_s))
        if not (self.setpoint_dirty or moving):
            return
        self.setpoint_dirty = False
        if nav == NAV_EXTERNAL:
            sp = self.profile.active_setpoint(now)
            if sp is not None:
                if math.isfinite(sp.yaw_rad):
                    self.yaw_sp_rad = sp.yaw_rad
                elif math.isfinite(sp.yaw_rate_rad_s):
                    self.yaw_sp_rad = _wrap(self.yaw_sp_rad + sp.yaw_rate_rad_s * self.profile.update_period_s)
                f.write_setpoint_row(i, sp.values, self.yaw_sp_rad)  # one cheap write, every setpoint
                return
        nan3 = _NAN3
        pos, vel, acc = nan3, nan3, nan3
        if self.nav == NAV_TAKEOFF:
            climbed_m, speed = self.profile.takeoff_ramp(now - self.takeoff_start_s)
            z_ramp = max(self.takeoff_z_local, self.hold_local[2] - climbed_m)
            pos = np.array([self.hold_local[0], self.hold_local[1], z_ramp])
            vel = np.array([0.0, 0.0, -speed if z_ramp > self.takeoff_z_local else 0.0])
        elif self.nav == NAV_HOLD or self.nav == NAV_IDLE:
            pos = self.hold_local
        elif self.nav == NAV_ALTHOLD:  # altitude held, no position hold: horizontal velocity 0
            pos = np.array([np.nan, np.nan, self.hold_local[2]])
        elif self.nav == NAV_LAND:
            pos = np.array([self.hold_local[0], self.hold_local[1], np.nan])
            vel = np.array([0.0, 0.0, self.profile.land_speed_m_s()])
        elif self.nav == NAV_RTL:
            pos = np.array([0.0, 0.0, self.hold_local[2]])
        elif self.nav == NAV_EXTERNAL:  # no active setpoint (above): hold
            pos = self.hold_local
        f.sp_pos_ned[i] = pos
        f.sp_vel_ned[i] = vel
        f.sp_acc_ned[i] = acc
        f.sp_yaw_rad[i] = self.yaw_sp_rad

    # ------------------------------------------------------------------ MAVLink in
    def on_messages(self, msgs, source) -> None:
        for m in msgs:
            handler = self._handlers.get(m.get_type())
            if handler is not None:
                handler(m)

    def attach_onboard(self, endpoint: Endpoint, now: float) -> None:
        """The onboard link's endpoint: the same telemetry providers, but only HEARTBEAT (1 Hz) and
        HOME_POSITION (0.5 Hz, one of PX4's onboard-mode streams) until the link asks for more. Leaner
        than PX4: its onboard mode (mavlink_main.cpp) also streams LOCAL_POSITION_NED at 30 Hz,
        ATTITUDE at 100, GLOBAL_POSITION_INT at 50 and more, unasked."""
        if self.onboard_ep is not None:
            raise ValueError(f"vehicle {self.system_id} has an onboard link already")
        self.onboard_ep = endpoint
        self.links = (self.main_ep, endpoint)
        for msg_id, provider in self._providers().items():
            endpoint.register_stream(msg_id, provider, ONBOARD_DEFAULT_PERIODS_S.get(msg_id), now)

    def on_onboard_messages(self, msgs, source) -> None:
        """Messages from the onboard link: handled as any, answered on that link."""
        answering, self.ep = self.ep, self.onboard_ep
        try:
            self.on_messages(msgs, source)
        finally:
            self.ep = answering  # (a synchronous network may nest one link's handling in another's)

    def _on_heartbeat(self, m) -> None:
        if self.profile.is_gcs_heartbeat(m) and not accepted_unsigned(m):  # datalink liveness: verified only
            self.last_gcs_heartbeat_s = self.now()

    def _on_command(self, cmd) -> None:
        now = self.now()
        if cmd.get_type() == "COMMAND_INT":
            cmd = _CommandIntParams(cmd)  # the handlers read param1..param7
        result = self.profile.command_target_refusal(cmd)
        if result is not None:
            self.counters["command_not_for_us"] += 1
        else:
            handler = self._commands.get(cmd.command)
            if handler is not None:
                result = handler(cmd, now)
            else:
                result = self.profile.stream_command(cmd, now)
                if result is None:
                    result = mavlink.MAV_RESULT_UNSUPPORTED
                    self.counters["unsupported_command"] += 1
        if result is not NO_ACK:
            self.ep.ack(cmd, result)

    def _on_setpoint(self, m) -> None:
        now = self.clock.time()
        parsed = self.profile.parse_setpoint(m, now)  # the profile refuses (and says so) or ignores: None
        if parsed is None:
            return
        self.last_setpoint_s = now
        self.setpoint = parsed
        self.setpoint_dirty = True
        self.counters["setpoints"] += 1
        self.profile.on_setpoint(parsed, now)
        if self.nav == NAV_EXTERNAL:
            self._write_fleet_setpoint(now)  # act on it now, not at the next control tick

    def refuse_setpoint(self, reason: str, now: float, say: bool = True) -> None:
        self.counters["setpoint_refused"] += 1
        if say:
            self.say_once_a_second(mavlink.MAV_SEVERITY_CRITICAL, reason, now)

    def _on_set_mode(self, m) -> None:
        if m.target_system not in (0, self.system_id):
            return
        result = self.profile.set_mode_message(m.base_mode, m.custom_mode, self.now(), m.get_srcComponent())
        if result is not None:  # PX4 answers SET_MODE as the DO_SET_MODE it turns it into
            src = m.get_srcSystem()
            self._send(mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_DO_SET_MODE, result, 0, 0, src,
                                                           m.get_srcComponent()), src)

    def _on_timesync(self, m) -> None:
        if m.tc1 == 0:  # a request: answer with our clock since boot (PX4's and ArduPilot's), echoing theirs
            now_ns = int(self.since_boot_s(self.now()) * 1e9)
            self._send(mavlink.MAVLink_timesync_message(now_ns, m.ts1), m.get_srcSystem())

    def _on_request_data_stream(self, m) -> None:
        if m.target_system not in (0, self.system_id):
            return
        self.profile.request_data_stream(m.req_stream_id, m.req_message_rate, m.start_stop, self.now())

    def _on_param(self, m) -> None:
        if getattr(m, "target_system", self.system_id) not in (0, self.system_id):
            return
        self.params.refusals.clear()  # said already; kept, they would grow without bound under a flood
        self.params.handle(m)
        for text in self.params.refusals:
            self.say(mavlink.MAV_SEVERITY_WARNING, text)

    # ------------------------------------------------------------------ commands
    def _cmd_arm_disarm(self, cmd, now: float):
        return self.profile.cmd_arm_disarm(cmd, now)

    def _cmd_land(self, cmd, now: float) -> int:
        return self.profile.cmd_land(cmd, now)

    def _cmd_rtl(self, cmd, now: float) -> int:
        return self.profile.cmd_rtl(cmd, now)

    def _cmd_capabilities(self, cmd, now: float):
        return self.profile.cmd_capabilities(cmd, now)

    # ------------------------------------------------------------------ telemetry
    def _register_streams(self) -> None:
        rates = self.profile.default_rates_hz()
        now = self.boot_s
        for msg_id, provider in self._providers().items():
            hz = rates.get(msg_id)
            self.ep.register_stream(msg_id, provider, None if not hz else 1.0 / hz, now)
        self.profile.register_streams(now)

    def _providers(self) -> dict:
        """The telemetry every link can stream, by message id."""
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self.gps_global_origin,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self.position_target_local_ned,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
        }

    def heartbeat(self, now: float):
        mav_type, base_mode, custom_mode, status = self.profile.heartbeat_fields(now)
        return mavlink.MAVLink_heartbeat_message(mav_type, self.profile.mav_autopilot, base_mode, custom_mode,
                                                 status, 3)

    def sys_status(self, now: float):
        sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE)
        return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 100, 16200, -1, -1, 0, 0, 0, 0, 0, 0)

    # The streamed providers read the fleet's state row once, as Python floats (see StateRows).
    def _state_row(self) -> list[float]:
        return self._state_rows.row(self.i)

    def attitude(self, now: float):
        s = self._state_row()
        return _ATTITUDE(self.time_boot_ms(now), s[6], s[7], s[8], s[9], s[10], s[11])

    def local_position_ned(self, now: float):
        s = self._state_row()
        n0, e0, d0 = self._spawn_ned
        return _LOCAL_POSITION_NED(self.time_boot_ms(now), s[0] - n0, s[1] - e0, s[2] - d0,
                                   s[3], s[4], s[5])

    def global_position_int(self, now: float):
        s = self._state_row()
        n0, e0, d0 = self._spawn_ned
        x, y, z = s[0] - n0, s[1] - e0, s[2] - d0
        lat, lon, alt = self.origin.to_geodetic(x, y, z)
        hdg = round(math.degrees(s[8]) * 100) % 36000
        return _GLOBAL_POSITION_INT(self.time_boot_ms(now), round(lat * 1e7), round(lon * 1e7),
                                    round(alt * 1000), round(-z * 1000), _cm(s[3]), _cm(s[4]), _cm(s[5]), hdg)

    def home_position(self, now: float):
        o = self.origin
        return mavlink.MAVLink_home_position_message(
            int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)), int(round(o.alt_amsl_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.since_boot_s(now) * 1e6))

    def gps_global_origin(self, now: float):
        o = self.origin
        return mavlink.MAVLink_gps_global_origin_message(int(round(o.lat_deg * 1e7)), int(round(o.lon_deg * 1e7)),
                                                         int(round(o.alt_amsl_m * 1000)),
                                                         int(self.since_boot_s(now) * 1e6))

    def extended_sys_state(self, now: float):
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          self.profile.landed_state(now))

    def landed_state(self, now: float) -> int:
        """EXTENDED_SYS_STATE.landed_state from ground contact and the behaviour (PX4's view)."""
        if self.on_ground:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.nav == NAV_TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.nav == NAV_LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def position_target_local_ned(self, now: float):
        if not self.profile.sends_position_target(now):
            return None
        f, i = self.fleet, self.i
        values = f.sp_pos_ned[i].tolist() + f.sp_vel_ned[i].tolist() + f.sp_acc_ned[i].tolist()
        mask = 1 << 11  # yaw rate not part of the active setpoint
        for bit, v in enumerate(values):
            if not math.isfinite(v):  # unused (NaN): flagged ignored, sent as 0
                mask |= 1 << bit
                values[bit] = 0.0
        return _POSITION_TARGET_LOCAL_NED(self.time_boot_ms(now), mavlink.MAV_FRAME_LOCAL_NED,
                                          mask, *values, float(f.sp_yaw_rad[i]), 0.0)

    def autopilot_version(self, now: float):
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | self.profile.param_capability)
        return mavlink.MAVLink_autopilot_version_message(
            caps, self.profile.sw_version, 0, 0, 0, b"\0" * 8, b"\0" * 8, b"\0" * 8, 0x1209, 0x5741,
            0x5349_4D00_0000_0000 | self.system_id)


_ATTITUDE = mavlink.MAVLink_attitude_message
_LOCAL_POSITION_NED = mavlink.MAVLink_local_position_ned_message
_GLOBAL_POSITION_INT = mavlink.MAVLink_global_position_int_message
_POSITION_TARGET_LOCAL_NED = mavlink.MAVLink_position_target_local_ned_message


class _CommandIntParams:
    """A COMMAND_INT seen as COMMAND_LONG parameters: x, y, z are its param5, param6, param7
    (x and y stay the wire's scaled integers)."""

    __slots__ = ("_msg", "param5", "param6", "param7")

    def __init__(self, msg) -> None:
        self._msg = msg
        self.param5, self.param6, self.param7 = float(msg.x), float(msg.y), msg.z

    def __getattr__(self, name: str):
        return getattr(self._msg, name)


ONBOARD_DEFAULT_PERIODS_S = {mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mavlink.MAVLINK_MSG_ID_HOME_POSITION: 2.0}
"""What an onboard link streams unasked. HOME_POSITION too: a companion flown without it starts its
formation a cycle later (its home is what the ground station's link always carried), and on a
bursty mesh that late start loses the leader's neighbours far more often (24 seeds: mean RMS 1.06 m
against 0.40 m with it)."""

NO_ACK = object()
"""A command handler's result when no COMMAND_ACK is to be sent (or the handler sent it itself)."""

_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, int(round(v_m_s * 100))))


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi
