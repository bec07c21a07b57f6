"""The ground station's cycle: fleet snapshot -> formation law -> setpoints -> metrics.

Runs on any scheduler (the asyncio loop or the virtual clock) at the scenario's setpoint rate.
Each cycle, in this order:
  1. step the mission state machines (commands, phase changes);
  2. take the fleet's latest common-frame positions and velocities (with their ages);
  3. during the formation phase, run the law (eq. 3-4, with r(t) for the leaders and the biases
     in force at t) and latch a hold target for followers without neighbours;
  4. send SET_POSITION_TARGET_LOCAL_NED to every streaming vehicle, converted into its local frame;
  5. record the cycle's metrics, and who flew the formation (gcs/membership.py).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from protocol.codec import mavlink
from protocol.ticktiming import TickStats

from . import delay
from . import formation as law
from . import graph_metrics
from .failover import Failover
from .fleet import Fleet
from .membership import FormationMembership
from .mission import HEARTBEAT_STALE_S, STREAMING_PHASES, Mission, streams_setpoints
from .scenario import Scenario
from .vehicle_model import VehicleModels

TIMESYNC_PERIOD_S = 1.0  # round-trip latency probe to every vehicle
MASK_POSITION = 0x0DF8
MASK_POSITION_VELOCITY = 0x0DC0


class GroundStation:
    def __init__(self, scenario: Scenario, scheduler, fleet: Fleet, runner_of: Callable,
                 recorder=None, supervisor=None) -> None:
        self.scenario = scenario
        self.scheduler = scheduler
        self.fleet = fleet
        self.runner_of = runner_of  # VehicleTrack -> the runner (link) to reach it
        self.recorder = recorder  # gcs.runlog.RunRecorder or None
        self.sysids = scenario.sysids
        self.mission = Mission(self.sysids, scenario.altitude_m, scenario.rates, scenario.mission)
        self.reference = scenario.reference()
        self.biases = scenario.bias_schedule()
        self.leaders = scenario.leaders
        self.failover = Failover(scenario.failover, list(scenario.sysids), scenario.leaders)
        self.period_s = 1.0 / scenario.rates.setpoint_hz
        self.membership = FormationMembership(self.sysids, scenario.metrics.min_held_share)
        self.adjacency: law.Adjacency | None = None
        self.last_cycle: law.FormationCycle | None = None
        self.targets_common = np.full((scenario.n, 2), np.nan)
        self.target_vel = np.zeros((scenario.n, 2))
        self.r_ne_m = np.full(2, np.nan)
        self.cycles = 0
        self.cycle_stats = TickStats(self.period_s)
        self.setpoints_sent = 0
        self.on_cycle: list[Callable[["GroundStation", float], None]] = []  # dashboard hooks
        self._timer = None
        self._start_s = None
        self._running = False
        self._last_timesync_s = -math.inf
        # What "predict" flies its vehicle models under (gcs/delay.py); None for the other laws.
        self._sent = (delay.SetpointHistory(scenario.n, scenario.law.max_prediction_s + 1.0, self.period_s)
                      if scenario.law.delay_compensation == "predict" else None)
        self.vehicle_models: VehicleModels | None = None
        # Distributed mode: the companions fly the law; we upload, start, stop and watch (gcs/supervisor.py).
        self.supervisor = supervisor
        if supervisor is not None:
            self.mission.formation_gate = self._formation_gate
            self.mission.adopt_from = supervisor.resumable_t_s
        if self._sent is not None:
            self.vehicle_models = VehicleModels()
            fleet.on_param_value = self.vehicle_models.heard

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        self._running = True
        self._start_s = self.scheduler.time()
        self._schedule()

    def stop(self) -> None:
        self._running = False
        if self._timer is not None:
            self._timer.cancel()

    def _schedule(self) -> None:
        self._timer = self.scheduler.call_at(self._start_s + (self.cycles + 1) * self.period_s, self._cycle)

    @property
    def formation_time_s(self) -> float | None:
        start = self.mission.formation_start_s
        return None if start is None else self.scheduler.time() - start

    def _cycle(self) -> None:
        if not self._running:
            return
        now = self.scheduler.time()
        self.cycles += 1
        was_formation = self.mission.phase == "formation"
        self.mission.step(now, self.fleet, self.runner_of, self.scenario.duration_s)
        if was_formation and self.mission.phase != "formation":
            self.membership.close(now - self.mission.formation_start_s)  # the phase ended at this cycle
        supervisor = self.supervisor
        if supervisor is not None:
            if self.mission.resumed_at_s is not None and supervisor.resumed_at_s is None:
                supervisor.adopt(now - self.mission.formation_start_s, now)
            supervisor.step(now, self.mission.phase, self.mission.formation_start_s)
        p, v, z, age = self.fleet.snapshot(self.sysids, now)
        if self.mission.phase == "formation":
            self._formation(p, v, age)
        self._send_setpoints(now)
        # The cycle's latency: from taking the telemetry snapshot to the last setpoint handed to
        # the links (zero on the virtual clock; the real-time figure the benchmarks report).
        self.cycle_stats.record(self._start_s + self.cycles * self.period_s, now, self.scheduler.time())
        if self.recorder is not None:
            self.recorder.cycle(self, now, p, z, age)
        for hook in self.on_cycle:
            hook(self, now)
        if self.vehicle_models is not None:
            self._ask_models(now)
        if now - self._last_timesync_s >= TIMESYNC_PERIOD_S:
            # Last, so that the answer is not kept waiting by our own logging and drawing.
            self._send_timesync(self.scheduler.time())
        if self.mission.finished:
            self._running = False
            return
        self._schedule()

    def _formation(self, p, v, age) -> None:
        t = self.formation_time_s
        r, r_dot = self.reference.at(t)
        d, d_dot = self.biases.at(t)
        self.r_ne_m = np.asarray(r, float)
        self.leaders = self.failover.update(t, p, age, self.r_ne_m, d)
        # Only vehicles flying the formation take part: one that a failsafe put in hold, or that is
        # landing on its own, would otherwise anchor its neighbours to where it stopped.
        participating, vehicles = self.mission.participating, self.fleet.vehicles
        flying = np.fromiter([participating(sysid, vehicles.get(sysid)) for sysid in self.sysids], bool,
                             len(self.sysids))
        self._note_membership(t, flying, age)
        if self.scenario.law.delay_compensation == "predict":
            cycle = self._predicted_cycle(t, p, v, d, flying)
        else:
            cycle = law.formation_step(p, v, d, self.leaders, r, r_dot, self.scenario.law,
                                       previous_adjacency=self.adjacency, ages_s=age, bias_rates_ne_m_s=d_dot,
                                       valid=flying)
        if cycle.metrics is not None:
            self.failover.note_rms(t, cycle.metrics.rms_error_m, self.scenario.metrics.converged_m)
        self.adjacency = cycle.adjacency
        self.last_cycle = cycle
        if self.supervisor is not None:  # what the companions command, as they say (NaN: not heard)
            self.targets_common, self.target_vel = self.supervisor.targets(self.sysids, self.scheduler.time())
            return
        targets = cycle.targets
        has = np.asarray(targets.has_target, dtype=bool)
        if has.all():  # the usual cycle: every vehicle has a target
            np.copyto(self.targets_common, targets.p_target_ne_m)
            np.copyto(self.target_vel, targets.v_target_ne_m_s)
            return
        self.targets_common[has] = targets.p_target_ne_m[has]
        self.target_vel[has] = targets.v_target_ne_m_s[has]
        # A follower with no neighbours holds: keep its last target (or where it is now).
        unset = ~has & ~np.isfinite(self.targets_common).all(axis=1)
        self.targets_common[unset] = p[unset]
        self.target_vel[~has] = 0.0

    def _predicted_cycle(self, t: float, p, v, d, flying) -> law.FormationCycle:
        """The law on positions predicted to the instant its setpoints act (gcs/delay.py); the cycle's
        metrics are those of the positions as measured, against r(t) now, as for every other law."""
        params = self.scenario.law
        now = self.scheduler.time()
        ages, horizons = self.fleet.timing(self.sysids, now)
        uplinks = np.clip(horizons - ages, 0.0, params.max_prediction_s)  # NaN (clock unknown) stays NaN
        common, lead = delay.lead_s(uplinks, ages, flying & np.isfinite(ages), self.period_s,
                                    params.max_prediction_s)
        r_act, r_dot_act = self.reference.at(t + lead)
        d_act, d_dot_act = self.biases.at(t + lead)
        models = [self.vehicle_models.model(sysid) for sysid in self.sysids]
        predicted, v_predicted = delay.fly_model(p, v, now - ages, now + lead, uplinks, self._sent, models,
                                                 params.max_prediction_s)
        cycle = law.formation_step(predicted, v_predicted, d_act, self.leaders, r_act, r_dot_act, params,
                                   previous_adjacency=self.adjacency, ages_s=ages, bias_rates_ne_m_s=d_dot_act,
                                   valid=flying, with_metrics=False)
        targets = cycle.targets
        shifted = delay.own_instant_shift(targets.p_target_ne_m, targets.v_target_ne_m_s, uplinks, common,
                                          params.max_prediction_s)
        metrics = graph_metrics.cycle_metrics(p, d, self.leaders, self.r_ne_m, cycle.adjacency, targets.has_target,
                                              previous_adjacency=self.adjacency, valid=cycle.valid)
        return dataclasses.replace(cycle, targets=dataclasses.replace(targets, p_target_ne_m=shifted), metrics=metrics)

    def _formation_gate(self, now: float) -> str | None:
        missing = self.supervisor.not_uploaded()
        return f"companions of vehicles {', '.join(map(str, missing))} do not hold the formation" if missing else None

    def _note_membership(self, t_formation_s: float, flying: np.ndarray, age: np.ndarray) -> None:
        """Who flies the formation this cycle: flying it (ready, armed, OFFBOARD/GUIDED, as its last
        HEARTBEAT says, and that one recent) with fresh telemetry."""
        stale_s = self.scenario.law.stale_after_s
        now = self.scheduler.time()
        vehicles, mission, sysids = self.fleet.vehicles, self.mission, self.sysids
        in_formation = flying & (age <= stale_s)
        for k in np.flatnonzero(in_formation).tolist():
            if now - vehicles[sysids[k]].last_heartbeat_s > HEARTBEAT_STALE_S:
                in_formation[k] = False  # its mode is not known now (after an outage, say)
        self.membership.update(t_formation_s, in_formation,
                               lambda k: mission.why_out(sysids[k], vehicles.get(sysids[k]), now))

    def _ask_models(self, now: float) -> None:
        """The predictor's gains from every vehicle heard (gcs/vehicle_model.py)."""
        for sysid in self.sysids:
            track = self.fleet.vehicles.get(sysid)
            runner = self.runner_of(track) if track is not None else None
            if runner is not None:
                for msg in self.vehicle_models.requests(track, now):
                    runner.send(msg, sysid)

    def _send_timesync(self, now: float) -> None:
        """TIMESYNC requests (tc1 = 0, ts1 = our clock): the answers give each link's round trip."""
        self._last_timesync_s = now
        # TIMESYNC names no target system: every vehicle at an address answers one request. On a
        # shared link (many vehicles behind one address) one request per sysid would be answered
        # N times each, N^2 replies a second; so one request per link and address.
        asked = set()
        ts1_ns = int(now * 1e9)
        for sysid in self.sysids:
            track = self.fleet.vehicles.get(sysid)
            runner = self.runner_of(track) if track is not None else None
            if runner is None:
                continue
            key = (id(runner), runner.endpoint.address_of(sysid))
            if key not in asked:
                if not asked:
                    self.fleet.timesync_sent(ts1_ns, now)
                asked.add(key)
                runner.send(mavlink.MAVLink_timesync_message(0, ts1_ns), sysid)

    def _send_setpoints(self, now: float) -> None:
        mission = self.mission
        if mission.phase not in STREAMING_PHASES:
            return  # Mission.streaming is False for every vehicle
        feedforward = self.scenario.law.feedforward != "none"
        yaw = self.scenario.mission.yaw_rad
        t_ms = int(now * 1000) & 0xFFFFFFFF
        # Python floats per vehicle: the same IEEE arithmetic as on the arrays, without a numpy
        # call per vehicle (this runs for every vehicle at the setpoint rate).
        formation = mission.phase == "formation"
        supervised = self.supervisor.companions if self.supervisor is not None and formation else None
        formation = formation and supervised is None  # distributed: hold setpoints until a companion takes over
        targets = self.targets_common.tolist() if formation else None
        velocities = self.target_vel.tolist() if formation and feedforward else None
        sent = self._sent
        if sent is not None:
            sent_p, sent_v = [(math.nan, math.nan)] * len(self.sysids), [(0.0, 0.0)] * len(self.sysids)
        down_m = -self.scenario.altitude_m
        isfinite, vehicles, missions, runner_of = math.isfinite, self.fleet.vehicles, mission.vehicles, self.runner_of
        message, frame = mavlink.MAVLink_set_position_target_local_ned_message, mavlink.MAV_FRAME_LOCAL_NED
        for k, sysid in enumerate(self.sysids):
            vm = missions[sysid]
            track = vehicles.get(sysid)
            if track is None or not streams_setpoints(vm.state, track.profile):
                continue
            if supervised is not None and supervised[sysid].start_acked:
                continue  # its companion streams them now
            runner = runner_of(track)
            if runner is None or track.offset_ned_m is None or vm.hold_local_ned is None:
                continue
            ox, oy, oz = track.offset_ned_m.tolist()
            if formation and isfinite(targets[k][0]) and isfinite(targets[k][1]):
                x, y = targets[k][0] - ox, targets[k][1] - oy
                if feedforward:
                    vx, vy = velocities[k]
                    mask = MASK_POSITION_VELOCITY
                else:
                    vx = vy = 0.0
                    mask = MASK_POSITION
            else:
                x, y, _ = vm.hold_local_ned
                vx = vy = 0.0
                mask = MASK_POSITION
            runner.send(message(t_ms, sysid, track.component_id, frame, mask, x, y, down_m - oz, vx, vy, 0.0, 0.0, 0.0, 0.0, yaw, 0.0),
                        sysid)
            self.setpoints_sent += 1
            if sent is not None:
                sent_p[k] = (x + ox, y + oy)
                sent_v[k] = (vx, vy)
        if sent is not None:
            sent.record(now, np.array(sent_p, float), np.array(sent_v, float))
