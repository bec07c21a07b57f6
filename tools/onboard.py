"""The onboard side of distributed flight, hosted beside the simulated vehicles: one formation
companion per vehicle (gcs/companion.py) and the mesh relay (protocol/mesh.py).

`OnboardFleet.virtual(...)` puts them on the in-memory network of a batch run: companion i at
(HOST, companion_port(i)) talking to its autopilot at (HOST, vehicle_port(i)), and at
(HOST, mesh_port(i)) on the mesh, whose relay sits at (HOST, MESH_RELAY_PORT). Each companion logs
both of its links (what it heard and what it sent) to companions/<sysid>.tlog in the run directory.
This wiring lives in tools/ because it joins a gcs/ component to a vehicle_sim/ host's network.
"""
from __future__ import annotations

from pathlib import Path

from gcs.companion import FormationCompanion
from gcs.scenario import Scenario
from protocol import layout
from protocol.mesh import MeshRelay, attach_virtual
from protocol.netsim import DEFAULT_EPOCH_S, VirtualNetwork
from protocol.recording import TlogWriter

HOST = "127.0.0.1"


class OnboardFleet:
    def __init__(self, companions: list[FormationCompanion], relay: MeshRelay | None, tlogs: list) -> None:
        self.companions = companions
        self.relay = relay
        self.tlogs = tlogs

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
            companion.autopilot_endpoint.add_remote((HOST, layout.vehicle_port(i)))
            companion.mesh_endpoint.add_remote((HOST, layout.MESH_RELAY_PORT))
            autopilot = network.attach(companion.autopilot_endpoint, (HOST, layout.companion_port(i)), tlog=tlog)
            mesh = network.attach(companion.mesh_endpoint, (HOST, layout.mesh_port(i)), tlog=tlog)
            companion.bind(autopilot, mesh)
            companions.append(companion)
            tlogs.append(tlog)
        return cls(companions, relay, tlogs)

    def close(self) -> None:
        for companion in self.companions:
            companion.close()
        for tlog in self.tlogs:
            if tlog is not None:
                tlog.close()

    def as_dict(self) -> dict:
        """The onboard side's account for summary.json's `distributed`."""
        out = {"companions_onboard": [c.as_dict() for c in self.companions]}
        if self.relay is not None:
            out["mesh_relay"] = self.relay.as_dict()
        return out
