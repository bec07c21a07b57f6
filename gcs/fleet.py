"""What the ground station knows about each vehicle, from the MAVLink it receives.

One `VehicleTrack` per system id: identity and autopilot profile (from HEARTBEAT.autopilot), mode,
armed and landed state, position and velocity in the vehicle's own local NED frame and in the
common frame the formation is computed in, attitude, home/origin, link health, and the runner
(link) to reach it through. `Fleet.handle` is the `on_messages` callback of every GCS link.

Common frame: each vehicle reports LOCAL_POSITION_NED from its own origin (where its EKF started,
as on a real PX4/ArduPilot). Its offset into the common frame comes from a known spawn offset
(simulation, surveyed pads) or, when none is given, from its GPS origin/home relative to the
common frame's geodetic origin.

Hostile or broken input must not become state: telemetry with non-finite or absurd values is
counted in the track's `rejected` and dropped. A track is bound to the address it was discovered
from; a message for its sysid from another address while the bound one is still talking is two
systems claiming one id (or a routing loop): it is dropped and reported in `duplicate_sysids`
(and the summary). An address that stayed silent for REBIND_AFTER_S gives the id up (a vehicle
that reconnected from a new port).

A vehicle is its autopilot component: the one whose HEARTBEAT says it is a flight controller
(protocol/components.py). Mode, armed state, profile, liveness and telemetry come from it alone.
Cameras, gimbals, companion computers and other ground stations send HEARTBEATs too, under a
vehicle's sysid or their own; they are kept as `ComponentTrack`s (`Fleet.components`, a vehicle's
`track.components`), never as vehicles, and their address never binds or rebinds a vehicle.

With signing on, frames accepted only because their message is allowed unsigned (RADIO_STATUS)
are unauthenticated claims: the fleet takes no vehicle state from them (no discovery, binding,
liveness, mode or telemetry), whatever the allow-list holds.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from protocol import modes
from protocol.codec import mavlink
from protocol.components import is_autopilot, type_name
from protocol.geo import GeoOrigin
from protocol.signing import accepted_unsigned
from protocol.timesync import ClockEstimator

PX4, ARDUPILOT, UNKNOWN = "px4", "ardupilot", "unknown"
REBIND_AFTER_S = 3.0
MAX_LOCAL_M = 1e5  # beyond 100 km of its own origin a reported position is garbage
MAX_SPEED_M_S = 1e3
STATUSTEXT_CHUNK_CHARS = 50  # STATUSTEXT.text's length: a chunk this long is not the last
MAX_CHUNKED_TEXTS = 8  # texts being reassembled per vehicle
BOOT_MS_WRAP_S = 2 ** 32 / 1000.0  # time_boot_ms is a uint32 of milliseconds
STAMP_HALF_MS_S = 0.0005  # time_boot_ms truncates: a sample was taken within the millisecond after its stamp
TIMESYNC_REQUESTS_KEPT = 64  # our requests whose answers are still accepted (a minute at 1 Hz)
MAX_COMPONENTS = 1024  # component records kept: spoofed sysids/compids must not grow memory without end


def profile_of(autopilot: int) -> str:
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    return UNKNOWN


@dataclass(slots=True)
class ComponentTrack:
    """A component heard by its HEARTBEAT that is not a vehicle's autopilot (camera, gimbal, companion
    computer, another ground station), or a second autopilot claiming a vehicle's sysid."""

    system_id: int
    component_id: int
    mav_type: int
    autopilot: int
    address: Any
    first_heard_s: float
    last_heard_s: float
    heartbeats: int = 1

    @property
    def kind(self) -> str:
        return type_name(self.mav_type)

    def as_dict(self, t0_s: float = 0.0) -> dict:
        return {"sysid": self.system_id, "compid": self.component_id, "type": self.kind,
                "autopilot": self.autopilot, "address": _fmt_address(self.address),
                "first_heard_t_s": round(self.first_heard_s - t0_s, 3),
                "last_heard_t_s": round(self.last_heard_s - t0_s, 3), "heartbeats": self.heartbeats}


