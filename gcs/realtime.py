"""The ground station in real time: asyncio UDP/TCP links to vehicles that are already up
(simulated by vehicle-sim, PX4/ArduPilot SITL, or real), the mission, logs, and hooks for a
dashboard. Shared by `gcs` and `formation run`.

Links: by default vehicle i is expected on the PX4 layout's ground-station port (udpin on 14540+i).
One connection string for all vehicles means a shared link (e.g. udpin:0.0.0.0:14550); one per
vehicle, in sysid order, otherwise. The scenario's fault models are applied at the ground station:
uplink on what it sends, downlink on what it receives. With the scenario's `[signing]` every link
signs (link id k for the k-th connection) and verifies; one timestamp source serves them all.

Distributed mode ([architecture] mode = "distributed"): the companions on board fly the law; the
ground station also opens its mesh radio (`mesh`, default bound on 127.0.0.1:26001 sending to the
mesh relay on 26000, protocol/layout.py) and supervises through it (gcs/supervisor.py: upload,
start, stop; a ground station restarted mid-flight finds the fleet flying our formation and resumes).
"""
from __future__ import annotations

import asyncio
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable

from protocol import eventloop, layout
from protocol.faults import build_link, link_rng
from protocol.runner import PathStats
from protocol.udp import TCP_RECONNECT_S, open_link

from .fleet import Fleet
from .scenario import Scenario
from .session import RunSession
from .station import GroundStation
from .supervisor import Supervisor
from .terminal import Terminal

FLUSH_EVERY_S = 1.0  # the logs go to the OS about once a second: a crash or kill -9 then loses at most that
# The first of these lands the fleet, a second stops at once. SIGHUP: the terminal was closed (one
# hang-up may arrive as several SIGHUPs: gcs/terminal.py).
LANDING_SIGNALS = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "hang-up, SIGHUP"}


def default_mesh_connection(host: str = "127.0.0.1") -> str:
    """The ground station's mesh radio: bound on GCS_MESH_PORT, sending to the mesh relay."""
    return f"udpout:{host}:{layout.MESH_RELAY_PORT}?bind={host}:{layout.GCS_MESH_PORT}"


def default_connections(scenario: Scenario, host: str = "0.0.0.0") -> list[str]:
    out = []
    for i, v in enumerate(scenario.vehicles):
        out.append(v.connect or f"udpin:{host}:{layout.gcs_port(i)}")
    return out


