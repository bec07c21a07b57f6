"""Mutation fuzzer: hostile MAVLink datagrams against a flying simulated vehicle or the ground station.

    python -m tools.fuzz.run --target vehicle --datagrams 1000000 --seed 1 --json fuzz-vehicle.json
    python -m tools.fuzz.run --target gcs --datagrams 1000000 --seed 1 --json fuzz-gcs.json
    python -m tools.fuzz.run --udp 127.0.0.1:14580 --datagrams 100000     # a running `vehicle_sim`
    formation fuzz ...                                                 # the same, as a subcommand

Targets (in process, on the virtual clock; datagrams come from a hostile address of their own and
are interleaved with the clock advancing, `--rate` datagrams per virtual second, so physics runs):
  vehicle  one simulated vehicle (PX4 or ArduPilot profile) flying a hold setpoint, which a genuine
           ground-station endpoint streams at 20 Hz along with its 1 Hz heartbeat;
  gcs      the ground station flying the 4-UAV scenario (mission, formation law, fleet tracking)
           while the simulated vehicles stream telemetry; datagrams go to its vehicle ports.

Datagrams are built by tools/fuzz/generate.py (valid messages of every handled type, mutated; at least
half get a checksum recomputed for the message id they claim). Each delivery (endpoint receive +
the application's handling + what it sends in reply) is timed with perf_counter_ns: this tool is
the I/O edge. Exceptions are caught, recorded with their traceback and the datagram (in
--crash-dir), and the run goes on; a delivery taking longer than --hang-s counts as a hang (a
watchdog thread interrupts it and the datagram is saved). At the end the invariants are checked:

  vehicle: still armed, in OFFBOARD (GUIDED), within --tolerance-m of the genuine setpoint, that
           setpoint still the active one, and a COMMAND_LONG from the genuine ground station
           (REQUEST_MESSAGE AUTOPILOT_VERSION) answered with an ACK and the message; the same is
           sampled every virtual second (and a command probe every 10 s) during the run;
  gcs:     mission not aborted; every virtual second, each genuine vehicle's track holds its true
           position (within --tolerance-m, finite, fresh) and nothing non-finite is in any track.

A valid, authentic-looking command is a command: unsigned MAVLink cannot tell a forged LAND from a
real one. So hostile messages that a correct vehicle must obey (LAND, RTL, TAKEOFF, force-disarm,
mode changes, in-range setpoints and parameter sets addressed to it; in ArduPilot's GUIDED every
setpoint, as an invalid one stops the vehicle) are parsed and validated by the
endpoint as every other datagram, then withheld from the autopilot and counted ("obeyable
withheld"); everything it must refuse or may ignore reaches it. Exit status: 0 when there were no
exceptions, no hangs and every invariant held; 1 otherwise; 2 on bad arguments.
"""
from __future__ import annotations

import _thread
import argparse
import heapq
import json
import math
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from protocol import layout
from protocol.codec import mavlink
from protocol.modes import PX4_OFFBOARD
from tools.fuzz.generate import DatagramFactory, FastRandom, Generator
from vehicle_sim.autopilot import FORCE_DISARM_MAGIC

HOSTILE = ("10.66.6.6", 6666)
HOLD_LOCAL_NED = (1.0, -1.0, -5.0)
SETPOINT_HZ = 20.0
ARDUPILOT_GUIDED = 4
MAX_TRACEBACKS = 20
MAX_SLOW_KEPT = 10