@dataclass
class VehicleTrack:
    system_id: int
    component_id: int = 1
    runner: Any = None  # the EndpointRunner (link) this vehicle was heard on
    address: Any = None  # the source address it is bound to (see the module docstring)
    profile: str = UNKNOWN
    mav_type: int = 0
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    landed_state: int = mavlink.MAV_LANDED_STATE_UNDEFINED
    first_heard_s: float = math.nan
    last_heard_s: float = -math.inf
    last_heartbeat_s: float = -math.inf  # of its autopilot: mode and armed state are as fresh as this
    last_position_s: float = -math.inf
    # The latest telemetry as plain floats (the receive path runs thousands of times a second);
    # p_local_ned_m, v_ned_m_s and attitude_rad below give them as arrays.
    position_local_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw
    offset_ned_m: np.ndarray | None = None  # local origin in the common frame
    offset_source: str | None = None  # "spawn", "gps_origin", "home"
    origin_geo: tuple[float, float, float] | None = None  # (lat, lon, alt AMSL) of its local origin
    home_geo: tuple[float, float, float] | None = None
    global_geo: tuple[float, float, float] | None = None
    rtt_s: float = math.nan  # last TIMESYNC round trip
    clock: ClockEstimator = field(default_factory=ClockEstimator)  # its clock's offset, the link's latencies
    position_time_boot_ms: int = 0  # the vehicle's clock on the newest LOCAL_POSITION_NED
    # The shortest step of that clock between two positions received since the mission last looked:
    # the interval the vehicle sends at (loss makes some steps longer, never the shortest).
    position_step_ms: float = math.inf
    last_attitude_s: float = -math.inf
    last_landed_state_s: float = -math.inf  # EXTENDED_SYS_STATE
    out_of_order: int = 0  # older positions that arrived after newer ones (dropped)
    rejected: Counter = field(default_factory=Counter)  # dropped messages by reason
    statustexts: deque = field(default_factory=lambda: deque(maxlen=20))
    statustexts_received: int = 0  # all ever received (the deque keeps the latest)
    statustext_chunks: dict = field(default_factory=dict)  # id -> {chunk_seq: text}: long texts being reassembled
    mode_history: deque = field(default_factory=lambda: deque(maxlen=64))  # (t, mode name), latest changes
    components: dict = field(default_factory=dict)  # compid -> ComponentTrack: the system's other components

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        return _mode_name(self.profile, self.custom_mode)

    @property
    def p_local_ned_m(self) -> np.ndarray:
        return self._as_array("_p_array", self.position_local_ned_m)

    @p_local_ned_m.setter
    def p_local_ned_m(self, value) -> None:
        self.position_local_ned_m = _three_floats(value)

    @property
    def v_ned_m_s(self) -> np.ndarray:
        return self._as_array("_v_array", self.velocity_ned_m_s)

    @v_ned_m_s.setter
    def v_ned_m_s(self, value) -> None:
        self.velocity_ned_m_s = _three_floats(value)

    @property
    def attitude_rad(self) -> np.ndarray:
        return self._as_array("_att_array", self.attitude_rpy_rad)

    @attitude_rad.setter
    def attitude_rad(self, value) -> None:
        self.attitude_rpy_rad = _three_floats(value)

    def _as_array(self, slot: str, values: tuple) -> np.ndarray:
        """A read-only array of `values`, built once per new message (state lives in the tuples)."""
        cached = self.__dict__.get(slot)
        if cached is None or cached[0] is not values:
            array = np.array(values, float)
            array.flags.writeable = False
            cached = self.__dict__[slot] = (values, array)
        return cached[1]

    @property
    def p_common_ned_m(self) -> np.ndarray:
        if self.offset_ned_m is None:
            return np.full(3, np.nan)
        return self.p_local_ned_m + self.offset_ned_m

    def telemetry_age_s(self, now: float) -> float:
        return now - self.last_position_s

    def position_taken_s(self, now: float) -> float | None:
        """When the newest position was taken, on our clock (from its time_boot_ms and the estimated
        clock offset); None before the first TIMESYNC answer or the first position. time_boot_ms
        wraps after 49.7 days, TIMESYNC's clock does not: the stamp is unwrapped against it."""
        offset = self.clock.offset_s
        if offset is None or self.last_position_s == -math.inf:
            return None
        stamp_s = self.position_time_boot_ms * 1e-3 + STAMP_HALF_MS_S
        stamp_s += BOOT_MS_WRAP_S * round((now + offset - stamp_s) / BOOT_MS_WRAP_S)
        return stamp_s - offset

    def link_stats(self):
        """The endpoint's record of this vehicle (packets, loss from sequence gaps)."""
        if self.runner is None:
            return None
        return self.runner.endpoint.peers.get((self.system_id, self.component_id))


