"""One run of the ground station, on either clock: its logs, signing, station and summary.

`RunSession` is what a real-time run (gcs/realtime.py: asyncio links, signals, a terminal) and a
batch run (tools/batch.py: the virtual clock, the in-memory network, vehicles in-process) have in
common. The driver keeps what only its clock has and calls, in this order:

    session = RunSession(scenario, run_dir, clock=...)   # free space checked, logs opened
    session.begin(scheduler, epoch_unix_s)               # scenario.json, signing
    endpoint = session.endpoint()                        # per link: our ids, the k-th signing link id
    station = session.make_station(scheduler, fleet, runner_of, hooks)
    ... fly ...
    summary = session.finish(links, signals=..., close_links=...)   # also after an exception

A log that cannot be written (disk full) stops that log and lands the fleet (gcs/logguard.py);
the run then ends with `ended = log_error` and a summary that says which log and why.
"""
from __future__ import annotations

import math
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable, Protocol

from protocol.atomicfile import write_json
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.recording import PcapWriter, TlogWriter, trim_tlog
from protocol.runner import PathStats
from protocol.signing import Signing

from .logguard import LogGuard, flush_all
from .outcome import ended
from .rundir import check_free_space, write_resolved_scenario
from .runlog import RunRecorder
from .scenario import Scenario
from .signing_report import SigningMonitor, signing_summary
from .station import GroundStation


class LinkCounters(Protocol):
    """What a driver's links tell the summary's `links` section."""

    def path_stats(self) -> Iterable[tuple[PathStats | None, PathStats | None]]:
        """(uplink, downlink) counters of each link (None: that direction never carried anything)."""

    def lost_by_sequence(self) -> int | None:
        """Frames the vehicles' sequence numbers say were lost on the way to us, or None (not counted)."""