# ---------------------------------------------------------------------- what a correct vehicle obeys
def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def obeyable(m, victim: int, param_names, autopilot: str = "px4") -> bool:
    """Whether `m` (already accepted by the victim's endpoint) is a well-formed request a correct
    vehicle must carry out and that would take it off its setpoint. Written independently of the
    autopilot's code, and narrowly: what it does not name reaches the autopilot."""
    kind = m.get_type()
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        c = m.command
        if c in (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_NAV_TAKEOFF):
            return True  # PX4 switches to AUTO.TAKEOFF in flight too
        if c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:  # PX4 rounds both (lroundf), ArduPilot wants them exact
            return _finite(m.param1, m.param2) and abs(m.param1) < 0.5 and abs(m.param2 - FORCE_DISARM_MAGIC) <= 0.5
        if c == mavlink.MAV_CMD_DO_SET_MODE:
            # param3 (PX4's sub mode) may be anything: ArduPilot ignores it
            return _finite(m.param1, m.param2) and (int(m.param1) & 1) == 1
        return False
    if kind == "SET_MODE":
        return m.target_system in (0, victim)
    if kind == "PARAM_SET":
        name = m.param_id.split("\x00", 1)[0] if isinstance(m.param_id, str) else ""
        return m.target_system in (0, victim) and name in param_names
    if kind == "SET_POSITION_TARGET_LOCAL_NED":
        if m.target_system not in (0, victim):
            return False
        if autopilot == "ardupilot":
            return True  # in GUIDED a valid one replaces the target and any other stops the vehicle
        mask, frame = m.type_mask, m.coordinate_frame
        if m.target_component not in (0, 1):
            return False
        if frame == mavlink.MAV_FRAME_BODY_NED:  # PX4: no position; a vector with any bit set is ignored
            mask |= 0x7
            for bits in (0x38, 0x1C0):
                mask |= bits if mask & bits else 0
        elif frame != mavlink.MAV_FRAME_LOCAL_NED:
            return False
        if mask & (1 << 9) and mask & 0x1C0 != 0x1C0:
            return False  # a force with acceleration
        fields = ((m.x, 1e4), (m.y, 1e4), (m.z, 1e4), (m.vx, 50), (m.vy, 50), (m.vz, 50), (m.afx, 50),
                  (m.afy, 50), (m.afz, 50))
        used = [(value, limit) for bit, (value, limit) in enumerate(fields) if not mask & (1 << bit)]
        controls_something = bool(used)  # yaw alone is not a setpoint
        used += [(value, math.inf) for bit, value in ((10, m.yaw), (11, m.yaw_rate)) if not mask & (1 << bit)]
        return controls_something and all(math.isfinite(value) and abs(value) <= limit for value, limit in used)
    return False


