"""The onboard side of distributed flight, hosted beside the simulated vehicles: one formation
companion per vehicle (gcs/companion.py) and the mesh relay (protocol/mesh.py).

`OnboardFleet.virtual(...)` puts them on the in-memory network of a batch run: companion i at
(HOST, companion_port(i)) talking to its autopilot's onboard link at (HOST, onboard_port(i)) (the
vehicle's own MAVLink instance for it: vehicle_sim HostConfig.onboard_links), and at
(HOST, mesh_port(i)) on the mesh, whose relay sits at (HOST, MESH_RELAY_PORT). Each companion logs
both of its links (what it heard and what it sent) to companions/<sysid>.tlog in the run directory.
`await OnboardFleet.realtime(...)` does the same over real UDP on the running asyncio loop (what
tools/onboard_host.py runs beside the simulated vehicles): companion i's autopilot link bound on
127.0.0.1:companion_port(i) sending to its autopilot's onboard port, its mesh link bound on
127.0.0.1:mesh_port(i) sending to the mesh relay process (tools/mesh_relay.py); the relay itself
is its own process there. `open_companion(...)` is one companion on any two connection strings
(`formation companion`, tools/companion.py).
This wiring lives in tools/ because it joins a gcs/ component to a vehicle_sim/ host's network.
"""
from __future__ import annotations

import asyncio
import time
from pathlib import Path

from gcs.companion import FormationCompanion
from gcs.scenario import Scenario
from protocol import layout
from protocol.faults import build_link, link_rng
from protocol.mesh import MeshRelay, attach_virtual
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.recording import TlogWriter
from protocol.udp import MavlinkLink, open_link

HOST = "127.0.0.1"


def autopilot_connection(index: int, vehicle_port: int | None = None, host: str = HOST,
                         companion_port: int | None = None) -> str:
    """Companion `index`'s link to its autopilot: bound on companion_port(index) (or `companion_port`),
    to the vehicle's onboard link (default onboard_port(index); `vehicle_port` for another port)."""
    port = layout.onboard_port(index) if vehicle_port is None else vehicle_port
    local = layout.companion_port(index) if companion_port is None else companion_port
    return f"udpout:{host}:{port}?bind={host}:{local}"


def mesh_connection(index: int, relay: tuple[str, int] = (HOST, layout.MESH_RELAY_PORT), host: str = HOST,
                    mesh_port: int | None = None) -> str:
    """Companion `index`'s mesh radio: bound on mesh_port(index) (or `mesh_port`), sending to the relay."""
    local = layout.mesh_port(index) if mesh_port is None else mesh_port
    return f"udpout:{relay[0]}:{relay[1]}?bind={host}:{local}"


async def open_companion(sysid: int, autopilot: str, mesh: str, *, tlog: TlogWriter | None = None,
                         local_link: dict | None = None, seed: int = 0, codec: str = "fast",
                         run_start_s: float | None = None) -> tuple[FormationCompanion, list[MavlinkLink]]:
    """One companion on the running asyncio loop, its two links open (connection strings,
    protocol/connstr.py) and bound to it. local_link: the autopilot link's fault models
    (architecture.local_link; uplink = companion -> autopilot), drawn from `seed`."""
    loop = asyncio.get_running_loop()
    companion = FormationCompanion(sysid, loop, time.time() - loop.time(), codec=codec)
    faults = {}
    if local_link:
        uplink, downlink = build_link(local_link, "architecture.local_link")
        faults = {"faults_out": uplink, "faults_in": downlink, "rng": link_rng(seed, f"local-link-{sysid}", "both")}
    links: list[MavlinkLink] = []
    try:
        links.append(await open_link(autopilot, companion.autopilot_endpoint, tlog=tlog, run_start_s=run_start_s,
                                     **faults))
        links.append(await open_link(mesh, companion.mesh_endpoint, tlog=tlog, run_start_s=run_start_s))
    except BaseException:
        for link in links:
            link.close()
        raise
    companion.bind(links[0].runner, links[1].runner)
    return companion, links


