"""The mission sequence, per vehicle and for the fleet, as state machines stepped by the ground
station's cycle (the same code on the virtual clock and in real time).

Fleet phases: waiting (for every expected vehicle) -> takeoff -> formation (the scenario's
duration) -> landing -> done; or aborted (someone never showed up or never got airborne: the rest
land). Before anything is armed, every vehicle found must be disarmed and not in the air: one that
is already flying belongs to someone else (another run's vehicles on our ports), and the run is
refused (`refused`, phase aborted) without a command sent.

Per vehicle, as soon as its autopilot's HEARTBEAT is heard: ask for the telemetry we fly on
(SET_MESSAGE_INTERVAL; ArduCopter streams nothing until asked), again every STREAM_RETRY_S until
LOCAL_POSITION_NED arrives. Then, PX4: NAV_TAKEOFF (param7 = home AMSL + altitude) -> arm -> climb
(hold setpoints already streaming, as OFFBOARD needs a recent setpoint) -> OFFBOARD -> ready.
ArduPilot: GUIDED -> arm -> NAV_TAKEOFF (param7 = altitude) -> climb -> ready, with no setpoint
before the climb is done (in GUIDED a position target replaces the takeoff, and while landed one
keeps ArduCopter on the ground). A ready vehicle that leaves its offboard/guided mode (a failsafe)
is asked back while its telemetry is fresh. Landing: NAV_LAND, then wait for disarm.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from protocol import modes
from protocol.codec import mavlink

from .fleet import ARDUPILOT, PX4, VehicleTrack

ALTITUDE_REACHED_M = 0.3
MODE_RETRY_S = 2.0
STREAM_RETRY_S = 2.0  # telemetry requested again this often until LOCAL_POSITION_NED arrives
EXTENDED_SYS_STATE_HZ = 1.0  # landed state: the pre-flight check and landing
LIFTED_OFF_M = 0.3  # this far above its origin a vehicle is off the ground
OBSERVE_GRACE_S = 3.0  # a refused retry: how long to watch for the first attempt's effect
TELEMETRY_CHECK_S = 5.0  # how often a flying vehicle's streams are held to the rates asked (longer than a
                         # command's retries: a second SET_MESSAGE_INTERVAL in flight would supersede the first)
SLOW_STREAM_FACTOR = 1.5  # LOCAL_POSITION_NED this much slower than asked is asked for again
ARM_RETRY_S = 1.0  # arming (or a takeoff) TEMPORARILY_REJECTED is asked again this often
ADOPT_WAIT_S = 5.0  # distributed: how long vehicles found flying may take to show they fly our formation
HEARTBEAT_STALE_S = 2.5  # a mode heard longer ago than this is not known now (PX4's heartbeat timeout)
ARDU_GUIDED = 4

# Vehicle states
ABSENT, CONFIGURING, TAKEOFF_CMD, ARMING, CLIMBING, MODE_CMD, READY, OUT, LANDING, LANDED, FAILED = (
    "absent", "configuring", "takeoff_cmd", "arming", "climbing", "mode_cmd", "ready", "out", "landing", "landed",
    "failed")
# Modes in which a vehicle is landing or going home by its own decision (a failsafe): not overridden.
SELF_LANDING_MODES = {"AUTO.LAND", "AUTO.RTL", "LAND", "RTL", "SMART_RTL"}
STREAMING_STATES = {TAKEOFF_CMD, ARMING, CLIMBING, MODE_CMD, READY}  # PX4: hold setpoints from takeoff on
STREAMING_PHASES = ("takeoff", "formation")  # fleet phases in which setpoints go out


@dataclass
class VehicleMission:
    sysid: int
    state: str = ABSENT
    pending: list = field(default_factory=list)  # PendingCommands of the current step
    hold_local_ned: list | None = None  # where it holds before formation: takeoff x, y at altitude
    last_mode_request_s: float = -math.inf
    last_step_send_s: float = -math.inf  # when the current step's commands were last sent
    retried: bool = False  # the current step was asked again after TEMPORARILY_REJECTED (noted once)
    observe_until_s: float | None = None  # a retry was refused: watching for the first attempt's effect until then
    events: list = field(default_factory=list)  # (t, text)
    rejoins: int = 0  # times it came back into the formation after leaving it
    away_since_s: float | None = None
    step_index: int = 0
    last_stream_request_s: float = -math.inf
    stream_requests: int = 0
    stream_queue: list = field(default_factory=list)  # (msg id, interval us) still to ask for, one at a time
    streams_refused: bool = False  # a SET_MESSAGE_INTERVAL was refused (answered, not accepted)
    stream_repairs: int = 0  # streams asked for again because they were not at the rate asked
    was_external: bool = False  # last seen in OFFBOARD/GUIDED (leaving it uncommanded is a failsafe)
    was_armed: bool = False  # last seen armed (disarming uncommanded is a failsafe too)
    statustexts_seen: int = 0

    def note(self, now: float, text: str) -> None:
        self.events.append((round(now, 3), text))


class Mission:
    def __init__(self, sysids, altitude_m: float, rates, timeouts, autopilot_hint: str = PX4) -> None:
        self.sysids = list(sysids)
        self.altitude_m = altitude_m
        self.rates = rates
        self.timeouts = timeouts
        self.vehicles = {s: VehicleMission(s) for s in self.sysids}
        self.phase = "waiting"
        self.phase_since_s = 0.0
        self.started_s: float | None = None
        self.formation_start_s: float | None = None
        self.abort_reason: str | None = None
        self.refused: str | None = None  # the pre-flight check refused the run (nothing was armed)
        self.formation_completed = False  # the formation phase ran its whole duration
        self.events: list[tuple[float, str]] = []
        # Failsafes the vehicles declared, as the ground station saw them: {sysid, t_s, kind, mode | text}.
        self.failsafes: list[dict] = []
        self._land_requested = False
        # Distributed mode (gcs/supervisor.py): the formation starts only once formation_gate(now)
        # says nothing (None) is missing; adopt_from(now) gives the formation's time when the fleet
        # found in flight is flying our formation on its own (a restarted ground station resumes it).
        self.formation_gate: Callable[[float], str | None] | None = None
        self.adopt_from: Callable[[float], float | None] | None = None
        self.resumed_at_s: float | None = None

    # ------------------------------------------------------------------ fleet phase
    def _enter(self, phase: str, now: float, why: str = "") -> None:
        self.phase, self.phase_since_s = phase, now
        self.events.append((round(now, 3), f"phase {phase}" + (f": {why}" if why else "")))

    def request_land(self, now: float, why: str = "requested") -> None:
        if self.phase in ("waiting",):
            self._enter("done", now, why)
        elif self.phase not in ("landing", "done", "aborted"):
            self._land_requested = True
            self._start_landing(now, why)

    def abort(self, now: float, reason: str) -> None:
        """Give up: land whoever is flying (or stop at once if nobody took off)."""
        self.abort_reason = reason
        if self.phase in ("waiting",):
            self._enter("aborted", now, reason)
        elif not self.finished and self.phase != "landing":
            self._start_landing(now, reason)

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "aborted")

    def step(self, now: float, fleet, runner_of, formation_duration_s: float) -> None:
        if self.started_s is None:
            self.started_s = now
            self.phase_since_s = now
        vehicles = fleet.vehicles
        tracks = {s: vehicles.get(s) for s in self.sysids}
        if self.phase == "waiting":
            problems = [p for t in tracks.values() if (p := _not_ready_to_arm(t)) is not None]
            if problems and self.adopt_from is not None:
                t_formation = self.adopt_from(now) if all(t is not None and _has_position(t) for t in tracks.values()) \
                    else None
                if t_formation is not None:
                    self._adopt(now, t_formation, tracks)
                    return
                if now - self.phase_since_s < ADOPT_WAIT_S:
                    return  # their companions may yet say it is our formation they fly
            if problems:  # as soon as one is found: nothing of ours is armed yet
                self.refused = self.abort_reason = (
                    f"{'; '.join(problems)} before this run armed anything: another run's or an operator's "
                    f"vehicles? Land and disarm them (or stop their simulator) first")
                self._enter("aborted", now, self.abort_reason)
                return
            missing = [s for s, t in tracks.items() if t is None or not _has_position(t)]
            if not missing:
                self._enter("takeoff", now)
            elif now - self.phase_since_s > self.timeouts.wait_timeout_s:
                unheard = [s for s in missing if tracks[s] is None]
                silent = [s for s in missing if tracks[s] is not None]
                parts = []
                if unheard:
                    parts.append(f"vehicles {', '.join(map(str, unheard))} not heard (no autopilot HEARTBEAT)")
                if silent:
                    asked = max(self.vehicles[s].stream_requests for s in silent)
                    parts.append(f"vehicles {', '.join(map(str, silent))} heard but sent no LOCAL_POSITION_NED "
                                 f"(asked {asked} times)")
                self.abort_reason = f"{'; '.join(parts)} within {self.timeouts.wait_timeout_s:g} s"
                self._enter("aborted", now, self.abort_reason)
                return
        for sysid, vm in self.vehicles.items():
            track = tracks[sysid]
            if track is not None:
                self._watch_failsafes(vm, track, now)
                self._step_vehicle(vm, track, now, runner_of(track))
        if self.phase == "takeoff":
            states = [vm.state for vm in self.vehicles.values()]
            gate = self.formation_gate(now) if self.formation_gate is not None else None
            if all(s == READY for s in states) and gate is None:
                self.formation_start_s = now
                self._enter("formation", now)
            elif FAILED in states or now - self.phase_since_s > self.timeouts.takeoff_timeout_s:
                stuck = [f"{vm.sysid} ({vm.state})" for vm in self.vehicles.values() if vm.state != READY]
                self.abort_reason = (f"takeoff did not complete for vehicles {', '.join(stuck)}" if stuck
                                     else f"the formation could not start: {gate}")
                self._start_landing(now, self.abort_reason)
        elif self.phase == "formation" and now - self.formation_start_s >= formation_duration_s:
            self.formation_completed = True
            self._start_landing(now, "formation phase complete")
        elif self.phase == "landing":
            if all(vm.state in (LANDED, FAILED, ABSENT) for vm in self.vehicles.values()):
                self._enter("aborted" if self.abort_reason else "done", now, self.abort_reason or "all landed")
            elif now - self.phase_since_s > self.timeouts.land_timeout_s:
                stuck = [str(vm.sysid) for vm in self.vehicles.values() if vm.state != LANDED]
                self.abort_reason = self.abort_reason or f"vehicles {', '.join(stuck)} did not land in time"
                self._enter("aborted", now, self.abort_reason)

    def _adopt(self, now: float, t_formation_s: float, tracks: dict) -> None:
        """Take over a formation in flight (distributed mode): every vehicle flies it already."""
        for sysid, vm in self.vehicles.items():
            t = tracks[sysid]
            x, y, _ = t.position_local_ned_m
            vm.state, vm.was_external, vm.was_armed = READY, True, True
            vm.hold_local_ned = [float(x), float(y), -self.altitude_m]
            vm.note(now, f"found flying the formation ({t.mode}): supervising")
        self.formation_start_s = now - t_formation_s
        self.resumed_at_s = now
        self._enter("formation", now, f"resumed at t = {t_formation_s:.1f} s of the formation in flight")

    def _start_landing(self, now: float, why: str) -> None:
        self._enter("landing", now, why)
        for vm in self.vehicles.values():
            if vm.state not in (ABSENT, LANDED, FAILED):
                vm.state = LANDING
                vm.pending = []
                vm.note(now, "landing")

    # ------------------------------------------------------------------ failsafes
    def _watch_failsafes(self, vm: VehicleMission, t: VehicleTrack, now: float) -> None:
        """Notice a vehicle's own failsafe: it left OFFBOARD/GUIDED without being told to (we only
        ever command land), or it said so in a STATUSTEXT. Both are reported, once each."""
        if _in_external_mode(t):
            # Ours only once we asked for it: a disarmed PX4 shows OFFBOARD again after a landing
            # (onDisarm), and the next run's NAV_TAKEOFF leaving it is no failsafe.
            vm.was_external = vm.was_external or (t.armed and vm.state in (MODE_CMD, READY))
        elif vm.was_external and vm.state not in (LANDING, LANDED):
            vm.was_external = False
            self._failsafe(vm, now, "mode_change", mode=t.mode, armed=t.armed)
        if t.armed:
            vm.was_armed = True
        elif vm.was_armed:
            vm.was_armed = False
            # We disarm nobody: after our landing a disarm is the landing's end; before it, the
            # vehicle's own doing (PX4 may even show OFFBOARD again once disarmed: onDisarm).
            if vm.state not in (LANDING, LANDED, OUT):
                self._failsafe(vm, now, "disarmed", mode=t.mode)
        if t.statustexts_received == vm.statustexts_seen:
            return  # nothing new (the common case: no copy of the deque)
        new = min(t.statustexts_received - vm.statustexts_seen, len(t.statustexts))
        vm.statustexts_seen = t.statustexts_received
        for _, _, text in list(t.statustexts)[len(t.statustexts) - new:]:
            if "failsafe" in text.lower():
                self._failsafe(vm, now, "statustext", text=text)

    def _failsafe(self, vm: VehicleMission, now: float, kind: str, **what) -> None:
        self.failsafes.append({"sysid": vm.sysid, "t_s": round(now - (self.started_s or 0.0), 3), "kind": kind,
                               **what})
        if kind == "mode_change":
            text = f"failsafe: {what['mode']}{'' if what['armed'] else ', disarmed'} (not commanded)"
        elif kind == "disarmed":
            text = f"failsafe: disarmed ({what['mode']}, not commanded)"
        else:
            text = f"failsafe: says {what['text']!r}"
        vm.note(now, text)
        self.events.append((round(now, 3), f"vehicle {vm.sysid} {text}"))

    # ------------------------------------------------------------------ one vehicle
    def _step_vehicle(self, vm: VehicleMission, t: VehicleTrack, now: float, runner) -> None:
        if runner is None:
            return
        done, failed = True, []  # every pending command answered; the answers that refused
        for pending in vm.pending:
            result = pending.result
            if result is None:
                done = False
            elif not result.accepted:
                failed.append(result)
        if vm.state == ABSENT:
            vm.state = CONFIGURING
            vm.note(now, f"heard ({t.profile}, compid {t.component_id}): requesting telemetry")
            # Our heartbeat first: a listening link knows no address before a vehicle speaks, and PX4
            # refuses to arm (NAV_DLL_ACT > 0) until it has heard its ground station.
            runner.send_heartbeat(t.system_id)
            self._request_streams(vm, t, now, runner)
        elif vm.state == CONFIGURING:
            self._configure(vm, t, now, runner, done, failed)
        elif vm.state in STEP_STATES:
            self._advance(vm, t, now, runner, done, failed)
            self._keep_telemetry(vm, t, now, runner)
        elif vm.state == READY and self.phase == "formation":
            self._keep_in_formation(vm, t, now, runner, done)
            self._keep_telemetry(vm, t, now, runner)
        elif vm.state == OUT and not t.armed and t.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
            vm.state = LANDED
            vm.note(now, "landed on its own: out of the formation")
        elif vm.state == LANDING:
            if not vm.pending and t.armed:
                vm.pending = [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_NAV_LAND, [])]
            elif done and not t.armed and t.landed_state in (mavlink.MAV_LANDED_STATE_ON_GROUND,
                                                             mavlink.MAV_LANDED_STATE_UNDEFINED):
                vm.state = LANDED
                vm.note(now, "landed and disarmed")
            elif done and failed:
                vm.pending = []  # try again next cycle

    def _keep_in_formation(self, vm: VehicleMission, t: VehicleTrack, now: float, runner, done: bool) -> None:
        """A vehicle that a failsafe put in hold is asked back once its telemetry is fresh again; one
        that decided to land or return home, or disarmed, is left to it (that is what its parameters
        promise)."""
        if not t.armed:
            vm.state = OUT
            vm.note(now, f"disarmed on its own ({t.mode}): out of the formation")
            return
        if _in_external_mode(t):
            if vm.away_since_s is not None:
                vm.rejoins += 1
                vm.note(now, f"back in formation after {now - vm.away_since_s:.1f} s")
                vm.away_since_s = None
            return
        if t.mode in SELF_LANDING_MODES:
            vm.state = OUT
            vm.note(now, f"{t.mode} on its own: out of the formation")
            return
        if vm.away_since_s is None:
            vm.away_since_s = now
            vm.note(now, f"left {_external_mode_name(t)} (now {t.mode}): asking back when its link is fresh")
        if t.telemetry_age_s(now) < 1.0 and done and now - vm.last_mode_request_s > MODE_RETRY_S:
            vm.pending = _cmd_mode(self, vm, t, now, runner)

    def _request_streams(self, vm: VehicleMission, t: VehicleTrack, now: float, runner) -> None:
        """The telemetry the mission and the law fly on, at the scenario's rates. One request at a
        time: an ACK names only the command, so a second SET_MESSAGE_INTERVAL in flight to the same
        vehicle would supersede the first (and its retries)."""
        vm.last_stream_request_s = now
        vm.stream_requests += 1
        attitude_us = 1e6 / self.rates.attitude_hz if self.rates.attitude_hz > 0 else -1
        vm.stream_queue = [(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / self.rates.position_hz),
                           (mavlink.MAVLINK_MSG_ID_ATTITUDE, attitude_us),
                           (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6 / EXTENDED_SYS_STATE_HZ)]
        self._next_stream_request(vm, t, runner)

    def _next_stream_request(self, vm: VehicleMission, t: VehicleTrack, runner) -> None:
        msg_id, interval_us = vm.stream_queue.pop(0)
        vm.pending = [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                          [msg_id, interval_us])]

    def _keep_telemetry(self, vm: VehicleMission, t: VehicleTrack, now: float, runner) -> None:
        """Every TELEMETRY_CHECK_S: a stream that is not what was asked for (the request or all its
        ACKs were lost on the way, or the vehicle rebooted) is asked for again, one at a time. PX4
        streams LOCAL_POSITION_NED at 10 Hz unasked, so a lost request would otherwise leave the
        formation law on a fifth of its data for the whole run; ArduCopter streams nothing."""
        if now - vm.last_stream_request_s < TELEMETRY_CHECK_S:
            return
        vm.last_stream_request_s = now
        step_ms, t.position_step_ms = t.position_step_ms, math.inf  # the shortest since the last look
        rates = self.rates
        if math.isfinite(step_ms) and step_ms > SLOW_STREAM_FACTOR * 1e3 / rates.position_hz:
            msg_id, hz, what = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rates.position_hz, f"at {1e3 / step_ms:.0f} Hz"
        elif rates.attitude_hz > 0 and now - t.last_attitude_s > TELEMETRY_CHECK_S:
            msg_id, hz, what = mavlink.MAVLINK_MSG_ID_ATTITUDE, rates.attitude_hz, "not streaming"
        elif now - t.last_landed_state_s > 2 * TELEMETRY_CHECK_S:
            msg_id, hz, what = mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, EXTENDED_SYS_STATE_HZ, "not streaming"
        else:
            return
        name = mavlink.mavlink_map[msg_id].msgname
        vm.stream_repairs += 1
        if vm.stream_repairs <= 3:
            vm.note(now, f"{name} {what}, asked {hz:g} Hz: asking again")
        runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [msg_id, 1e6 / hz])

    def _configure(self, vm: VehicleMission, t: VehicleTrack, now: float, runner, done: bool, failed: list) -> None:
        """Until its telemetry streams and its frame is known; then, in the takeoff phase, take off."""
        if t.offset_ned_m is None and now - vm.last_mode_request_s > MODE_RETRY_S:
            # No known spawn offset: place its local frame from its GPS origin / home.
            vm.last_mode_request_s = now
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_HOME_POSITION):
                runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_REQUEST_MESSAGE, [msg_id])
        if not done:
            return
        if failed:
            if failed[0].outcome != "timed_out":
                vm.streams_refused = True  # unanswered ones are asked again once their stream shows it
            vm.pending = []
        if vm.stream_queue:
            self._next_stream_request(vm, t, runner)
            return
        if vm.streams_refused and t.profile == ARDUPILOT and vm.stream_requests == 1:
            # An ArduPilot that refuses SET_MESSAGE_INTERVAL (older firmware): the legacy stream request.
            for stream, hz in ((mavlink.MAV_DATA_STREAM_POSITION, self.rates.position_hz),
                               (mavlink.MAV_DATA_STREAM_EXTRA1, self.rates.attitude_hz)):
                runner.send(mavlink.MAVLink_request_data_stream_message(t.system_id, t.component_id, stream,
                                                                        int(hz), 1), t.system_id)
            vm.streams_refused = False  # asked once; the retries below go by SET_MESSAGE_INTERVAL again
        if not _has_position(t):
            if now - vm.last_stream_request_s >= STREAM_RETRY_S:
                if vm.stream_requests == 1:
                    vm.note(now, "no LOCAL_POSITION_NED yet: requesting telemetry again")
                self._request_streams(vm, t, now, runner)
            return
        if self.phase != "takeoff" or t.offset_ned_m is None:
            return
        if t.profile != ARDUPILOT and _home_amsl(t) is None:
            return  # PX4's takeoff altitude is AMSL: wait for GLOBAL_POSITION_INT / HOME_POSITION
        x, y, _ = t.position_local_ned_m
        vm.hold_local_ned = [float(x), float(y), -self.altitude_m]
        self._begin_step(vm, t, now, runner, 0)

    def _begin_step(self, vm: VehicleMission, t: VehicleTrack, now: float, runner, index: int) -> None:
        steps = _steps(t)
        if index >= len(steps):
            vm.state = READY
            vm.note(now, f"ready ({_external_mode_name(t)})")
            return
        step = steps[index]
        vm.step_index = index
        vm.state = step.state
        vm.pending = step.send(self, vm, t, now, runner) if step.send else []
        vm.last_step_send_s = now
        vm.retried = False
        vm.observe_until_s = None
        vm.note(now, step.state)

    def _advance(self, vm: VehicleMission, t: VehicleTrack, now: float, runner, done: bool, failed: list) -> None:
        if not done:
            return
        step = _steps(t)[vm.step_index]
        if failed:
            outcome = failed[0].outcome
            if step.observed is not None and step.observed(self, t):
                # The vehicle shows the command took effect: a lossy link ate its ACKs, or a retry
                # arrived after it did (ArduCopter answers a second NAV_TAKEOFF FAILED once airborne).
                vm.note(now, f"{step.state}: {outcome.replace('_', ' ')}, but the vehicle shows it done")
                self._begin_step(vm, t, now, runner, vm.step_index + 1)
                return
            if step.observed is not None and outcome != "timed_out" and failed[0].attempts > 1:
                # A retry was refused: the first attempt may have worked with its ACK lost. Watch a
                # while for its effect before calling the step failed.
                if vm.observe_until_s is None:
                    vm.observe_until_s = now + OBSERVE_GRACE_S
                if now < vm.observe_until_s:
                    return
            if outcome == "timed_out" and step.send is not None:
                # Every retry of the endpoint went unanswered (a lossy link): these commands are
                # idempotent, so send again; the phase timeout bounds how long we keep trying.
                vm.note(now, f"{step.state}: no ACK after {failed[0].attempts} attempts, sending again")
                vm.pending = step.send(self, vm, t, now, runner)
                vm.last_step_send_s = now
                return
            if step.retry_s and outcome == "temporarily_rejected":
                # PX4's word for "not now" (a mode before its setpoint, arming before it heard us):
                # ask again; the phase timeout bounds how long.
                if now - vm.last_step_send_s > step.retry_s:
                    if not vm.retried:
                        vm.note(now, f"{step.state}: temporarily rejected, asking again every {step.retry_s:g} s")
                    vm.retried = True
                    vm.pending = step.send(self, vm, t, now, runner)
                    vm.last_step_send_s = now
                return
            self._fail(vm, now, f"{step.state}: {outcome}")
            return
        if step.done_when is None or step.done_when(self, t):
            self._begin_step(vm, t, now, runner, vm.step_index + 1)

    def _fail(self, vm: VehicleMission, now: float, why: str) -> None:
        vm.state = FAILED
        vm.note(now, f"failed: {why}")

    def participating(self, sysid: int, track: VehicleTrack | None) -> bool:
        """Whether this vehicle flies the formation now (ready and in OFFBOARD/GUIDED)."""
        return (track is not None and self.vehicles[sysid].state == READY and track.armed
                and _in_external_mode(track))

    def why_out(self, sysid: int, track: VehicleTrack | None, now: float) -> str:
        """Why a vehicle is not flying the formation now (for the summary and the log)."""
        vm = self.vehicles[sysid]
        if track is None:
            return "never heard"
        if vm.state == FAILED or vm.state == OUT:
            why = next((text for _, text in reversed(vm.events)), vm.state)
        elif now - track.last_heartbeat_s > HEARTBEAT_STALE_S:
            why = f"no HEARTBEAT for {now - track.last_heartbeat_s:.1f} s (mode unknown)"
        elif not track.armed:
            why = f"disarmed ({track.mode})"
        elif not _in_external_mode(track):
            why = f"left {_external_mode_name(track)} (now {track.mode})"
        elif vm.state != READY:
            why = vm.state
        else:
            why = f"no telemetry for {track.telemetry_age_s(now):.1f} s"
        said = [text for t_s, _, text in track.statustexts if now - t_s <= 5.0 and "failsafe" in text.lower()]
        return why + (f"; it said {said[-1]!r}" if said else "")


# ---------------------------------------------------------------------- the takeoff sequences
def _cmd_takeoff_px4(m: Mission, vm: VehicleMission, t: VehicleTrack, now: float, runner):
    return [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_NAV_TAKEOFF,
                                [0, 0, 0, math.nan, math.nan, math.nan, _home_amsl(t) + m.altitude_m])]


def _cmd_takeoff_ardupilot(m: Mission, vm: VehicleMission, t: VehicleTrack, now: float, runner):
    return [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_NAV_TAKEOFF,
                                [0, 0, 0, 0, 0, 0, m.altitude_m])]


def _cmd_arm(m: Mission, vm: VehicleMission, t: VehicleTrack, now: float, runner):
    return [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])]


def _cmd_mode(m: Mission, vm: VehicleMission, t: VehicleTrack, now: float, runner):
    """The mode that takes external setpoints: PX4 OFFBOARD, ArduPilot GUIDED."""
    vm.last_mode_request_s = now
    if t.profile == ARDUPILOT:
        params = [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDU_GUIDED]
    else:
        params = [mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.PX4_OFFBOARD, 0]
    return [runner.command_long(t.system_id, t.component_id, mavlink.MAV_CMD_DO_SET_MODE, params)]


def _at_altitude(m: Mission, t: VehicleTrack) -> bool:
    return t.position_local_ned_m[2] <= -(m.altitude_m - ALTITUDE_REACHED_M)


def _mode_confirmed(m: Mission, t: VehicleTrack) -> bool:
    return _in_external_mode(t)


@dataclass(frozen=True)
class Step:
    state: str
    send: Callable | None  # commands sent on entering the step
    done_when: Callable | None = None  # besides every ACK accepted
    retry_s: float = 0.0  # resend this often while TEMPORARILY_REJECTED
    observed: Callable | None = None  # the vehicle shows the command took effect: a lost ACK is no reason to resend


def _armed(m: "Mission", t: VehicleTrack) -> bool:
    return t.armed


def _in_px4_takeoff(m: "Mission", t: VehicleTrack) -> bool:
    return t.mode == "AUTO.TAKEOFF"


def _lifting_off(m: "Mission", t: VehicleTrack) -> bool:
    """Armed and leaving the ground, by its landed state or (that stream lost) its height."""
    return t.armed and (t.landed_state in (mavlink.MAV_LANDED_STATE_TAKEOFF, mavlink.MAV_LANDED_STATE_IN_AIR)
                        or t.position_local_ned_m[2] < -LIFTED_OFF_M)


# PX4 takes off in AUTO.TAKEOFF, then switches to OFFBOARD (setpoints already streaming: OFFBOARD needs
# one newer than COM_OF_LOSS_T, and the ground station keeps them above PX4's 2 Hz).
PX4_STEPS = (Step(TAKEOFF_CMD, _cmd_takeoff_px4, retry_s=ARM_RETRY_S, observed=_in_px4_takeoff),
             Step(ARMING, _cmd_arm, retry_s=ARM_RETRY_S, observed=_armed),
             Step(CLIMBING, None, _at_altitude),
             Step(MODE_CMD, _cmd_mode, _mode_confirmed, MODE_RETRY_S, observed=_mode_confirmed))
# ArduPilot takes off from GUIDED, armed, with NAV_TAKEOFF (altitude above home).
ARDUPILOT_STEPS = (Step(MODE_CMD, _cmd_mode, _mode_confirmed, MODE_RETRY_S, observed=_mode_confirmed),
                   Step(ARMING, _cmd_arm, observed=_armed),
                   Step(TAKEOFF_CMD, _cmd_takeoff_ardupilot, observed=_lifting_off),
                   Step(CLIMBING, None, _at_altitude))
STEP_STATES = {step.state for step in PX4_STEPS + ARDUPILOT_STEPS}


def _steps(t: VehicleTrack) -> tuple[Step, ...]:
    return ARDUPILOT_STEPS if t.profile == ARDUPILOT else PX4_STEPS


def streams_setpoints(state: str, profile: str) -> bool:
    """Whether a vehicle in mission `state` gets setpoints: PX4 from the takeoff command on (OFFBOARD
    needs a recent setpoint), ArduPilot only once its GUIDED takeoff is done."""
    return state == READY or (profile != ARDUPILOT and state in STREAMING_STATES)


def _not_ready_to_arm(t: VehicleTrack | None) -> str | None:
    """Why a vehicle found before the run armed anything is not ours to take off (None: it is)."""
    if t is None:
        return None
    if t.armed:
        altitude = -t.position_local_ned_m[2]
        where = f", {altitude:.1f} m up" if math.isfinite(altitude) else ""
        return f"vehicle {t.system_id} is already armed ({t.mode}{where})"
    if t.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                          mavlink.MAV_LANDED_STATE_LANDING):
        return f"vehicle {t.system_id} says it is in the air"
    return None


def _external_mode_name(t: VehicleTrack) -> str:
    return "GUIDED" if t.profile == ARDUPILOT else "OFFBOARD"


def _has_position(t: VehicleTrack) -> bool:
    return math.isfinite(t.last_position_s)


def _home_amsl(t: VehicleTrack) -> float | None:
    if t.home_geo is not None:
        return t.home_geo[2]
    if t.global_geo is not None and math.isfinite(t.position_local_ned_m[2]):
        return t.global_geo[2] + float(t.position_local_ned_m[2])  # AMSL minus height above the local origin
    return None


def _in_external_mode(t: VehicleTrack) -> bool:
    if t.profile == ARDUPILOT:
        return t.custom_mode == ARDU_GUIDED
    return modes.px4_decode(t.custom_mode)[0] == modes.PX4_OFFBOARD