# ---------------------------------------------------------------------- targets
class VehicleTarget:
    """One simulated vehicle flying a hold setpoint streamed by a genuine ground-station endpoint."""

    name = "vehicle"

    def __init__(self, seed: int, autopilot: str = "px4", tolerance_m: float = 1.0) -> None:
        from protocol.clock import VirtualScheduler
        from protocol.endpoint import Endpoint, EndpointConfig
        from protocol.netsim import VirtualNetwork
        from vehicle_sim.host import HostConfig, VehicleHost

        self.autopilot = autopilot
        self.tolerance_m = tolerance_m
        self.sched = VirtualScheduler()
        self.net = VirtualNetwork(self.sched, seed=seed)
        self.host = VehicleHost(HostConfig(count=1, autopilot=autopilot), self.sched)
        self.host.attach_virtual(self.net)
        self.vehicle_address = ("127.0.0.1", layout.vehicle_port(0))
        self.gcs = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=1.0, command_timeout_s=0.3))
        self.genuine: list = []
        self.gcs_runner = self.net.attach(self.gcs, ("127.0.0.1", layout.gcs_port(0)),
                                          lambda msgs, src: self.genuine.extend(msgs))
        self.ap = self.host.autopilots[0]
        self.sysid = self.ap.system_id
        self.withheld = 0
        runner = self.host.runners[0]
        handle = runner.on_messages
        names = set(self.ap.params.specs)

        def guarded(msgs, source):
            if source == HOSTILE:
                kept = [m for m in msgs if not obeyable(m, self.sysid, names, autopilot)]
                self.withheld += len(msgs) - len(kept)
                msgs = kept
            if msgs:
                handle(msgs, source)
        runner.on_messages = guarded
        self.host.start()
        self._streaming = autopilot != "ardupilot"  # ArduCopter: setpoints only after the takeoff climb
        self._stream()
        self.checks = {"samples": 0, "not_armed": 0, "not_external": 0, "off_setpoint": 0,
                       "setpoint_replaced": 0, "probes": 0, "probes_answered": 0}
        self.max_error_m = 0.0
        self.probe = None  # a command probe in flight (started every 10 virtual seconds)
        self._take_off()

    def _stream(self) -> None:
        x, y, z = HOLD_LOCAL_NED
        if self._streaming:
            self.gcs_runner.send(mavlink.MAVLink_set_position_target_local_ned_message(
                int(self.sched.time() * 1000) & 0xFFFFFFFF, self.sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8,
                x, y, z, 0, 0, 0, 0, 0, 0, 0.0, 0), self.sysid)
        self.sched.call_later(1.0 / SETPOINT_HZ, self._stream)

    def _command(self, command: int, *params: float, settle_s: float = 0.5):
        pending = self.gcs_runner.command_long(self.sysid, 1, command, list(params))
        self.sched.run_for(settle_s)
        return pending

    def _take_off(self) -> None:
        self.sched.run_for(1.5)  # a GCS heartbeat heard (PX4 arms only then with NAV_DLL_ACT > 0) and setpoints
        if self.autopilot == "px4":
            self._command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_OFFBOARD, 0)
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        else:  # GUIDED, arm, NAV_TAKEOFF, the climb, then setpoints (one during the spool-up cancels it)
            self._command(mavlink.MAV_CMD_DO_SET_MODE, 1, ARDUPILOT_GUIDED)
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -HOLD_LOCAL_NED[2])
            for _ in range(150):
                self.sched.run_for(0.1)
                if self.ap.p_local()[2] < HOLD_LOCAL_NED[2] + 0.2:
                    break
            self._streaming = True
        for _ in range(300):
            self.sched.run_for(0.1)
            if self.error_m() < 0.2 and self._external():
                return
        raise RuntimeError(f"the vehicle did not reach its setpoint before fuzzing (error {self.error_m():.2f} m)")

    def error_m(self) -> float:
        return float(np.linalg.norm(self.ap.p_local() - np.array(HOLD_LOCAL_NED)))

    def _external(self) -> bool:
        mode = self.ap.profile.mode
        return self.ap.nav == "external" and (mode == (PX4_OFFBOARD, 0) if self.autopilot == "px4"
                                              else mode == ARDUPILOT_GUIDED)

    @property
    def addresses(self):
        return (self.vehicle_address,)

    def deliver(self, data: bytes, address) -> None:
        self.net.inject(data, HOSTILE, address)

    def advance(self, seconds: float) -> None:
        t0 = self.sched.time()
        self.sched.run_for(seconds)
        if int(self.sched.time()) != int(t0):  # once per virtual second
            self.sample()
            if int(self.sched.time()) % 10 == 0:
                self.probe = self._probe_start()

    def sample(self) -> None:
        c = self.checks
        c["samples"] += 1
        err = self.error_m()
        self.max_error_m = max(self.max_error_m, err)
        c["not_armed"] += not self.ap.armed
        c["not_external"] += not self._external()
        c["off_setpoint"] += not err <= self.tolerance_m
        sp = self.ap.setpoint
        c["setpoint_replaced"] += sp is None or not np.allclose(sp.pos_ned, HOLD_LOCAL_NED)
        if self.probe is not None:  # answered within the second since it was sent?
            self._probe_finish(self.probe)
            self.probe = None

    def _probe_start(self):
        before = sum(1 for m in self.genuine if m.get_type() == "AUTOPILOT_VERSION")
        pending = self.gcs_runner.command_long(self.sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE,
                                               [mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION])
        return pending, before

    def _probe_finish(self, probe) -> bool:
        pending, before = probe
        got = sum(1 for m in self.genuine if m.get_type() == "AUTOPILOT_VERSION") > before
        result = pending.result
        ok = result is not None and result.mav_result == mavlink.MAV_RESULT_ACCEPTED and got
        self.checks["probes"] += 1
        self.checks["probes_answered"] += ok
        self.genuine.clear()
        return ok

    def finish(self) -> dict:
        self.sample()
        probe = self._probe_start()
        self.sched.run_for(0.5)
        answered = self._probe_finish(probe)
        c = self.checks
        final = {"armed": self.ap.armed, "external_mode": self._external(), "error_m": round(self.error_m(), 3),
                 "answers_command": answered}
        ok = (final["armed"] and final["external_mode"] and final["error_m"] <= self.tolerance_m and answered
              and c["not_armed"] == c["not_external"] == c["off_setpoint"] == c["setpoint_replaced"] == 0
              and c["probes_answered"] == c["probes"])
        ep = self.host.endpoints[0]
        hostile = ep.addresses.get(HOSTILE)
        return {"ok": bool(ok), "final": final, "during_run": dict(c), "max_error_m": round(self.max_error_m, 3),
                "obeyable_withheld": self.withheld, "virtual_time_s": round(self.sched.time(), 3),
                "vehicle_counters": dict(self.ap.counters),
                "endpoint_drops": dict(ep.drops), "hostile_address": {
                    "datagrams": hostile.datagrams if hostile else 0,
                    "drops": dict(hostile.drops) if hostile else {}}}


