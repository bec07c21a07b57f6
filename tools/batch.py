"""Batch runs: the simulated fleet and the ground station in one process, on the virtual clock,
over the in-memory network with full MAVLink encoding and decoding, as fast as the machine allows.

`run_batch(scenario, ...)` is what `formation batch` and the tests call. Links: for vehicle i the
ground station listens on the PX4 layout's GCS port and the vehicle on its own port, exactly as in
a real-time run; the scenario's fault models sit on the uplink (GCS -> vehicle) and the downlink
(vehicle -> GCS), each direction with its own seeded generator. With `[signing]` the vehicles and
the ground station both sign (each its own timestamp source and link ids, as two processes would).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from gcs.fleet import Fleet
from gcs.logguard import LogGuard, flush_all
from gcs.outcome import ended
from gcs.runlog import RunRecorder, write_json
from gcs.rundir import check_free_space, make_run_dir, write_resolved_scenario
from gcs.scenario import Scenario
from gcs.signing_report import SigningMonitor, signing_summary
from gcs.station import GroundStation
from protocol import layout
from protocol.clock import VirtualScheduler
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import Ideal, build_link
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.recording import PcapWriter, TlogWriter, trim_tlog
from protocol.signing import Signing
from vehicle_sim.host import HostConfig, VehicleHost

HOST = "127.0.0.1"
GCS_SYSID, GCS_COMPID = 255, 190  # the defaults (scenario [gcs] system_id / component_id)
SCENARIO_KEY = object()  # run_batch's vehicle_signing_key default: the scenario's key


@dataclass
class BatchResult:
    summary: dict
    run_dir: Path | None
    station: GroundStation
    host: VehicleHost
    network: VirtualNetwork
    setup_s: float = 0.0
    """Wall time before the flight started (fleet kernels loaded, links attached, logs opened)."""


def _model_factory(scenario: Scenario):
    """Fault models per directed link, from links.default + links.vehicle.<sysid>."""
    by_address = {}
    for i, v in enumerate(scenario.vehicles):
        gcs_addr, veh_addr = (HOST, layout.gcs_port(i)), (HOST, layout.vehicle_port(i))
        uplink, downlink = build_link(scenario.link_config(v.sysid), f"links (vehicle {v.sysid})")
        # An ideal link needs no model at all: the path then skips the per-datagram model call.
        by_address[(gcs_addr, veh_addr)] = None if isinstance(uplink, Ideal) else uplink
        by_address[(veh_addr, gcs_addr)] = None if isinstance(downlink, Ideal) else downlink
    return lambda src, dst: by_address.get((src, dst))


def run_batch(scenario: Scenario, out: str | Path | None = None, *, write: bool = True, pcap: bool = False,
              progress: Callable[[float, float, str], None] | None = None, chunk_s: float = 1.0,
              spawn_offsets: bool = True, vehicle_signing_key=SCENARIO_KEY, history: bool = True,
              observe: Callable[["BatchResult"], None] | None = None, host_config: dict | None = None,
              codec: str = "fast") -> BatchResult:
    """Fly `scenario` on the virtual clock; returns the summary (and the run directory if written).

    spawn_offsets=False makes the ground station place each vehicle's local frame from its GPS
    origin/home, as it must for real vehicles, instead of from the scenario's spawn points.
    vehicle_signing_key: the simulated vehicles' key (bytes, or None for unsigned vehicles) when it
    must differ from the ground station's (a mismatched fleet); by default the scenario's.
    history=False keeps the recorder's memory bounded (no per-cycle series on the result).
    observe(result) is called after every chunk_s of virtual time with the run so far (summary
    still empty): what a soak samples. host_config: extra HostConfig fields (e.g. physics_rate_hz).
    codec: every endpoint's MAVLink codec choice (protocol.endpoint.EndpointConfig.codec)."""
    wall0 = time.perf_counter()
    run_dir = make_run_dir(out, scenario.name, now_unix_s=DEFAULT_EPOCH_S) if (write or out) else None
    if run_dir:
        check_free_space(run_dir, scenario, pcap)
    sched = VirtualScheduler()
    # A log that cannot be written (disk full) stops that log and lands the fleet; the summary says so.
    guard = LogGuard(lambda name, exc: station.mission.request_land(sched.time(), f"cannot write {name}: "
                                                                                  f"{exc.strerror or exc}"))
    tlog = guard.wrap("flight.tlog", TlogWriter(run_dir / "flight.tlog"), trim_tlog) if run_dir else None
    pcap_writer = guard.wrap("flight.pcap", PcapWriter(run_dir / "flight.pcap")) if (run_dir and pcap) else None
    recorder = RunRecorder(run_dir, scenario, history=history, guard=guard)
    station = None
    try:
        net = VirtualNetwork(sched, seed=scenario.seed, pcap=pcap_writer, model_factory=_model_factory(scenario))
        spawns = np.column_stack([scenario.spawns, np.zeros(scenario.n)])
        key = scenario.signing.key()
        allow = scenario.signing.allow_unsigned
        host = VehicleHost(HostConfig(count=scenario.n, autopilot=scenario.mission.autopilot, spawn_ned=spawns,
                                      geo_origin=scenario.geo_origin, params=dict(scenario.vehicle_params),
                                      signing_key=key if vehicle_signing_key is SCENARIO_KEY else vehicle_signing_key,
                                      allow_unsigned=allow, components=scenario.mission.components, codec=codec,
                                      **(host_config or {})), sched, DEFAULT_EPOCH_S)
        host.attach_virtual(net, HOST, HOST)
        offsets = {v.sysid: spawns[k] for k, v in enumerate(scenario.vehicles)} if spawn_offsets else None
        fleet = Fleet(sched, scenario.geo_origin, offsets)
        signing = Signing(key, sched, DEFAULT_EPOCH_S, allow) if key is not None else None
        for i in range(scenario.n):  # link id i for vehicle i's connection
            ep = Endpoint(EndpointConfig(scenario.gcs.system_id, scenario.gcs.component_id,
                                         signing=signing.link() if signing else None, codec=codec))
            runner = net.attach(ep, (HOST, layout.gcs_port(i)), tlog=tlog)
            runner.on_messages = fleet.runner_handler(runner)
        station = GroundStation(scenario, sched, fleet, lambda track: track.runner if track else None, recorder)
        if signing is not None:
            station.on_cycle.append(SigningMonitor(signing))
        if run_dir:
            write_resolved_scenario(run_dir, scenario.as_dict())
        setup_s = time.perf_counter() - wall0
        host.start()
        station.start()
        limit_s = (scenario.mission.wait_timeout_s + scenario.mission.takeoff_timeout_s + scenario.duration_s
                   + scenario.mission.land_timeout_s + 5.0)
        so_far = BatchResult({}, run_dir, station, host, net)
        while not station.mission.finished and sched.time() < limit_s:
            sched.run_for(chunk_s)
            if progress is not None:
                progress(sched.time(), limit_s, station.mission.phase)
            if observe is not None:
                observe(so_far)
        station.stop()
        host.stop()
        flush_all(recorder, tlog, pcap_writer)  # a failing last write is in the summary below
        summary = recorder.summary(station, wall_time_s=time.perf_counter() - wall0, clock="virtual",
                                   links=_link_stats(net, scenario))
        summary["signing"] = signing_summary(signing, host.signing)
        summary["ended"] = ended(station.mission, station.membership.flown(station.mission.formation_completed),
                                 log_failed=bool(guard.failures))
        recorder.close()
        for writer in (tlog, pcap_writer):
            if writer is not None:
                writer.close()
        if guard.failures:
            summary["log_errors"] = guard.report()
        if run_dir:
            guard.call("summary.json", write_json, run_dir / "summary.json", summary)
        return BatchResult(summary, run_dir, station, host, net, setup_s)
    finally:
        recorder.close()
        for writer in (tlog, pcap_writer):
            if writer is not None:
                writer.close()


def _link_stats(net: VirtualNetwork, scenario: Scenario) -> dict:
    """Per direction, summed over the vehicles: sent, received, lost, duplicated, mean latency."""
    out = {}
    for direction, pick in (("uplink", lambda i: ((HOST, layout.gcs_port(i)), (HOST, layout.vehicle_port(i)))),
                            ("downlink", lambda i: ((HOST, layout.vehicle_port(i)), (HOST, layout.gcs_port(i))))):
        total = {"sent": 0, "received": 0, "lost": 0, "duplicated": 0}
        delay_sum, delivered = 0.0, 0
        for i in range(scenario.n):
            path = net.paths.get(pick(i))
            if path is None:
                continue
            st = path.stats
            total["sent"] += st.sent
            total["received"] += st.delivered
            total["lost"] += st.lost
            total["duplicated"] += st.duplicated
            delay_sum += st.delay_sum_s
            delivered += st.delivered
        total["mean_latency_ms"] = round(delay_sum / delivered * 1e3, 3) if delivered else 0.0
        out[direction] = total
    return out
