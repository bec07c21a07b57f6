"""The ground station in real time: asyncio UDP/TCP links to vehicles that are already up
(simulated by vehicle-sim, PX4/ArduPilot SITL, or real), the mission, logs, and hooks for a
dashboard. Shared by `gcs` and `formation run`.

Links: by default vehicle i is expected on the PX4 layout's ground-station port (udpin on 14540+i).
One connection string for all vehicles means a shared link (e.g. udpin:0.0.0.0:14550); one per
vehicle, in sysid order, otherwise. The scenario's fault models are applied at the ground station:
uplink on what it sends, downlink on what it receives. With the scenario's `[signing]` every link
signs (link id k for the k-th connection) and verifies; one timestamp source serves them all.
"""
from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path
from typing import Callable

from protocol import eventloop, layout
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import build_link, link_rng
from protocol.recording import PcapWriter, TlogWriter
from protocol.signing import Signing
from protocol.udp import open_link

from .fleet import Fleet
from .runlog import RunRecorder, write_json
from .rundir import write_resolved_scenario
from .scenario import Scenario
from .signing_report import SigningMonitor, signing_summary
from .station import GroundStation

GCS_SYSID, GCS_COMPID = 255, 190


def default_connections(scenario: Scenario, host: str = "0.0.0.0") -> list[str]:
    out = []
    for i, v in enumerate(scenario.vehicles):
        out.append(v.connect or f"udpin:{host}:{layout.gcs_port(i)}")
    return out


class RealtimeRun:
    """Open links, fly the mission, close everything and write the summary (also on Ctrl-C/errors)."""

    def __init__(self, scenario: Scenario, connections: list[str], run_dir: Path | None, *, pcap: bool = False,
                 spawn_offsets: bool = True) -> None:
        if len(connections) not in (1, scenario.n):
            raise ValueError(f"give one connection for all vehicles or one per vehicle ({scenario.n}), "
                             f"got {len(connections)}")
        self.scenario = scenario
        self.connections = connections
        self.run_dir = run_dir
        self.pcap = pcap
        self.spawn_offsets = spawn_offsets
        self.links = []
        self.signing: Signing | None = None
        self.station: GroundStation | None = None
        self.interrupts = 0
        self.on_cycle: list[Callable] = []

    async def run(self) -> dict:
        loop = asyncio.get_running_loop()
        s = self.scenario
        wall0 = time.perf_counter()
        tlog = TlogWriter(self.run_dir / "flight.tlog") if self.run_dir else None
        pcap = PcapWriter(self.run_dir / "flight.pcap") if (self.run_dir and self.pcap) else None
        recorder = RunRecorder(self.run_dir, s)
        offsets = ({v.sysid: [*v.spawn_ne_m, 0.0] for v in s.vehicles} if self.spawn_offsets else None)
        fleet = Fleet(loop, s.geo_origin, offsets)
        finished = asyncio.Event()
        summary: dict = {}
        try:
            if self.run_dir:
                write_resolved_scenario(self.run_dir, s.as_dict())
            run_start = loop.time()
            key = s.signing.key()
            if key is not None:
                self.signing = Signing(key, loop, time.time() - loop.time(), s.signing.allow_unsigned)
            shared = len(self.connections) == 1 and s.n > 1
            for k, conn in enumerate(self.connections):
                sysid = s.vehicles[k].sysid
                cfg = s.link_config(sysid) if not shared else s.links.get("default", {})
                uplink, downlink = build_link(cfg, f"links (vehicle {sysid})")
                has_faults = bool(cfg)
                endpoint = Endpoint(EndpointConfig(GCS_SYSID, GCS_COMPID,
                                                   signing=self.signing.link() if self.signing else None))
                link = await open_link(conn, endpoint, None, tlog=tlog, pcap=pcap, run_start_s=run_start,
                                       faults_out=uplink if has_faults else None,
                                       faults_in=downlink if has_faults else None,
                                       rng=link_rng(s.seed, f"gcs-link-{k}", "both") if has_faults else None)
                link.runner.on_messages = fleet.runner_handler(link.runner)
                self.links.append(link)
            station = GroundStation(s, loop, fleet, lambda track: track.runner if track else None, recorder)
            self.station = station
            if self.signing is not None:
                station.on_cycle.append(SigningMonitor(self.signing))
            station.on_cycle.extend(self.on_cycle)
            station.on_cycle.append(lambda st, now: st.mission.finished and finished.set())
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self._interrupt, finished)
            eventloop.freeze_heap()
            station.start()
            await finished.wait()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.remove_signal_handler(sig)
                except (ValueError, RuntimeError):
                    pass
            if self.station is not None:
                self.station.stop()
                summary = recorder.summary(self.station, wall_time_s=time.perf_counter() - wall0, clock="real-time",
                                           links=self._link_stats())
                summary["signing"] = signing_summary(self.signing)
                if self.interrupts:
                    summary["interrupted"] = self.interrupts
            for link in self.links:
                link.close()
            recorder.close()
            if tlog is not None:
                tlog.close()
            if pcap is not None:
                pcap.close()
            if self.run_dir and summary:
                write_json(self.run_dir / "summary.json", summary)
        return summary

    def _interrupt(self, finished: asyncio.Event) -> None:
        """First Ctrl-C: land the fleet. Second: stop now (logs are still closed properly)."""
        self.interrupts += 1
        now = asyncio.get_running_loop().time()
        if self.interrupts == 1 and self.station is not None and not self.station.mission.finished:
            self.station.mission.request_land(now, "interrupted (Ctrl-C): landing; Ctrl-C again to stop at once")
        else:
            finished.set()

    def _link_stats(self) -> dict:
        up = {"sent": 0, "received": 0, "lost": 0, "duplicated": 0}
        down = dict(up)
        delays = {"up": [0.0, 0], "down": [0.0, 0]}
        for link in self.links:
            for total, stats, key in ((up, link.out_path.stats, "up"), (down, link.in_path.stats, "down")):
                total["sent"] += stats.sent
                total["received"] += stats.delivered
                total["lost"] += stats.lost
                total["duplicated"] += stats.duplicated
                delays[key][0] += stats.delay_sum_s
                delays[key][1] += stats.delivered
        for total, key in ((up, "up"), (down, "down")):
            s, n = delays[key]
            total["mean_latency_ms"] = round(s / n * 1e3, 3) if n else 0.0
        # What the vehicles' own sequence numbers say was lost on the way to us (any cause).
        seq_lost = sum(p.lost for link in self.links for p in link.endpoint.peers.values())
        down["lost_by_sequence"] = seq_lost
        return {"uplink": up, "downlink": down}