class GcsTarget:
    """The ground station flying a small fleet (scenario file) on the virtual clock."""

    name = "gcs"

    def __init__(self, seed: int, scenario_path: str | None, duration_s: float, tolerance_m: float = 1.0) -> None:
        from gcs.fleet import Fleet
        from gcs.runlog import RunRecorder
        from gcs.scenario import load, locate
        from gcs.station import GroundStation
        from protocol.clock import VirtualScheduler
        from protocol.endpoint import Endpoint, EndpointConfig
        from protocol.netsim import VirtualNetwork
        from vehicle_sim.host import HostConfig, VehicleHost

        s = load(locate(scenario_path)).with_overrides(duration_s=duration_s, seed=seed)
        self.scenario = s
        self.tolerance_m = tolerance_m
        self.sched = VirtualScheduler()
        self.net = VirtualNetwork(self.sched, seed=seed)
        spawns = np.column_stack([s.spawns, np.zeros(s.n)])
        self.spawns = spawns
        self.host = VehicleHost(HostConfig(count=s.n, autopilot=s.mission.autopilot, spawn_ned=spawns,
                                           geo_origin=s.geo_origin, params=dict(s.vehicle_params)), self.sched)
        self.host.attach_virtual(self.net)
        self.fleet = Fleet(self.sched, s.geo_origin, {v.sysid: spawns[k] for k, v in enumerate(s.vehicles)})
        self._addresses = []
        for i in range(s.n):
            address = ("127.0.0.1", layout.gcs_port(i))
            runner = self.net.attach(Endpoint(EndpointConfig(255, 190)), address)
            runner.on_messages = self.fleet.runner_handler(runner)
            self._addresses.append(address)
        self.recorder = RunRecorder(None, s)
        self.station = GroundStation(s, self.sched, self.fleet, lambda t: t.runner if t else None, self.recorder)
        self.host.start()
        self.station.start()
        self.checks = {"samples": 0, "track_wrong": 0, "track_stale": 0, "non_finite": 0}
        self.max_track_error_m = 0.0

    @property
    def addresses(self):
        return self._addresses

    def deliver(self, data: bytes, address) -> None:
        self.net.inject(data, HOSTILE, address)

    def advance(self, seconds: float) -> None:
        t0 = self.sched.time()
        self.sched.run_for(seconds)
        if int(self.sched.time()) != int(t0):
            self.sample()

    def sample(self) -> None:
        c = self.checks
        now = self.sched.time()
        for t in self.fleet.vehicles.values():
            p = t.p_local_ned_m  # all NaN (no position yet) or all finite
            if not (np.isfinite(p).all() or np.isnan(p).all()) or not np.isfinite(t.v_ned_m_s).all() \
                    or not np.isfinite(t.attitude_rad).all():
                c["non_finite"] += 1
        if self.station.mission.phase not in ("formation",):
            return
        c["samples"] += 1
        for k, ap in enumerate(self.host.autopilots):
            t = self.fleet.vehicles.get(ap.system_id)
            if t is None or now - t.last_position_s > 0.5:
                c["track_stale"] += 1
                continue
            err = float(np.linalg.norm(t.p_local_ned_m - ap.p_local()))
            self.max_track_error_m = max(self.max_track_error_m, err) if math.isfinite(err) else math.inf
            c["track_wrong"] += not err <= self.tolerance_m

    def finish(self) -> dict:
        self.hostile_until_phase = self.station.mission.phase
        # A short run may end before the formation flies: fly on (quietly) until it has for 2 s.
        while self.sched.time() < 120.0 and not (self.station.mission.phase == "formation"
                                                 and (self.station.formation_time_s or 0.0) >= 2.0):
            if self.station.mission.finished:
                break
            self.advance(0.1)
        self.sample()
        mission = self.station.mission
        c = self.checks
        ok = (mission.abort_reason is None and mission.phase == "formation" and c["samples"] > 0
              and c["track_wrong"] == c["track_stale"] == c["non_finite"] == 0)
        hostile = {}
        for address in self._addresses:
            st = self.net.nodes[address].endpoint.addresses.get(HOSTILE)
            if st is not None:
                hostile[f"{address[0]}:{address[1]}"] = {"datagrams": st.datagrams, "drops": dict(st.drops)}
        return {"ok": bool(ok), "mission_phase": mission.phase, "abort_reason": mission.abort_reason,
                "hostile_traffic_until_phase": self.hostile_until_phase,
                "during_run": dict(c), "max_track_error_m": round(self.max_track_error_m, 3),
                "virtual_time_s": round(self.sched.time(), 3), "tracks": len(self.fleet.vehicles),
                "duplicate_sysids": getattr(self.fleet, "duplicate_sysids", None),
                "track_rejections": {str(s): dict(t.rejected) for s, t in self.fleet.vehicles.items()
                                     if getattr(t, "rejected", None) and s in self.scenario.sysids},
                "hostile_address": hostile}


