"""The onboard formation companion: the formation law on board one vehicle (distributed mode).

A MAVLink component of vehicle `sysid`'s system, compid 191 (MAV_COMP_ID_ONBOARD_COMPUTER), as a
companion computer would be. Two links, one endpoint each:

  autopilot link  its own autopilot's telemetry in (gcs.fleet.Fleet tracks it, as the ground station
                  would), SET_POSITION_TARGET_LOCAL_NED out, in the autopilot's local frame;
  mesh link       the inter-vehicle radio (protocol/mesh.py decides who hears what): every vehicle's
                  position as GLOBAL_POSITION_INT in, ours out at the mesh rate; the ground station's
                  upload (TUNNEL, gcs/formation_upload.py) and commands in; our status out.

Each cycle (the scenario's setpoint rate) it runs gcs.formation.formation_step, the ground
station's law unchanged, on the fleet as it knows it (itself from its autopilot, the others as last
heard on the mesh, their data ages since arrival) and sends its own row's target. A neighbour
counts only while its companion says it flies the formation (HEARTBEAT system_status ACTIVE).

What it tells the mesh (the ground station overhears all of it):
  HEARTBEAT 1 Hz            MAV_TYPE_ONBOARD_CONTROLLER; custom_mode = the crc32 of the formation
                            it holds (0: none); system_status ACTIVE while it flies the formation
                            (started, its autopilot armed in OFFBOARD/GUIDED), else STANDBY
  GLOBAL_POSITION_INT       its vehicle's position and velocity, at the mesh rate
  POSITION_TARGET_GLOBAL_INT  the target it last sent its autopilot, at TARGET_REPORT_HZ
  NAMED_VALUE_FLOAT 1 Hz    FORM_T: seconds since the formation started
  TUNNEL 1 Hz, to the ground station only (gcs/mesh_report.py): per neighbour heard in the last
                            NEIGHBOUR_FORGET_S, the share of its position broadcasts that arrived
                            over the last LINK_WINDOW_S and the seconds since the last one

Commands (COMMAND_INT/COMMAND_LONG to compid 191, answered with COMMAND_ACK):
  MAV_CMD_MISSION_START (COMMAND_INT, x = UNIX seconds, y = microseconds of the formation's t = 0)
  MAV_CMD_DO_PAUSE_CONTINUE param1 = 0: stop streaming (the ground station lands the vehicle)
A formation nobody stops (its ground station gone) is flown on for SUPERVISOR_GRACE_S past its
duration; then the companion lands its vehicle itself.

Time: `scheduler` for everything; `epoch_unix_s` maps it to UNIX time (the formation's t = 0 is a
UNIX instant, so every companion's r(t) is the same function of time).
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig

from . import formation as law
from . import formation_upload, mesh_report
from .fleet import Fleet
from .scenario import Scenario, ScenarioError, from_dict

COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
STATUS_PERIOD_S = 1.0
LINK_WINDOW_S = 5.0  # the link report's quality is over this window
NEIGHBOUR_FORGET_S = 10.0  # a neighbour silent this long leaves the status report
SUPERVISOR_GRACE_S = 60.0
TARGET_REPORT_HZ = 2.0  # POSITION_TARGET_GLOBAL_INT: for the ground station's record, not the law
EXTERNAL_MODES = ("OFFBOARD", "GUIDED")
MASK_POSITION_VELOCITY = 0x0DC0
MASK_POSITION = 0x0DF8
_ID_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_NO_FORMATION_MESSAGE = "no formation uploaded"


def endpoint_config(sysid: int, **options) -> EndpointConfig:
    """A companion endpoint's config (its HEARTBEAT is the companion's own provider)."""
    return EndpointConfig(sysid, COMPID, heartbeat_interval_s=None, mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                          **options)


@dataclass
class Neighbour:
    """Another vehicle as heard on the mesh, in the common frame."""

    sysid: int
    p_ne_m: tuple[float, float] = (math.nan, math.nan)
    v_ne_m_s: tuple[float, float] = (0.0, 0.0)
    heard_s: float = -math.inf  # when its last position arrived
    flying: bool = False  # its companion's last HEARTBEAT said ACTIVE
    positions_heard: int = 0  # its GLOBAL_POSITION_INT broadcasts that reached us


class FormationCompanion:
    def __init__(self, sysid: int, scheduler, epoch_unix_s: float, *, codec: str = "fast") -> None:
        self.sysid = sysid
        self.scheduler = scheduler
        self.epoch_unix_s = epoch_unix_s
        now = scheduler.time()
        self.autopilot_endpoint = Endpoint(endpoint_config(sysid, codec=codec), now)
        self.mesh_endpoint = Endpoint(endpoint_config(sysid, codec=codec), now)
        self.autopilot_endpoint.streams.register(_ID_HEARTBEAT, self._heartbeat, STATUS_PERIOD_S, now)
        self.mesh_endpoint.streams.register(_ID_HEARTBEAT, self._mesh_heartbeat, STATUS_PERIOD_S, now)
        self._mesh_said_active = False  # what our last HEARTBEAT on the mesh said
        self.autopilot = None  # runners, bound by the driver (bind)
        self.mesh = None
        self.scenario: Scenario | None = None
        self.reference = self.biases = self.law = None
        self.crc = 0
        self.upload = formation_upload.Reassembler()
        self.fleet: Fleet | None = None
        self.neighbours: dict[int, Neighbour] = {}
        self.start_unix_s: float | None = None
        self.stopped = False
        self.landed_itself = False
        self.target_ne_m: tuple[float, float] | None = None  # what we last sent (common frame)
        self.target_v_ne_m_s = (0.0, 0.0)
        self.cycles = 0
        self.setpoints_sent = 0
        self.events: list[tuple[float, str]] = []
        self.rejected: dict[str, int] = {}
        self._timers: list = []
        self._index = None  # our row in the scenario's vehicles
        self._broadcasts = 0
        self._quality_samples: deque = deque()  # (time, {sysid: positions heard}) over the link window
        self._target_every = 1
        # The neighbours as the law's input rows (scenario order), kept up to date as the mesh is heard
        # so that a cycle turns them into arrays at once instead of visiting every neighbour.
        self._row_of: dict[int, int] = {}
        self._rows_p = np.zeros((0, 2))  # (n, 2) common frame, NaN never heard
        self._rows_v = np.zeros((0, 2))
        self._rows_heard_s = np.zeros(0)  # -inf: never heard
        self._rows_flying = np.zeros(0, bool)
        self._was_neighbour = np.zeros(0, bool)  # N_i of our last cycle, by row (the hysteresis' memory)

    # ------------------------------------------------------------------ wiring
    def bind(self, autopilot_runner, mesh_runner) -> None:
        """The driver's runners for our two endpoints (their on_messages come here)."""
        self.autopilot, self.mesh = autopilot_runner, mesh_runner
        autopilot_runner.on_messages = self.on_autopilot
        mesh_runner.on_messages = self.on_mesh

    def close(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self._timers = []

    def _note(self, text: str) -> None:
        self.events.append((round(self.scheduler.time(), 3), text))

    @property
    def running(self) -> bool:
        return self.start_unix_s is not None and not self.stopped

    def formation_time_s(self, now: float) -> float | None:
        return None if self.start_unix_s is None else now + self.epoch_unix_s - self.start_unix_s

    def own_track(self):
        return self.fleet.vehicles.get(self.sysid) if self.fleet is not None else None

    def flying(self) -> bool:
        """Started, and our autopilot armed in its offboard mode: we fly the formation."""
        track = self.own_track()
        return self.running and track is not None and track.armed and track.mode in EXTERNAL_MODES

    # ------------------------------------------------------------------ receiving
    def on_autopilot(self, msgs, source) -> None:
        if self.fleet is not None:
            self.fleet.handle(msgs, source, self.autopilot)

    def on_mesh(self, msgs, source) -> None:
        now = self.scheduler.time()
        for m in msgs:
            header = m._header
            name = m.get_type()
            if name == "GLOBAL_POSITION_INT":
                self._heard_position(header.srcSystem, m, now)
            elif name == "HEARTBEAT":
                if m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER and header.srcSystem != self.sysid:
                    flying = self._neighbour(header.srcSystem).flying = m.system_status == mavlink.MAV_STATE_ACTIVE
                    k = self._row_of.get(header.srcSystem)
                    if k is not None:
                        self._rows_flying[k] = flying
            elif name == "TUNNEL":
                self._upload_chunk(m, header.srcSystem)
            elif name == "COMMAND_INT":
                self._command(m, header, m.x, m.y)
            elif name == "COMMAND_LONG":
                self._command(m, header, None, None)

    def _neighbour(self, sysid: int) -> Neighbour:
        nb = self.neighbours.get(sysid)
        if nb is None:
            nb = self.neighbours[sysid] = Neighbour(sysid)
        return nb

    def _heard_position(self, sysid: int, m, now: float) -> None:
        if self.scenario is None or sysid == self.sysid:
            return
        north, east, _ = self.scenario.geo_origin.to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
        nb = self._neighbour(sysid)
        nb.p_ne_m = (north, east)
        nb.v_ne_m_s = (m.vx * 0.01, m.vy * 0.01)
        nb.heard_s = now
        nb.positions_heard += 1
        k = self._row_of.get(sysid)
        if k is not None:
            self._rows_p[k] = nb.p_ne_m
            self._rows_v[k] = nb.v_ne_m_s
            self._rows_heard_s[k] = now

    def _upload_chunk(self, m, src_sysid: int) -> None:
        done = self.upload.feed(m)
        if done is None:
            return
        crc, formation = done
        if crc == self.crc:
            return  # the same formation again (the ground station resends until it sees our crc)
        if self.running:
            self.rejected["upload_while_flying"] = self.rejected.get("upload_while_flying", 0) + 1
            return  # a formation in flight is not replaced under the vehicles
        try:
            scenario = from_dict(formation)
        except ScenarioError as exc:
            self.rejected["invalid_formation"] = self.rejected.get("invalid_formation", 0) + 1
            self._note(f"formation refused: {exc}")
            return
        if self.sysid not in scenario.sysids:
            self.rejected["not_in_formation"] = self.rejected.get("not_in_formation", 0) + 1
            self._note(f"formation refused: sysid {self.sysid} is not one of its vehicles")
            return
        self._load(crc, scenario)

    def _load(self, crc: int, scenario: Scenario) -> None:
        self.scenario, self.crc = scenario, crc
        self._index = scenario.sysids.index(self.sysid)
        self._row_of = {sysid: k for k, sysid in enumerate(scenario.sysids) if sysid != self.sysid}
        nbs = [self.neighbours.get(sysid) or Neighbour(sysid) for sysid in scenario.sysids]
        self._rows_p = np.array([nb.p_ne_m for nb in nbs], float).reshape(-1, 2)
        self._rows_v = np.array([nb.v_ne_m_s for nb in nbs], float).reshape(-1, 2)
        self._rows_heard_s = np.array([nb.heard_s for nb in nbs], float)
        self._rows_flying = np.array([nb.flying for nb in nbs], bool)
        self._was_neighbour = np.zeros(scenario.n, bool)
        self.reference, self.biases = scenario.reference(), scenario.bias_schedule()
        self.law = onboard_law(scenario)
        self.fleet = Fleet(self.scheduler, scenario.geo_origin)
        self._sysids, self._leaders = np.array(scenario.sysids), scenario.leaders
        self._target_every = max(1, round(scenario.mesh.rate_hz / TARGET_REPORT_HZ))
        self._note(f"formation {crc:08x} loaded ({scenario.name}, {scenario.n} vehicles)")
        self._ask_autopilot()

    def _ask_autopilot(self) -> None:
        """What we fly on: our position at the scenario's rate, and the local frame's origin."""
        s, ap = self.scenario, self.autopilot
        ap.send_heartbeat(self.sysid)
        ap.command_long(self.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        [mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / s.rates.position_hz])
        ap.command_long(self.sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, [mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN])

    # ------------------------------------------------------------------ commands
    def _command(self, m, header, x, y) -> None:
        if m.target_system != self.sysid or m.target_component not in (0, COMPID):
            return
        if m.command == mavlink.MAV_CMD_MISSION_START and x is not None:
            result = self._start(x + y * 1e-6)
        elif m.command == mavlink.MAV_CMD_DO_PAUSE_CONTINUE and m.param1 == 0:
            result = self._stop("stopped by the ground station")
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.mesh.send(mavlink.MAVLink_command_ack_message(m.command, result, 0, 0, header.srcSystem,
                                                           header.srcComponent), header.srcSystem)

    def _start(self, start_unix_s: float) -> int:
        if self.scenario is None:
            return mavlink.MAV_RESULT_DENIED
        track = self.own_track()
        if track is None or track.offset_ned_m is None or not math.isfinite(track.position_local_ned_m[0]):
            self._ask_autopilot()
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # not yet placed in the common frame
        if self.running and start_unix_s == self.start_unix_s:
            return mavlink.MAV_RESULT_ACCEPTED  # a retry of the command we already follow
        self.start_unix_s, self.stopped, self.landed_itself = start_unix_s, False, False
        self._was_neighbour[:] = False
        self.target_ne_m = None
        self._note(f"formation started (t = 0 at UNIX {start_unix_s:.3f})")
        self._start_timers()
        return mavlink.MAV_RESULT_ACCEPTED

    def _stop(self, why: str) -> int:
        if self.running:
            self.stopped = True
            self._note(why)
            self.close()
        return mavlink.MAV_RESULT_ACCEPTED

    def _start_timers(self) -> None:
        self.close()
        # Independent computers never share a phase: each companion's slots are offset by its own
        # fraction of a period (the golden ratio's spread of sysids), so that companions hosted in one
        # process (a simulator's) do not all wake in the same instant and delay the vehicles' tick.
        start = self.scheduler.time()
        self._quality_samples = deque([(start, {sysid: nb.positions_heard for sysid, nb in self.neighbours.items()})])
        phase = (self.sysid * 0.6180339887498949) % 1.0
        s = self.scenario
        for period_s, job in ((1.0 / s.rates.setpoint_hz, self._cycle), (1.0 / s.mesh.rate_hz, self._broadcast),
                              (STATUS_PERIOD_S, self._status)):
            self._every(period_s, job, start + phase * period_s)

    def _every(self, period_s: float, job, start_s: float) -> None:
        slot = [0]

        def tick() -> None:
            if not self.running:
                return
            slot[0] += 1
            job(self.scheduler.time())
            if self.running:
                self._timers[k] = self.scheduler.call_at(start_s + (slot[0] + 1) * period_s, tick)

        k = len(self._timers)
        self._timers.append(self.scheduler.call_at(start_s + period_s, tick))

    # ------------------------------------------------------------------ the law
    def inputs(self, now: float):
        """The fleet as we know it now: positions, velocities (common frame), ages, valid. A neighbour
        never heard has no position (NaN), no velocity, an infinite age and is not valid; one heard
        is valid while its companion says it flies the formation."""
        p = self._rows_p.copy()
        v = self._rows_v.copy()
        heard_s = self._rows_heard_s
        ages = now - heard_s  # never heard: -inf, an infinite age
        valid = self._rows_flying & (heard_s > -math.inf)
        track = self.own_track()
        k = self._index
        if track is not None and track.offset_ned_m is not None:
            own = track.p_common_ned_m
            p[k] = own[:2]
            v[k] = track.v_ned_m_s[:2]
            ages[k] = now - track.last_position_s
            valid[k] = True
        return p, v, ages, valid

    def _cycle(self, now: float) -> None:
        s = self.scenario
        t = self.formation_time_s(now)
        if t > s.duration_s + SUPERVISOR_GRACE_S:
            self._land_myself()
            return
        self.cycles += 1
        p, v, ages, valid = self.inputs(now)
        k = self._index
        track = self.own_track()
        if track is None or not np.isfinite(p[k]).all():
            return  # we do not know where we are: the autopilot's own failsafe decides
        r, r_dot = self.reference.at(t)
        d, d_dot = self.biases.at(t)
        # The law on the rows it can use (ourselves and the neighbours flying it with fresh data):
        # our own row's eq. 3-4 depends on no other, and a fleet of 100 costs a companion then what
        # its 8 neighbours cost, not what 100 vehicles do (the others' rows are never sent anywhere).
        rows = np.flatnonzero(valid & (ages <= self.law.stale_after_s))
        if k not in rows:
            rows = np.sort(np.append(rows, k))
        me = int(np.searchsorted(rows, k))
        was = np.flatnonzero(self._was_neighbour[rows])
        previous = law.Adjacency.from_undirected(len(rows), np.full(len(was), me), was) if len(was) else None
        cycle = law.formation_step(p[rows], v[rows], d[rows], self._leaders[rows], r, r_dot, self.law,
                                   previous_adjacency=previous, ages_s=ages[rows], bias_rates_ne_m_s=d_dot[rows],
                                   valid=valid[rows], with_metrics=False)
        adjacency = cycle.adjacency
        self._was_neighbour[:] = False
        self._was_neighbour[rows[adjacency.src[adjacency.dst == me]]] = True
        targets = cycle.targets
        if targets.has_target[me]:
            self.target_ne_m = (float(targets.p_target_ne_m[me, 0]), float(targets.p_target_ne_m[me, 1]))
            self.target_v_ne_m_s = (float(targets.v_target_ne_m_s[me, 0]), float(targets.v_target_ne_m_s[me, 1]))
        else:  # a follower without neighbours holds where its last target was (or where it is)
            if self.target_ne_m is None:
                self.target_ne_m = (float(p[k, 0]), float(p[k, 1]))
            self.target_v_ne_m_s = (0.0, 0.0)
        self._send_setpoint(track, now)

    def _send_setpoint(self, track, now: float) -> None:
        s = self.scenario
        ox, oy, oz = track.offset_ned_m.tolist()
        feedforward = self.law.feedforward != "none"
        vx, vy = self.target_v_ne_m_s if feedforward else (0.0, 0.0)
        self.autopilot.send(mavlink.MAVLink_set_position_target_local_ned_message(
            int(now * 1000) & 0xFFFFFFFF, self.sysid, track.component_id, mavlink.MAV_FRAME_LOCAL_NED,
            MASK_POSITION_VELOCITY if feedforward else MASK_POSITION, self.target_ne_m[0] - ox,
            self.target_ne_m[1] - oy, -s.altitude_m - oz, vx, vy, 0.0, 0.0, 0.0, 0.0, s.mission.yaw_rad, 0.0),
            self.sysid)
        self.setpoints_sent += 1

    def _land_myself(self) -> None:
        """The formation's time is long over and nobody stopped it: land, as a companion must."""
        track = self.own_track()
        self._stop(f"no ground station {SUPERVISOR_GRACE_S:g} s after the formation's end: landing")
        self.landed_itself = True
        if track is not None:
            self.autopilot.command_long(self.sysid, track.component_id, mavlink.MAV_CMD_NAV_LAND, [])

    # ------------------------------------------------------------------ telling the mesh
    def _time_boot_ms(self, now: float) -> int:
        return int(now * 1000) & 0xFFFFFFFF

    def _broadcast(self, now: float) -> None:
        if self.flying() != self._mesh_said_active:
            # A change of state goes out at once, not at the next 1 Hz HEARTBEAT: the neighbours
            # count us only once we say ACTIVE, and at the formation's start a leader may leave
            # their range within that second.
            self.mesh.send_heartbeat()
        track = self.own_track()
        if track is None or track.offset_ned_m is None:
            return
        north, east, down = track.p_common_ned_m.tolist()
        if not (math.isfinite(north) and math.isfinite(east) and math.isfinite(down)):
            return
        geo = self.scenario.geo_origin
        lat, lon, alt = geo.to_geodetic(north, east, down)
        vx, vy, vz = track.v_ned_m_s.tolist()
        ms = self._time_boot_ms(now)
        self.mesh.send(mavlink.MAVLink_global_position_int_message(
            ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000), round(-down * 1000),
            _cm(vx), _cm(vy), _cm(vz), 65535))
        self._broadcasts += 1
        if self.target_ne_m is not None and self._broadcasts % self._target_every == 0:
            t_lat, t_lon, t_alt = geo.to_geodetic(self.target_ne_m[0], self.target_ne_m[1], -self.scenario.altitude_m)
            self.mesh.send(mavlink.MAVLink_position_target_global_int_message(
                ms, mavlink.MAV_FRAME_GLOBAL_INT, MASK_POSITION_VELOCITY, round(t_lat * 1e7), round(t_lon * 1e7),
                t_alt, self.target_v_ne_m_s[0], self.target_v_ne_m_s[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def link_quality(self, now: float) -> dict[int, tuple[float, float]]:
        """Per neighbour heard lately: (the share of its position broadcasts, due at the mesh rate,
        that arrived over the last LINK_WINDOW_S, capped at 1; the age of its last one, s). Counted
        from the broadcasts rather than from sequence gaps: on a broadcast medium a frame sent to one
        node (a report to the ground station) is a gap at every other, and is no loss. Called once
        per report (each call closes one sample of the window)."""
        samples = self._quality_samples
        samples.append((now, {sysid: nb.positions_heard for sysid, nb in self.neighbours.items()}))
        while len(samples) > 2 and now - samples[1][0] >= LINK_WINDOW_S:
            samples.popleft()
        start_s, counts = samples[0]
        due = (now - start_s) * self.scenario.mesh.rate_hz
        out = {}
        for sysid, nb in self.neighbours.items():
            if now - nb.heard_s > NEIGHBOUR_FORGET_S:
                continue
            arrived = nb.positions_heard - counts.get(sysid, 0)
            out[sysid] = (min(1.0, arrived / due) if due > 0 else 0.0, now - nb.heard_s)
        return out

    def _status(self, now: float) -> None:
        self.mesh.send(mavlink.MAVLink_named_value_float_message(self._time_boot_ms(now), b"FORM_T",
                                                                 self.formation_time_s(now)))
        ground = self.scenario.gcs.system_id
        for msg in mesh_report.messages(self.link_quality(now), ground):
            self.mesh.send(msg, ground)

    def _heartbeat(self, now: float):
        status = mavlink.MAV_STATE_ACTIVE if self.flying() else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                 0, self.crc, status, 3)

    def _mesh_heartbeat(self, now: float):
        msg = self._heartbeat(now)
        self._mesh_said_active = msg.system_status == mavlink.MAV_STATE_ACTIVE
        return msg

    def as_dict(self) -> dict:
        """The companion's own account of its flight (summary.json's companions[])."""
        return {"sysid": self.sysid, "formation_crc": f"{self.crc:08x}", "cycles": self.cycles,
                "law": self.law.as_dict() if self.law is not None else None,
                "setpoints_sent": self.setpoints_sent, "neighbours_heard": sorted(self.neighbours),
                "landed_itself": self.landed_itself, "rejected": dict(self.rejected),
                "upload_refused": dict(self.upload.refused), "events": [list(e) for e in self.events]}


def onboard_law(scenario: Scenario) -> law.LawParams:
    """The law's settings on board: the scenario's, neighbours extrapolated over their data's age
    unless the scenario says not to (architecture.extrapolate_neighbours) or predicts instead."""
    params = scenario.law
    if scenario.architecture.extrapolate_neighbours and params.delay_compensation == "none":
        params = dataclasses.replace(params, extrapolate=True)
    return params


def _cm(v_m_s: float) -> int:
    return max(-32767, min(32767, round(v_m_s * 100)))