class OnboardFleet:
    def __init__(self, companions: list[FormationCompanion], relay: MeshRelay | None, tlogs: list,
                 links: list | None = None) -> None:
        self.companions = companions
        self.relay = relay
        self.tlogs = tlogs
        self.links = links or []  # real time: the companions' sockets

    @classmethod
    def virtual(cls, scenario: Scenario, scheduler, network: VirtualNetwork, run_dir: Path | None,
                codec: str = "fast", epoch_unix_s: float = DEFAULT_EPOCH_S) -> "OnboardFleet":
        relay = MeshRelay(scenario.mesh, scenario.geo_origin, scenario.seed)
        attach_virtual(network, relay, (HOST, layout.MESH_RELAY_PORT))
        companions, tlogs = [], []
        if run_dir:
            (run_dir / "companions").mkdir(exist_ok=True)
        for i, vehicle in enumerate(scenario.vehicles):
            companion = FormationCompanion(vehicle.sysid, scheduler, epoch_unix_s, codec=codec)
            tlog = TlogWriter(run_dir / "companions" / f"{vehicle.sysid}.tlog") if run_dir else None
            companion.autopilot_endpoint.add_remote((HOST, layout.onboard_port(i)))
            companion.mesh_endpoint.add_remote((HOST, layout.MESH_RELAY_PORT))
            autopilot = network.attach(companion.autopilot_endpoint, (HOST, layout.companion_port(i)), tlog=tlog)
            mesh = network.attach(companion.mesh_endpoint, (HOST, layout.mesh_port(i)), tlog=tlog)
            companion.bind(autopilot, mesh)
            companions.append(companion)
            tlogs.append(tlog)
        return cls(companions, relay, tlogs)

    @classmethod
    async def realtime(cls, indices, log_dir: Path | None, *, vehicle_ports=None, companion_ports=None,
                       mesh_ports=None, host: str = HOST, relay: tuple[str, int] = (HOST, layout.MESH_RELAY_PORT),
                       local_link: dict | None = None, seed: int = 0, codec: str = "fast") -> "OnboardFleet":
        """Companions for fleet indices `indices` (sysid = index + 1) on the running asyncio loop:
        each bound on companion_ports[k] (default companion_port(i)) talking to its autopilot's
        onboard link at vehicle_ports[k] (default onboard_port(i)), and on mesh_ports[k] (default
        mesh_port(i)) talking to the relay; tlogs in log_dir/<sysid>.tlog. A port that cannot be
        bound raises OSError (nothing left open)."""
        run_start_s = asyncio.get_running_loop().time()
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
        fleet = cls([], None, [])
        try:
            for k, index in enumerate(indices):
                sysid = layout.system_id(index)
                tlog = TlogWriter(Path(log_dir) / f"{sysid}.tlog") if log_dir is not None else None
                fleet.tlogs.append(tlog)
                vport = vehicle_ports[k] if vehicle_ports is not None else None
                cport = companion_ports[k] if companion_ports is not None else None
                mport = mesh_ports[k] if mesh_ports is not None else None
                companion, links = await open_companion(
                    sysid, autopilot_connection(index, vport, host, cport), mesh_connection(index, relay, host, mport),
                    tlog=tlog, local_link=local_link, seed=seed, codec=codec, run_start_s=run_start_s)
                fleet.companions.append(companion)
                fleet.links += links
        except BaseException:
            fleet.close()
            raise
        return fleet

    def flush(self) -> None:
        for tlog in self.tlogs:
            if tlog is not None:
                tlog.flush()

    def close(self) -> None:
        for companion in self.companions:
            companion.close()
        for link in self.links:
            link.close()
        self.links = []
        for tlog in self.tlogs:
            if tlog is not None:
                tlog.close()

    def as_dict(self) -> dict:
        """The onboard side's account for summary.json's `distributed`."""
        out = {"companions_onboard": [c.as_dict() for c in self.companions]}
        if self.relay is not None:
            out["mesh_relay"] = self.relay.as_dict()
        return out