class UdpTarget:
    """A real process over loopback: no invariants beyond 'still answers a command', and the times
    measured are of sendto only (the receive path runs in the other process)."""

    name = "udp"

    def __init__(self, host: str, port: int) -> None:
        import socket
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.target = (host, port)

    @property
    def addresses(self):
        return (self.target,)

    def deliver(self, data: bytes, address) -> None:
        self.sock.sendto(data, address)

    def advance(self, seconds: float) -> None:
        time.sleep(seconds)  # the real process runs on its own clock: pace the flood

    def finish(self) -> dict:
        """Still answering: REQUEST_MESSAGE AUTOPILOT_VERSION must be ACKed within 2 s."""
        from protocol.codec import FrameParser, new_mav
        mav = new_mav(255, 190)
        self.sock.sendto(mavlink.MAVLink_command_long_message(
            0, 0, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0).pack(mav), self.target)
        parser = FrameParser()
        self.sock.settimeout(0.2)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            try:
                data, _ = self.sock.recvfrom(65536)
            except OSError:
                continue
            for m in parser.feed(data):
                if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                    return {"ok": m.result == mavlink.MAV_RESULT_ACCEPTED, "ack_result": m.result}
        return {"ok": False, "ack_result": None}


# ---------------------------------------------------------------------- the run
class Watchdog:
    """Interrupts the main thread when one delivery takes longer than `hang_s`."""

    def __init__(self, hang_s: float) -> None:
        self.hang_s = hang_s
        self.started_ns = 0
        self.fired = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        limit_ns = int(self.hang_s * 1e9)
        while not self._stop.wait(min(0.25, self.hang_s / 4)):
            start = self.started_ns
            if start and time.perf_counter_ns() - start > limit_ns and not self.fired:
                self.fired = True
                _thread.interrupt_main()

    def stop(self) -> None:
        self._stop.set()


