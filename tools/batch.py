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
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from gcs.fleet import Fleet
from gcs.rundir import make_run_dir
from gcs.scenario import Scenario
from gcs.session import RunSession
from gcs.station import GroundStation
from gcs.supervisor import Supervisor
from protocol import layout
from protocol.clock import VirtualScheduler
from protocol.faults import Ideal, build_link
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.runner import PathStats
from tools.onboard import OnboardFleet
from vehicle_sim.host import HostConfig, VehicleHost

HOST = "127.0.0.1"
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
    onboard: "OnboardFleet | None" = None
    """Distributed mode: the companions and the mesh relay."""


def _model_factory(scenario: Scenario):
    """Fault models per directed link, from links.default + links.vehicle.<sysid>; in distributed
    mode also each companion's link to its autopilot (architecture.local_link; uplink = companion ->
    autopilot). The mesh's paths to and from the relay are ideal: the relay applies the mesh's models."""
    by_address = {}

    def put(a, b, config, where):
        uplink, downlink = build_link(config, where)
        # An ideal link needs no model at all: the path then skips the per-datagram model call.
        by_address[(a, b)] = None if isinstance(uplink, Ideal) else uplink
        by_address[(b, a)] = None if isinstance(downlink, Ideal) else downlink

    for i, v in enumerate(scenario.vehicles):
        put((HOST, layout.gcs_port(i)), (HOST, layout.vehicle_port(i)), scenario.link_config(v.sysid),
            f"links (vehicle {v.sysid})")
        if scenario.architecture.distributed:
            put((HOST, layout.companion_port(i)), (HOST, layout.onboard_port(i)), scenario.architecture.local_link,
                "architecture.local_link")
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
    codec: every endpoint's MAVLink codec choice (protocol.endpoint.EndpointConfig.codec).

    An exception in flight still closes the logs and writes summary.json (ended "error"), then
    propagates. The logs, signing, station and summary are the RunSession's (gcs/session.py)."""
    wall0 = time.perf_counter()
    run_dir = make_run_dir(out, scenario.name, now_unix_s=DEFAULT_EPOCH_S) if (write or out) else None
    session = RunSession(scenario, run_dir, clock="virtual", pcap=pcap, history=history, wall_start_s=wall0)
    sched = VirtualScheduler()
    host = links = onboard = None
    try:
        net = VirtualNetwork(sched, seed=scenario.seed, pcap=session.pcap, model_factory=_model_factory(scenario))
        links = _NetworkLinks(net, scenario.n)
        spawns = np.column_stack([scenario.spawns, np.zeros(scenario.n)])
        key = scenario.signing.key()
        host = VehicleHost(HostConfig(count=scenario.n, autopilot=scenario.mission.autopilot, spawn_ned=spawns,
                                      geo_origin=scenario.geo_origin, params=dict(scenario.vehicle_params),
                                      signing_key=key if vehicle_signing_key is SCENARIO_KEY else vehicle_signing_key,
                                      allow_unsigned=scenario.signing.allow_unsigned,
                                      components=scenario.mission.components, codec=codec,
                                      clock_spread_s=scenario.mission.clock_spread_s,
                                      clock_drift_ppm=scenario.mission.clock_drift_ppm, clock_seed=scenario.seed,
                                      onboard_links=scenario.architecture.distributed,  # the companions' own links
                                      **(host_config or {})), sched, DEFAULT_EPOCH_S)
        host.attach_virtual(net, HOST, HOST)
        offsets = {v.sysid: spawns[k] for k, v in enumerate(scenario.vehicles)} if spawn_offsets else None
        fleet = Fleet(sched, scenario.geo_origin, offsets)
        session.begin(sched, DEFAULT_EPOCH_S)  # the ground station's own timestamp source and link ids
        for i in range(scenario.n):  # link id i for vehicle i's connection
            runner = net.attach(session.endpoint(codec), (HOST, layout.gcs_port(i)), tlog=session.tlog)
            runner.on_messages = fleet.runner_handler(runner)
        supervisor = None
        if scenario.architecture.distributed:
            onboard = OnboardFleet.virtual(scenario, sched, net, run_dir, codec)
            supervisor = Supervisor(scenario, sched, DEFAULT_EPOCH_S)
            gcs_mesh = session.endpoint(codec)
            gcs_mesh.add_remote((HOST, layout.MESH_RELAY_PORT))
            supervisor.bind(net.attach(gcs_mesh, (HOST, layout.GCS_MESH_PORT), tlog=session.tlog))
        station = session.make_station(sched, fleet, lambda track: track.runner if track else None,
                                       supervisor=supervisor)
        setup_s = time.perf_counter() - wall0
        host.start()
        station.start()
        limit_s = (scenario.mission.wait_timeout_s + scenario.mission.takeoff_timeout_s + scenario.duration_s
                   + scenario.mission.land_timeout_s + 5.0)
        so_far = BatchResult({}, run_dir, station, host, net, onboard=onboard)
        while not station.mission.finished and sched.time() < limit_s:
            sched.run_for(chunk_s)
            if progress is not None:
                progress(sched.time(), limit_s, station.mission.phase)
            if observe is not None:
                observe(so_far)
        host.stop()  # the station stops in session.finish
    except BaseException:
        session.error = traceback.format_exc()
        session.finish(links, vehicles_signing=host.signing if host is not None else None)
        if onboard is not None:
            onboard.close()
        raise
    summary = session.finish(links, vehicles_signing=host.signing,
                             extra=(lambda s: s.setdefault("distributed", {}).update(onboard.as_dict()))
                             if onboard is not None else None)
    if onboard is not None:
        onboard.close()
    if session.error:  # the summary could not be built: as an exception in flight
        raise RuntimeError(f"the run's summary could not be built:\n{session.error}")
    return BatchResult(summary, run_dir, station, host, net, setup_s, onboard)


class _NetworkLinks:
    """LinkCounters (gcs/session.py) of the in-memory network: vehicle i's two directed paths."""

    def __init__(self, net: VirtualNetwork, n: int) -> None:
        self.net, self.n = net, n

    def path_stats(self) -> Iterable[tuple[PathStats | None, PathStats | None]]:
        out = []
        for i in range(self.n):
            gcs_addr, veh_addr = (HOST, layout.gcs_port(i)), (HOST, layout.vehicle_port(i))
            up, down = self.net.paths.get((gcs_addr, veh_addr)), self.net.paths.get((veh_addr, gcs_addr))
            out.append((up.stats if up is not None else None, down.stats if down is not None else None))
        return out

    def lost_by_sequence(self) -> None:
        return None  # batch summaries leave it out: the downlink's `lost` is what the fault models dropped
