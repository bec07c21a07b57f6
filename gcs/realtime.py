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
import math
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Callable

from protocol import eventloop, layout
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import build_link, link_rng
from protocol.recording import PcapWriter, TlogWriter, trim_tlog
from protocol.atomicfile import write_json
from protocol.signing import Signing
from protocol.udp import TCP_RECONNECT_S, open_link

from .fleet import Fleet
from .logguard import LogGuard, flush_all
from .outcome import ended
from .runlog import RunRecorder
from .rundir import check_free_space, write_resolved_scenario
from .scenario import Scenario
from .signing_report import SigningMonitor, signing_summary
from .station import GroundStation
from .terminal import Terminal

GCS_SYSID, GCS_COMPID = 255, 190  # the defaults (scenario [gcs] system_id / component_id)
FLUSH_EVERY_S = 1.0
# The first of these lands the fleet, a second stops at once. SIGHUP: the terminal was closed (one
# hang-up may arrive as several SIGHUPs: gcs/terminal.py).
LANDING_SIGNALS = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM", signal.SIGHUP: "hang-up, SIGHUP"}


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
        self.signals: list[str] = []  # "sigint"/"sigterm"/"sighup", in the order received
        self.terminal: Terminal | None = None
        self.error: str | None = None  # traceback of an unexpected exception
        self.guard: LogGuard | None = None
        self._finished: asyncio.Event | None = None
        self.on_cycle: list[Callable] = []

    async def run(self) -> dict:
        """Fly; returns the summary (also written as summary.json), whose "ended" says how the run
        ended (gcs/outcome.py: completed only if the formation was flown; `self.error` holds the
        traceback of an unexpected exception)."""
        loop = asyncio.get_running_loop()
        s = self.scenario
        wall0 = time.perf_counter()
        self.terminal = Terminal()  # what a hang-up could take away
        if self.run_dir:
            check_free_space(self.run_dir, s, self.pcap)  # before any link opens, so before any arming
        guard = self.guard = LogGuard(self._log_failed)
        tlog = (guard.wrap("flight.tlog", TlogWriter(self.run_dir / "flight.tlog"), trim_tlog)
                if self.run_dir else None)
        pcap = (guard.wrap("flight.pcap", PcapWriter(self.run_dir / "flight.pcap"))
                if (self.run_dir and self.pcap) else None)
        recorder = RunRecorder(self.run_dir, s, history=False, guard=guard)
        offsets = ({v.sysid: [*v.spawn_ne_m, 0.0] for v in s.vehicles} if self.spawn_offsets else None)
        fleet = Fleet(loop, s.geo_origin, offsets)
        finished = self._finished = asyncio.Event()
        summary: dict = {}
        previous_handler = loop.get_exception_handler()
        loop.set_exception_handler(self._loop_exception)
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
                endpoint = Endpoint(EndpointConfig(s.gcs.system_id, s.gcs.component_id,
                                                   signing=self.signing.link() if self.signing else None))
                link = await open_link(conn, endpoint, None, tlog=tlog, pcap=pcap, run_start_s=run_start,
                                       faults_out=uplink if has_faults else None,
                                       faults_in=downlink if has_faults else None,
                                       rng=link_rng(s.seed, f"gcs-link-{k}", "both") if has_faults else None)
                link.runner.on_messages = fleet.runner_handler(link.runner)
                self.links.append(link)
                if link.connect_error is not None:
                    print(f"gcs: {conn}: {link.connect_error.strerror or link.connect_error}; retrying every "
                          f"{TCP_RECONNECT_S:g} s", file=sys.stderr, flush=True)
            station = GroundStation(s, loop, fleet, lambda track: track.runner if track else None, recorder)
            self.station = station
            if self.signing is not None:
                station.on_cycle.append(SigningMonitor(self.signing))
            station.on_cycle.extend(self.on_cycle)
            station.on_cycle.append(self._flusher(recorder, tlog, pcap))
            station.on_cycle.append(lambda st, now: st.mission.finished and finished.set())
            for sig in eventloop.stop_signals(LANDING_SIGNALS):  # not SIGHUP under nohup
                loop.add_signal_handler(sig, self._interrupt, sig)
            eventloop.freeze_heap()
            station.start()
            await finished.wait()
        except Exception:
            self.error = traceback.format_exc()
            raise
        finally:
            for sig in LANDING_SIGNALS:
                try:
                    loop.remove_signal_handler(sig)
                except (ValueError, RuntimeError):
                    pass
            loop.set_exception_handler(previous_handler)
            if self.station is not None:
                self.station.stop()
                flush_all(recorder, tlog, pcap)  # a failing last write is in the summary below
                try:
                    summary = recorder.summary(self.station, wall_time_s=time.perf_counter() - wall0,
                                               clock="real-time", links=self._link_stats())
                    summary["signing"] = signing_summary(self.signing)
                except Exception:  # a broken summary must not keep the logs from closing
                    self.error = self.error or traceback.format_exc()
                    summary = {"scenario": s.name}
                summary["ended"] = self._ended()
                if self.interrupts:
                    summary["interrupted"] = self.interrupts
                if guard.failures:
                    summary["log_errors"] = guard.report()
                if self.error:
                    summary["error"] = self.error.strip().splitlines()[-1]
            for link in self.links:
                link.close()
            recorder.close()
            for writer in (tlog, pcap):
                if writer is not None:
                    writer.close()
            if self.run_dir and summary:
                guard.call("summary.json", write_json, self.run_dir / "summary.json", summary)
                if guard.failed("summary.json"):
                    summary.setdefault("log_errors", guard.report())
        return summary

    def _ended(self) -> str:
        station = self.station
        flown = station.membership.flown(station.mission.formation_completed)
        return ended(station.mission, flown, error=bool(self.error),
                     log_failed=self.guard is not None and bool(self.guard.failures), signals=self.signals)

    def _flusher(self, *writers):
        """Hand the logs to the OS about once a second: a crash or kill -9 then loses at most that."""
        state = {"last": -math.inf}

        def flush(station, now: float) -> None:
            if now - state["last"] >= FLUSH_EVERY_S:
                state["last"] = now
                for w in writers:
                    if w is not None:
                        w.flush()
        return flush

    def _log_failed(self, name: str, exc: OSError) -> None:
        """A log cannot be written (disk full?): say so once, plainly, and land the fleet."""
        where = self.run_dir / name if self.run_dir else name
        print(f"gcs: cannot write {where}: {exc.strerror or exc} (errno {exc.errno}); landing the fleet, "
              f"the other logs are kept", file=sys.stderr, flush=True)
        if self.station is not None and not self.station.mission.finished:
            now = asyncio.get_running_loop().time()
            self.station.mission.request_land(now, f"cannot write {name}: {exc.strerror or exc}")
        if self._finished is not None and (self.station is None or self.station.mission.finished):
            self._finished.set()  # nothing to land (still waiting for the vehicles): end now

    def _loop_exception(self, loop, context: dict) -> None:
        """An exception in a callback (the station's cycle, a datagram handler) would otherwise be
        logged by asyncio and the run would hang without its cycle: end the run instead."""
        exc = context.get("exception")
        if exc is None:
            loop.default_exception_handler(context)
            return
        self.error = "".join(traceback.format_exception(exc))
        self._finished.set()

    def _interrupt(self, sig: int) -> None:
        """First SIGINT/SIGTERM/SIGHUP: land the fleet. Second: stop now (logs are still closed properly)."""
        if sig == signal.SIGHUP and self.terminal is not None and not self.terminal.on_sighup():
            return  # an echo of the hang-up already landing the fleet (from the shell, then the kernel)
        self.interrupts += 1
        name = signal.Signals(sig).name.lower()
        self.signals.append(name)
        now = asyncio.get_running_loop().time()
        if self.interrupts == 1 and self.station is not None and not self.station.mission.finished:
            self.station.mission.request_land(now, f"interrupted ({LANDING_SIGNALS[sig]}): landing; "
                                                   f"again to stop at once")
        else:
            self._finished.set()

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