def run(target, datagrams: int, seed: int, rate_hz: float, hang_s: float = 1.0, p_fix_crc: float = 0.65,
        crash_dir: Path | None = None, progress=None, slow_ms: float = 20.0) -> dict:
    rng = FastRandom(np.random.default_rng(seed))
    if target.name == "gcs":
        # Forged telemetry from a genuine vehicle's sysid is indistinguishable from the real thing
        # without signing: the hostile frames never claim those ids (duplicate ids: tests/gcs/test_hostile_telemetry.py).
        gen = Generator(rng, 255, (), "gcs", near_ned=(0.0, 0.0, -5.0), protected=tuple(target.scenario.sysids))
    else:
        gen = Generator(rng, getattr(target, "sysid", 1), (255,), "vehicle", near_ned=HOLD_LOCAL_NED)
    factory = DatagramFactory(gen, rng, p_fix_crc=p_fix_crc)
    times_ns = np.zeros(datagrams, np.int64)
    addresses = list(target.addresses)
    batch = max(1, int(round(rate_hz * 0.01)))  # one control tick's worth of datagrams
    step_s = batch / rate_hz
    exceptions, hangs, tracebacks = 0, 0, {}
    slow_ns, slowest = int(slow_ms * 1e6), []  # (ns, index, datagram) of the slowest deliveries
    watchdog = Watchdog(hang_s)
    clock = time.perf_counter_ns
    wall0 = time.perf_counter()

    def save(kind: str, k: int, data: bytes, text: str) -> None:
        if crash_dir is None:
            return
        crash_dir.mkdir(parents=True, exist_ok=True)
        (crash_dir / f"{target.name}-{kind}-{seed}-{k}.bin").write_bytes(data)
        (crash_dir / f"{target.name}-{kind}-{seed}-{k}.txt").write_text(text)

    try:
        for k in range(datagrams):
            data = factory.datagram()
            address = addresses[rng.below(len(addresses))] if len(addresses) > 1 else addresses[0]
            t0 = clock()
            watchdog.started_ns = t0
            try:
                target.deliver(data, address)
            except KeyboardInterrupt:
                if not watchdog.fired:
                    raise
                hangs += 1
                watchdog.fired = False
                save("hang", k, data, f"delivery took longer than {hang_s} s\n")
            except Exception as exc:  # noqa: BLE001 - the point is to record and go on
                exceptions += 1
                text = traceback.format_exc()
                key = f"{type(exc).__name__}: {traceback.extract_tb(exc.__traceback__)[-1][:3]}"
                if key not in tracebacks and len(tracebacks) < MAX_TRACEBACKS:
                    tracebacks[key] = {"count": 0, "datagram_hex": data.hex(), "traceback": text}
                    save("exception", k, data, text)
                if key in tracebacks:
                    tracebacks[key]["count"] += 1
            watchdog.started_ns = 0
            elapsed = times_ns[k] = clock() - t0
            if elapsed > slow_ns:
                heapq.heappush(slowest, (elapsed, k, data))
                if len(slowest) > MAX_SLOW_KEPT:
                    heapq.heappop(slowest)
            if (k + 1) % batch == 0:
                watchdog.started_ns = clock()
                try:
                    target.advance(step_s)
                except KeyboardInterrupt:
                    if not watchdog.fired:
                        raise
                    hangs += 1
                    watchdog.fired = False
                watchdog.started_ns = 0
            if progress is not None and (k + 1) % 100_000 == 0:
                progress(k + 1, datagrams, time.perf_counter() - wall0)
        wall_s = time.perf_counter() - wall0
        for elapsed, k, data in slowest:
            save("slow", k, data, f"delivery took {elapsed / 1e6:.1f} ms\n")
        invariants = target.finish()
    finally:
        watchdog.stop()
    us = times_ns / 1e3
    return {
        "target": target.name, "seed": seed, "datagrams": datagrams, "rate_per_virtual_s": rate_hz,
        "crc_valid_fraction": round(factory.crc_valid_fraction, 4),
        "crc_valid_frames": factory.crc_valid_frames, "frames": factory.frames,
        "exceptions": exceptions, "hangs": hangs, "hang_threshold_s": hang_s,
        "receive_us": {"p50": round(float(np.percentile(us, 50)), 1), "p99": round(float(np.percentile(us, 99)), 1),
                       "max": round(float(us.max()), 1), "mean": round(float(us.mean()), 1)},
        "slow_over_ms": slow_ms, "slow": int((times_ns > slow_ns).sum()),
        "slowest": [{"index": k, "ms": round(ns / 1e6, 2), "datagram_hex": data.hex()}
                    for ns, k, data in sorted(slowest, reverse=True)],
        "wall_time_s": round(wall_s, 2), "datagrams_per_s": round(datagrams / wall_s),
        "mutations": factory.mutations, "generator_errors": gen.generator_errors,
        "invariants": invariants, "tracebacks": list(tracebacks.values()),
        "ok": exceptions == 0 and hangs == 0 and bool(invariants.get("ok")) and gen.generator_errors == 0,
    }