class Fleet:
    """Tracks every vehicle heard on any of the ground station's links."""

    def __init__(self, clock, geo_origin: GeoOrigin = GeoOrigin(),
                 spawn_offsets_ned_m: dict[int, np.ndarray] | None = None) -> None:
        self.clock = clock
        self.geo_origin = geo_origin
        self.spawn_offsets = {k: np.asarray(v, float) for k, v in (spawn_offsets_ned_m or {}).items()}
        self.vehicles: dict[int, VehicleTrack] = {}
        self.on_new_vehicle: Callable[[VehicleTrack], None] | None = None
        self.on_param_value: Callable[[VehicleTrack, Any], None] | None = None  # a vehicle's PARAM_VALUE
        self.duplicate_sysid_warnings: list[str] = []
        self.duplicate_sysids: dict[int, list[str]] = {}  # sysid -> every address that claimed it
        self.components: dict[int, dict[int, ComponentTrack]] = {}  # sysid -> compid -> a non-autopilot component
        self.components_not_kept = 0  # heard beyond MAX_COMPONENTS
        self._component_count = 0
        self._timesync_sent: dict[int, float] = {}  # ts1 (ns) of our recent TIMESYNC requests -> our send time
        self._handlers = {
            "HEARTBEAT": self._heartbeat,
            "LOCAL_POSITION_NED": self._local_position,
            "ATTITUDE": self._attitude,
            "EXTENDED_SYS_STATE": self._extended_sys_state,
            "GLOBAL_POSITION_INT": self._global_position,
            "HOME_POSITION": self._home_position,
            "GPS_GLOBAL_ORIGIN": self._gps_origin,
            "STATUSTEXT": self._statustext,
            "TIMESYNC": self._timesync,
            "PARAM_VALUE": self._param_value,
        }
        # Per message class: (handler or None, is a HEARTBEAT), so that the receive path makes no
        # get_type() calls; objects of other classes go by get_type() (see _dispatch_of).
        self._dispatch = {cls: (self._handlers.get(cls.msgname), cls.msgname == "HEARTBEAT")
                          for cls in mavlink.mavlink_map.values()}

    def runner_handler(self, runner) -> Callable[[list, Any], None]:
        """The on_messages callback for one link."""
        def handle(msgs, source) -> None:
            self.handle(msgs, source, runner)
        return handle

    def handle(self, msgs, source, runner) -> None:
        now = self.clock.time()
        vehicles, dispatch = self.vehicles, self._dispatch
        for m in msgs:
            if accepted_unsigned(m):
                continue  # allowed unsigned (RADIO_STATUS): unauthenticated, so no vehicle state from it
            entry = dispatch.get(m.__class__)
            handler, heartbeat = entry if entry is not None else self._dispatch_of(m)
            header = m._header
            sysid, compid = header.srcSystem, header.srcComponent
            track = vehicles.get(sysid)
            if heartbeat:
                if not is_autopilot(m.type, m.autopilot):
                    self._component(sysid, compid, m, source, now)  # a camera, a gimbal, another GCS...
                    continue
                if track is None:
                    track = self._discover(sysid, m, runner, source, now)  # a vehicle is its autopilot
                elif compid != track.component_id:
                    self._component(sysid, compid, m, source, now)  # a second autopilot on one sysid
                    continue
            elif track is None or compid != track.component_id:
                continue  # not from a vehicle's autopilot: its telemetry is not the vehicle's
            if source is not None and source != track.address:
                if now - track.last_heard_s < REBIND_AFTER_S:
                    self._report_duplicate(track, source)
                    track.rejected["duplicate_sysid"] += 1
                    continue
                track.address = source  # its old address went silent: it moved (reconnected)
                track.runner = runner if runner is not None else track.runner
            track.last_heard_s = now
            if handler is not None:
                handler(track, m, now)

    def _dispatch_of(self, m) -> tuple[Callable | None, bool]:
        """(handler, is a HEARTBEAT) of a message that is not of a pymavlink dialect class."""
        msg_type = m.get_type()
        return self._handlers.get(msg_type), msg_type == "HEARTBEAT"

    def _discover(self, sysid, hb, runner, source, now) -> VehicleTrack:
        track = VehicleTrack(sysid, hb.get_srcComponent(), runner, source, profile_of(hb.autopilot), first_heard_s=now,
                             components=self.components.setdefault(sysid, {}))
        if sysid in self.spawn_offsets:
            track.offset_ned_m = self.spawn_offsets[sysid].copy()
            track.offset_source = "spawn"
        self.vehicles[sysid] = track
        if self.on_new_vehicle is not None:
            self.on_new_vehicle(track)
        return track

    def _component(self, sysid: int, compid: int, hb, source, now: float) -> None:
        """Keep a non-autopilot component's record (what it is, where from, when last heard)."""
        known = self.components.get(sysid)
        component = known.get(compid) if known is not None else None
        if component is None:
            if self._component_count >= MAX_COMPONENTS:
                self.components_not_kept += 1
                return
            self._component_count += 1
            component = ComponentTrack(sysid, compid, hb.type, hb.autopilot, source, now, now)
            self.components.setdefault(sysid, {})[compid] = component
            return
        component.mav_type, component.autopilot, component.address = hb.type, hb.autopilot, source
        component.last_heard_s = now
        component.heartbeats += 1

    def other_components(self) -> list[ComponentTrack]:
        """Components of systems that are not vehicles of the fleet (other ground stations, say)."""
        return [c for sysid, comps in sorted(self.components.items()) if sysid not in self.vehicles
                for _, c in sorted(comps.items())]

    def _report_duplicate(self, track, source) -> None:
        addresses = self.duplicate_sysids.setdefault(track.system_id, [_fmt_address(track.address)])
        if _fmt_address(source) not in addresses:
            addresses.append(_fmt_address(source))
            self.duplicate_sysid_warnings.append(
                f"sysid {track.system_id} claimed from {_fmt_address(source)} while {_fmt_address(track.address)} "
                f"is using it (two vehicles with one id?)")

    # ------------------------------------------------------------------ message handlers
    def _heartbeat(self, t: VehicleTrack, m, now) -> None:
        profile, custom_mode = profile_of(m.autopilot), m.custom_mode
        # The mode name only changes with (profile, custom_mode): most heartbeats skip the names.
        changed = not t.mode_history or profile != t.profile or custom_mode != t.custom_mode
        old_mode = t.mode if changed and t.mode_history else None
        t.profile = profile
        t.mav_type, t.base_mode, t.custom_mode, t.system_status = m.type, m.base_mode, custom_mode, m.system_status
        t.last_heartbeat_s = now
        if changed and t.mode != old_mode:
            t.mode_history.append((now, t.mode))

    def _local_position(self, t: VehicleTrack, m, now) -> None:
        x, y, z, vx, vy, vz = m.x, m.y, m.z, m.vx, m.vy, m.vz
        if not (_plausible3(MAX_LOCAL_M, x, y, z) and _plausible3(MAX_SPEED_M_S, vx, vy, vz)):
            t.rejected["LOCAL_POSITION_NED"] += 1
            return
        # A reordering link can deliver an older position after a newer one: keep the newest
        # (a jump back of more than 10 s is a reboot, not reordering).
        time_boot_ms = m.time_boot_ms
        step_ms = time_boot_ms - t.position_time_boot_ms
        if -10_000 < step_ms < 0:
            t.out_of_order += 1
            return
        if step_ms <= -10_000 and not _wrapped(t.position_time_boot_ms, time_boot_ms):
            t.clock.reset()  # it rebooted: its clock starts again, the old offset is wrong
        if 0 < step_ms < t.position_step_ms:
            t.position_step_ms = step_ms
        t.position_time_boot_ms = time_boot_ms
        t.clock.add_stamp(time_boot_ms * 1e-3 + STAMP_HALF_MS_S, now)
        t.position_local_ned_m = (x, y, z)
        t.velocity_ned_m_s = (vx, vy, vz)
        t.last_position_s = now

    def _attitude(self, t: VehicleTrack, m, now) -> None:
        roll, pitch, yaw = m.roll, m.pitch, m.yaw
        if not _plausible3(100.0, roll, pitch, yaw):
            t.rejected["ATTITUDE"] += 1
            return
        t.attitude_rpy_rad = (roll, pitch, yaw)
        t.last_attitude_s = now

    def _extended_sys_state(self, t: VehicleTrack, m, now) -> None:
        t.landed_state = m.landed_state
        t.last_landed_state_s = now

    def _global_position(self, t: VehicleTrack, m, now) -> None:
        if not _on_earth(m.lat, m.lon):
            t.rejected["GLOBAL_POSITION_INT"] += 1
            return
        t.global_geo = (m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)

    def _home_position(self, t: VehicleTrack, m, now) -> None:
        if not (_on_earth(m.latitude, m.longitude) and _plausible(MAX_LOCAL_M, m.x, m.y, m.z)):
            t.rejected["HOME_POSITION"] += 1
            return
        t.home_geo = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        # HOME_POSITION also gives home's local coordinates: origin = home - local(home).
        if t.offset_source not in ("spawn", "gps_origin"):
            n, e, d = self.geo_origin.to_ned(*t.home_geo)
            t.offset_ned_m = np.array([n - m.x, e - m.y, d - m.z])
            t.offset_source = "home"

    def _gps_origin(self, t: VehicleTrack, m, now) -> None:
        if not _on_earth(m.latitude, m.longitude):
            t.rejected["GPS_GLOBAL_ORIGIN"] += 1
            return
        t.origin_geo = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
        if t.offset_source != "spawn":
            t.offset_ned_m = np.array(self.geo_origin.to_ned(*t.origin_geo))
            t.offset_source = "gps_origin"

    def _statustext(self, t: VehicleTrack, m, now) -> None:
        """A text longer than one STATUSTEXT comes in chunks with one id (chunk_seq 0, 1, ...; the
        last one shorter than 50 characters): kept whole once its last chunk arrives."""
        text, chunk_id = m.text, m.id
        if chunk_id:
            parts = t.statustext_chunks.get(chunk_id)
            if parts is None:
                if len(t.statustext_chunks) >= MAX_CHUNKED_TEXTS:  # the last chunk of the oldest was lost
                    t.statustext_chunks.pop(next(iter(t.statustext_chunks)))
                parts = t.statustext_chunks[chunk_id] = {}
            parts[m.chunk_seq] = text
            if len(text) >= STATUSTEXT_CHUNK_CHARS:
                return  # more to come
            del t.statustext_chunks[chunk_id]
            text = "".join(parts.get(k, "…") for k in range(max(parts) + 1))  # a lost chunk shows as …
        t.statustexts.append((now, m.severity, text))
        t.statustexts_received += 1

    def _param_value(self, t: VehicleTrack, m, now) -> None:
        if self.on_param_value is not None:
            self.on_param_value(t, m)

    def timesync_sent(self, ts1_ns: int, now: float) -> None:
        """We sent a TIMESYNC request stamped ts1_ns at `now`: its answers feed the clock estimates."""
        sent = self._timesync_sent
        sent[ts1_ns] = now
        if len(sent) > TIMESYNC_REQUESTS_KEPT:
            del sent[next(iter(sent))]

    def _timesync(self, t: VehicleTrack, m, now) -> None:
        if m.tc1 == 0:
            return  # a request (ArduPilot asks too): its answer would only serve the vehicle
        sent_s = self._timesync_sent.get(m.ts1)
        if sent_s is None:  # an answer to another station's (or vehicle's) request, or a stray
            t.clock.not_ours += 1
            return
        t.rtt_s = now - sent_s
        t.clock.add_exchange(sent_s, m.tc1 * 1e-9, now)

    # ------------------------------------------------------------------ views for the formation law
    def tracks(self, sysids) -> list[VehicleTrack | None]:
        return [self.vehicles.get(s) for s in sysids]

    def snapshot(self, sysids, now: float):
        """Common-frame planar positions, velocities, altitudes and data ages for `sysids`.

        Vehicles never heard, or without a position or frame offset, get NaN and infinite age."""
        # Rows as Python floats, one array per output at the end (float additions as numpy's).
        nan, inf, isfinite, vehicles = math.nan, math.inf, math.isfinite, self.vehicles
        p_rows, v_rows, z_list, age_list = [], [], [], []
        for sysid in sysids:
            t = vehicles.get(sysid)
            offset = t.offset_ned_m if t is not None else None
            if offset is not None:
                x, y, zz = t.position_local_ned_m
                if isfinite(x) and isfinite(y) and isfinite(zz):
                    ox, oy, oz = offset.tolist()
                    vx, vy, _ = t.velocity_ned_m_s
                    p_rows.append((x + ox, y + oy))
                    v_rows.append((vx, vy))
                    z_list.append(zz + oz)
                    age_list.append(now - t.last_position_s)
                    continue
            p_rows.append((nan, nan))
            v_rows.append((0.0, 0.0))
            z_list.append(nan)
            age_list.append(inf)
        n = len(p_rows)
        return (np.array(p_rows, float).reshape(n, 2), np.array(v_rows, float).reshape(n, 2),
                np.array(z_list, float), np.array(age_list, float))

    def timing(self, sysids, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Per vehicle of `sysids`: the age of its newest position (now minus the instant it was
        taken, from its time_boot_ms stamp and its clock's estimated offset) and the time from that
        instant to when a setpoint sent now acts on it (age + uplink, protocol/timesync.py: free of
        the link's asymmetry). Before its clock is known: the receive age and NaN; no position: inf
        and inf."""
        inf, vehicles = math.inf, self.vehicles
        ages, horizons = [], []
        for sysid in sysids:
            t = vehicles.get(sysid)
            if t is None or t.last_position_s == -inf:
                ages.append(inf)
                horizons.append(inf)
                continue
            taken_s = t.position_taken_s(now)
            if taken_s is None:
                ages.append(now - t.last_position_s)
                horizons.append(math.nan)  # no uplink known: not a latency of 0
                continue
            ages.append(max(0.0, now - taken_s))
            horizons.append(max(0.0, t.clock.horizon_s(taken_s + t.clock.offset_s, now)))
        return np.array(ages, float), np.array(horizons, float)


def _wrapped(old_ms: int, new_ms: int) -> bool:
    """A jump back of time_boot_ms that is its uint32 wrapping round (49.7 days up), not a reboot."""
    return old_ms > 0xFFFFFFFF - 60_000 and new_ms < 60_000


def _plausible(limit: float, *values: float) -> bool:
    return all(abs(v) <= limit for v in values)  # False for NaN and inf too


def _plausible3(limit: float, a: float, b: float, c: float) -> bool:
    """`_plausible` of three values, without the generator (the per-message checks)."""
    return abs(a) <= limit and abs(b) <= limit and abs(c) <= limit


def _three_floats(value) -> tuple[float, float, float]:
    x, y, z = np.asarray(value, float).reshape(3).tolist()
    return x, y, z


_AUTOPILOT_OF_PROFILE = {PX4: mavlink.MAV_AUTOPILOT_PX4, ARDUPILOT: mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}
_MODE_NAMES: dict[tuple[str, int], str] = {}  # (profile, custom_mode) -> name, bounded below


def _mode_name(profile: str, custom_mode: int) -> str:
    name = _MODE_NAMES.get((profile, custom_mode))
    if name is None:
        name = modes.mode_name(_AUTOPILOT_OF_PROFILE.get(profile, 0), custom_mode)
        if len(_MODE_NAMES) < 4096:  # custom_mode is whatever a sender put there: do not grow without end
            _MODE_NAMES[(profile, custom_mode)] = name
    return name


def _on_earth(lat_e7: int, lon_e7: int) -> bool:
    return abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000


def _fmt_address(address) -> str:
    if isinstance(address, tuple) and len(address) == 2:
        return f"{address[0]}:{address[1]}"
    return str(address)