class RunSession:
    """The run directory's logs, the signing, the GroundStation, and how the run ended."""

    def __init__(self, scenario: Scenario, run_dir: Path | None, *, clock: str, pcap: bool = False,
                 history: bool = True, flush_every_s: float | None = None,
                 say: Callable[[str], None] | None = None, wall_start_s: float | None = None) -> None:
        """clock: the summary's "clock" ("real-time", "virtual"). history: RunRecorder's (per-cycle
        series kept in memory). flush_every_s: hand the logs to the OS this often (run time), so that
        a crash or kill -9 loses at most that; None: when a buffer fills, and at the end (what the
        virtual clock wants: the same bytes, without a flush per simulated second).
        say: where a failing log is announced (one line), if anywhere. wall_start_s: the
        time.perf_counter() that wall_time_s and realtime_factor count from (default: now)."""
        self.scenario = scenario
        self.run_dir = run_dir
        self.clock = clock
        self.say = say
        self.wall_start_s = time.perf_counter() if wall_start_s is None else wall_start_s
        if run_dir:
            check_free_space(run_dir, scenario, pcap)  # before any link opens, so before any arming
        self.guard = LogGuard(self._log_failed)
        self.tlog = self.guard.wrap("flight.tlog", TlogWriter(run_dir / "flight.tlog"), trim_tlog) if run_dir else None
        self.pcap = None
        try:
            if run_dir and pcap:
                self.pcap = self.guard.wrap("flight.pcap", PcapWriter(run_dir / "flight.pcap"))
            self.recorder = RunRecorder(run_dir, scenario, history=history, guard=self.guard)
        except BaseException:  # a log that cannot be opened: close the ones that were
            for writer in (self.tlog, self.pcap):
                if writer is not None:
                    writer.close()
            raise
        self.flush_every_s = flush_every_s
        self.signing: Signing | None = None
        self.station: GroundStation | None = None
        self.error: str | None = None  # traceback of an unexpected exception
        self.on_stop: Callable[[], None] | None = None  # the driver's "end the run now"

    # ------------------------------------------------------------------ setting up
    def begin(self, scheduler, epoch_unix_s: float) -> None:
        """Write scenario.json and set up signing: one timestamp source for all links, UNIX time
        epoch_unix_s + scheduler.time()."""
        if self.run_dir:
            write_resolved_scenario(self.run_dir, self.scenario.as_dict())
        s = self.scenario.signing
        key = s.key()
        if key is not None:
            self.signing = Signing(key, scheduler, epoch_unix_s, s.allow_unsigned)

    def endpoint(self, codec: str = "fast") -> Endpoint:
        """A new link's endpoint: the scenario's [gcs] ids; with signing the next link id; `codec`:
        EndpointConfig.codec."""
        gcs = self.scenario.gcs
        return Endpoint(EndpointConfig(gcs.system_id, gcs.component_id,
                                       signing=self.signing.link() if self.signing else None, codec=codec))

    def make_station(self, scheduler, fleet, runner_of: Callable, hooks: Iterable[Callable] = (),
                     supervisor=None) -> GroundStation:
        """The GroundStation recording this run; its on_cycle: the signing monitor, `hooks`, the flusher.
        supervisor: distributed mode's gcs.supervisor.Supervisor (its mesh link bound)."""
        station = self.station = GroundStation(self.scenario, scheduler, fleet, runner_of, self.recorder, supervisor)
        if self.signing is not None:
            station.on_cycle.append(SigningMonitor(self.signing))
        station.on_cycle.extend(hooks)
        if self.flush_every_s is not None:
            station.on_cycle.append(self._flusher(self.flush_every_s))
        return station

    def _flusher(self, every_s: float):
        last = [-math.inf]

        def flush(station, now: float) -> None:
            if now - last[0] >= every_s:
                last[0] = now
                flush_all(self.recorder, self.tlog, self.pcap)
        return flush

    def _log_failed(self, name: str, exc: OSError) -> None:
        """A log cannot be written (disk full?): say so once, plainly, and land the fleet."""
        if self.say is not None:
            where = self.run_dir / name if self.run_dir else name
            self.say(f"cannot write {where}: {exc.strerror or exc} (errno {exc.errno}); landing the fleet, "
                     f"the other logs are kept")
        station = self.station
        if station is not None and not station.mission.finished:
            station.mission.request_land(station.scheduler.time(), f"cannot write {name}: {exc.strerror or exc}")
        elif self.on_stop is not None:
            self.on_stop()  # nothing to land (still waiting for the vehicles, or done): end now

    # ------------------------------------------------------------------ ending
    def ended(self, signals: Iterable[str] = ()) -> str:
        """The summary's "ended" (gcs/outcome.py)."""
        station = self.station
        flown = station.membership.flown(station.mission.formation_completed)
        return ended(station.mission, flown, error=bool(self.error), log_failed=bool(self.guard.failures),
                     signals=list(signals))

    def finish(self, links: LinkCounters | None = None, *, signals: list[str] | tuple = (),
               vehicles_signing: Signing | None = None, close_links: Callable[[], None] | None = None,
               extra: Callable[[dict], None] | None = None) -> dict:
        """Stop the station, flush, build the summary, close the links and the logs, write
        summary.json; returns the summary ({} if the station never started: then no summary.json).
        Call it also after an exception (its traceback in `self.error` first). signals: received,
        in order ("sigint", ...). vehicles_signing: the in-process vehicles' signing, for the summary.
        extra(summary): adds the driver's own sections before the summary is written."""
        station = self.station
        summary: dict = {}
        if station is not None:
            station.stop()
            flush_all(self.recorder, self.tlog, self.pcap)  # a failing last write is in the summary below
            try:
                summary = self.recorder.summary(station, wall_time_s=time.perf_counter() - self.wall_start_s,
                                                clock=self.clock, links=link_totals(links) if links else None)
                summary["signing"] = signing_summary(self.signing, vehicles_signing)
                summary["architecture"] = self.scenario.architecture.mode
                if station.supervisor is not None:
                    summary["distributed"] = station.supervisor.as_dict(station.scheduler.time())
                if extra is not None:
                    extra(summary)  # the driver's own sections (the onboard side of a batch run)
            except Exception:  # a broken summary must not keep the logs from closing
                self.error = self.error or traceback.format_exc()
                summary = {"scenario": self.scenario.name}
            summary["ended"] = self.ended(signals)
            if signals:
                summary["interrupted"] = len(signals)
            if self.error:
                summary["error"] = self.error.strip().splitlines()[-1]
        if close_links is not None:
            close_links()
        self.close()
        if summary and self.guard.failures:
            summary["log_errors"] = self.guard.report()  # also a log that failed as it closed
        if self.run_dir and summary:
            self.guard.call("summary.json", write_json, self.run_dir / "summary.json", summary)
            if self.guard.failed("summary.json"):
                summary["log_errors"] = self.guard.report()
        return summary

    def close(self) -> None:
        """Close the logs (again: a no-op); a log that failed is repaired where it can be (trim_tlog)."""
        self.recorder.close()
        for writer in (self.tlog, self.pcap):
            if writer is not None:
                writer.close()


def link_totals(links: LinkCounters) -> dict:
    """The summary's `links`: per direction, summed over the links, sent, received, lost,
    duplicated, mean latency (and on the downlink, when counted, lost_by_sequence)."""
    totals = {}
    pairs = list(links.path_stats())
    for direction, index in (("uplink", 0), ("downlink", 1)):
        total = {"sent": 0, "received": 0, "lost": 0, "duplicated": 0}
        delay_sum_s = 0.0
        for pair in pairs:
            st = pair[index]
            if st is None:
                continue
            total["sent"] += st.sent
            total["received"] += st.delivered
            total["lost"] += st.lost
            total["duplicated"] += st.duplicated
            delay_sum_s += st.delay_sum_s
        delivered = total["received"]
        total["mean_latency_ms"] = round(delay_sum_s / delivered * 1e3, 3) if delivered else 0.0
        totals[direction] = total
    seq_lost = links.lost_by_sequence()
    if seq_lost is not None:
        totals["downlink"]["lost_by_sequence"] = seq_lost
    return totals