def make_target(args):
    if args.udp:
        host, _, port = args.udp.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--udp: expected HOST:PORT, got {args.udp!r}")
        return UdpTarget(host, int(port))
    if args.target == "vehicle":
        return VehicleTarget(args.seed, args.autopilot, args.tolerance_m)
    duration = args.datagrams / args.rate + 5.0
    return GcsTarget(args.seed, args.scenario, duration, args.tolerance_m)


def print_report(r: dict, stream=None) -> None:
    stream = stream or sys.stdout
    inv = r["invariants"]
    rows = [("target", r["target"]), ("seed", r["seed"]), ("datagrams", f"{r['datagrams']:,}"),
            ("valid-CRC datagrams", f"{r['crc_valid_fraction']:.1%}"), ("exceptions", r["exceptions"]),
            ("hangs (> %g s)" % r["hang_threshold_s"], r["hangs"]),
            ("receive p50 / p99 / max", "{p50} / {p99} / {max} us".format(**r["receive_us"])),
            (f"slower than {r['slow_over_ms']:g} ms", r["slow"]),
            ("wall time", f"{r['wall_time_s']} s ({r['datagrams_per_s']:,} datagrams/s)"),
            ("invariants", "hold" if inv.get("ok") else "VIOLATED")]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"  {key:<{width}}  {value}", file=stream)
    print("  " + json.dumps({k: v for k, v in inv.items() if k != "ok"}, default=str), file=stream)
    for tb in r["tracebacks"][:3]:
        print(f"--- exception x{tb['count']}, datagram {tb['datagram_hex']}\n{tb['traceback']}", file=stream)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--target", choices=("vehicle", "gcs"), default="vehicle")
    p.add_argument("--udp", metavar="HOST:PORT", help="fire at a running vehicle_sim over UDP instead")
    p.add_argument("--datagrams", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--rate", type=float, default=2000.0, help="hostile datagrams per virtual second")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--scenario",
                   help="gcs target: the scenario to fly (a file or shipped name; default paper_4_circle)")
    p.add_argument("--tolerance-m", type=float, default=1.0)
    p.add_argument("--hang-s", type=float, default=1.0, help="one delivery longer than this is a hang")
    p.add_argument("--slow-ms", type=float, default=20.0, help="the slowest deliveries above this are saved")
    p.add_argument("--crc-fraction", type=float, default=0.65, help="datagrams whose checksums are recomputed")
    p.add_argument("--crash-dir", default="fuzz-crashes", help="inputs that raised or hung are saved here")
    p.add_argument("--json", help="write the result here")
    p.set_defaults(fn=main_args)


def main_args(args) -> int:
    if args.datagrams < 1 or args.rate <= 0 or not 0 <= args.crc_fraction <= 1 or args.hang_s <= 0:
        print("fuzz: --datagrams >= 1, --rate > 0, --hang-s > 0 and 0 <= --crc-fraction <= 1", file=sys.stderr)
        return 2
    try:
        target = make_target(args)
    except ValueError as exc:
        print(f"fuzz: {exc}", file=sys.stderr)
        return 2

    def progress(done, total, wall):
        print(f"fuzz: {done:,}/{total:,} datagrams, {wall:.0f} s", file=sys.stderr, flush=True)
    r = run(target, args.datagrams, args.seed, args.rate, args.hang_s, args.crc_fraction, Path(args.crash_dir),
            progress, args.slow_ms)
    print_report(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2, default=str) + "\n")
    return 0 if r["ok"] else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.fuzz.run", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