class RealtimeRun:
    """Open links, fly the mission, close everything and write the summary (also on Ctrl-C/errors).
    The run's logs, station and summary are its RunSession's (gcs/session.py); this adds the
    asyncio links, the signals and the terminal."""

    def __init__(self, scenario: Scenario, connections: list[str], run_dir: Path | None, *, pcap: bool = False,
                 spawn_offsets: bool = True, mesh: str | None = None) -> None:
        """mesh: distributed mode's mesh connection (default `default_mesh_connection()`); ignored
        in centralized mode."""
        if len(connections) not in (1, scenario.n):
            raise ValueError(f"give one connection for all vehicles or one per vehicle ({scenario.n}), "
                             f"got {len(connections)}")
        self.scenario = scenario
        self.connections = connections
        self.run_dir = run_dir
        self.pcap = pcap
        self.spawn_offsets = spawn_offsets
        self.links = []
        self.mesh = mesh
        self.mesh_link = None
        self.supervisor: Supervisor | None = None
        self.session: RunSession | None = None
        self.signals: list[str] = []  # "sigint"/"sigterm"/"sighup", in the order received
        self.terminal: Terminal | None = None
        self._finished: asyncio.Event | None = None
        self.on_cycle: list[Callable] = []

    @property
    def station(self) -> GroundStation | None:
        return self.session.station if self.session is not None else None

    @property
    def error(self) -> str | None:
        """The traceback of an unexpected exception, if the run ended with one."""
        return self.session.error if self.session is not None else None

    async def run(self) -> dict:
        """Fly; returns the summary (also written as summary.json), whose "ended" says how the run
        ended (gcs/outcome.py: completed only if the formation was flown; `self.error` holds the
        traceback of an unexpected exception)."""
        loop = asyncio.get_running_loop()
        s = self.scenario
        self.terminal = Terminal()  # what a hang-up could take away
        session = self.session = RunSession(s, self.run_dir, clock="real-time", pcap=self.pcap, history=False,
                                            flush_every_s=FLUSH_EVERY_S, say=_say)
        offsets = ({v.sysid: [*v.spawn_ne_m, 0.0] for v in s.vehicles} if self.spawn_offsets else None)
        fleet = Fleet(loop, s.geo_origin, offsets)
        finished = self._finished = asyncio.Event()
        session.on_stop = finished.set
        previous_handler = loop.get_exception_handler()
        loop.set_exception_handler(self._loop_exception)
        try:
            session.begin(loop, time.time() - loop.time())
            run_start = loop.time()
            shared = len(self.connections) == 1 and s.n > 1
            for k, conn in enumerate(self.connections):
                sysid = s.vehicles[k].sysid
                cfg = s.link_config(sysid) if not shared else s.links.get("default", {})
                uplink, downlink = build_link(cfg, f"links (vehicle {sysid})")
                has_faults = bool(cfg)
                link = await open_link(conn, session.endpoint(), None, tlog=session.tlog, pcap=session.pcap,
                                       run_start_s=run_start,
                                       faults_out=uplink if has_faults else None,
                                       faults_in=downlink if has_faults else None,
                                       rng=link_rng(s.seed, f"gcs-link-{k}", "both") if has_faults else None)
                link.runner.on_messages = fleet.runner_handler(link.runner)
                self.links.append(link)
                if link.connect_error is not None:
                    print(f"gcs: {conn}: {link.connect_error.strerror or link.connect_error}; retrying every "
                          f"{TCP_RECONNECT_S:g} s", file=sys.stderr, flush=True)
            if s.architecture.distributed:
                self.supervisor = Supervisor(s, loop, time.time() - loop.time())
                self.mesh_link = await open_link(self.mesh or default_mesh_connection(), session.endpoint(), None,
                                                 tlog=session.tlog, pcap=session.pcap, run_start_s=run_start)
                self.supervisor.bind(self.mesh_link.runner)
            station = session.make_station(loop, fleet, lambda track: track.runner if track else None, self.on_cycle,
                                           supervisor=self.supervisor)
            station.on_cycle.append(lambda st, now: st.mission.finished and finished.set())
            for sig in eventloop.stop_signals(LANDING_SIGNALS):  # not SIGHUP under nohup
                loop.add_signal_handler(sig, self._interrupt, sig)
            eventloop.freeze_heap()
            station.start()
            await finished.wait()
        except Exception:
            session.error = traceback.format_exc()
            raise
        finally:
            for sig in LANDING_SIGNALS:
                try:
                    loop.remove_signal_handler(sig)
                except (ValueError, RuntimeError):
                    pass
            loop.set_exception_handler(previous_handler)
            summary = session.finish(self, signals=self.signals, close_links=self._close_links)
        return summary

    # LinkCounters (gcs/session.py): what the summary's `links` counts.
    def path_stats(self) -> Iterable[tuple[PathStats, PathStats]]:
        return [(link.out_path.stats, link.in_path.stats) for link in self.links]

    def lost_by_sequence(self) -> int:
        """What the vehicles' own sequence numbers say was lost on the way to us (any cause)."""
        return sum(p.lost for link in self.links for p in link.endpoint.peers.values())

    def _close_links(self) -> None:
        for link in self.links:
            link.close()
        if self.mesh_link is not None:
            self.mesh_link.close()

    def _loop_exception(self, loop, context: dict) -> None:
        """An exception in a callback (the station's cycle, a datagram handler) would otherwise be
        logged by asyncio and the run would hang without its cycle: end the run instead."""
        exc = context.get("exception")
        if exc is None:
            loop.default_exception_handler(context)
            return
        self.session.error = "".join(traceback.format_exception(exc))
        self._finished.set()

    def _interrupt(self, sig: int) -> None:
        """First SIGINT/SIGTERM/SIGHUP: land the fleet. Second: stop now (logs are still closed properly)."""
        if sig == signal.SIGHUP and self.terminal is not None and not self.terminal.on_sighup():
            return  # an echo of the hang-up already landing the fleet (from the shell, then the kernel)
        self.signals.append(signal.Signals(sig).name.lower())
        now = asyncio.get_running_loop().time()
        station = self.station
        if len(self.signals) == 1 and station is not None and not station.mission.finished:
            station.mission.request_land(now, f"interrupted ({LANDING_SIGNALS[sig]}): landing; "
                                              f"again to stop at once")
        else:
            self._finished.set()


def _say(text: str) -> None:
    print(f"gcs: {text}", file=sys.stderr, flush=True)
