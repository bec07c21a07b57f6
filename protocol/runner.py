"""Driver-independent glue: runs an Endpoint on a Scheduler and moves datagrams through link paths.

The same two classes serve both drivers: on real time the scheduler is the asyncio event loop and
the sink is a socket; on virtual time the scheduler is `VirtualScheduler` and the sink is the
in-memory network.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Protocol

import numpy as np

from .clock import Scheduler
from .endpoint import Endpoint
from .codec import mavlink
from .peers import MAX_SOURCES, forget_oldest_source

Address = Hashable
_ID_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
Sink = Callable[[bytes, Address, Address], "bool | None"]  # (datagram, src, dst); False: could not send


class PacketRecorder(Protocol):
    def write(self, t_unix_s: float, src: Any, dst: Any, datagram: bytes, dropped: bool = False) -> None: ...


class PacketLog(Protocol):
    def write_frame(self, t_unix_s: float, frame: bytes) -> None: ...


@dataclass
class PathStats:
    """What one direction of a link did to the datagrams offered to it."""

    sent: int = 0
    delivered: int = 0
    lost: int = 0
    not_sent: int = 0  # the socket was not there to take it (opening, reconnecting)
    duplicated: int = 0
    delay_sum_s: float = 0.0

    @property
    def mean_latency_s(self) -> float:
        return self.delay_sum_s / self.delivered if self.delivered else 0.0

    def as_dict(self) -> dict:
        return {"sent": self.sent, "received": self.delivered, "lost": self.lost,
                "duplicated": self.duplicated, "mean_latency_ms": round(self.mean_latency_s * 1e3, 3)}


class LinkPath:
    """One direction of a link: a fault model (optional) and a capture point (optional).

    A pcap recorder sees each datagram when it actually leaves the path (after the model's delay),
    and a datagram the model dropped at the moment it was dropped, marked as dropped.

    The model sees run time, `scheduler.time() - run_start_s`, so scheduled outages written as
    "seconds into the run" mean the same on the virtual clock and on the event loop's clock."""

    def __init__(self, scheduler: Scheduler, sink: Sink, model: Any = None, rng: np.random.Generator | None = None,
                 pcap: PacketRecorder | None = None, epoch_offset_s: float = 0.0, run_start_s: float = 0.0) -> None:
        if model is not None and rng is None:
            raise ValueError("a fault model needs an rng (seed it from the run seed)")
        self.scheduler = scheduler
        self.sink = sink
        self.model = model
        self.rng = rng
        self.pcap = pcap
        self.epoch_offset_s = epoch_offset_s
        self.run_start_s = run_start_s
        self.stats = PathStats()

    def push(self, datagram: bytes, src: Address, dst: Address) -> None:
        stats = self.stats
        stats.sent += 1
        if self.model is None:
            self._deliver(datagram, src, dst, 0.0)
            return
        now = self.scheduler.time()
        start = self.run_start_s
        deliveries = self.model.transmit(datagram, now - start, self.rng)
        if not deliveries:
            stats.lost += 1
            if self.pcap is not None:
                self.pcap.write(now + self.epoch_offset_s, src, dst, datagram, True)
            return
        stats.duplicated += len(deliveries) - 1
        for deliver_at_run, data in deliveries:
            deliver_at = deliver_at_run + start
            if deliver_at <= now:
                self._deliver(data, src, dst, 0.0)
            else:
                self.scheduler.call_at(deliver_at, self._deliver, data, src, dst, deliver_at - now)

    def _deliver(self, datagram: bytes, src: Address, dst: Address, delay_s: float) -> None:
        if self.sink(datagram, src, dst) is False:
            self.stats.not_sent += 1
            return
        self.stats.delivered += 1
        self.stats.delay_sum_s += delay_s
        if self.pcap is not None:
            self.pcap.write(self.scheduler.time() + self.epoch_offset_s, src, dst, datagram, False)


MessagesHandler = Callable[[list, Address], None]


class EndpointRunner:
    """Keeps one endpoint's timer armed, hands its received messages to the application, and
    flushes what it queues to `transmit(datagram, dst)`. Optionally logs valid packets to a .tlog.

    `timers=False` leaves the timers to the owner, who calls `poll(now)` from its own tick: a host
    of hundreds of vehicles then wakes once per tick instead of once per message stream."""

    def __init__(self, endpoint: Endpoint, scheduler: Scheduler, transmit: Callable[[bytes, Address], None],
                 on_messages: MessagesHandler | None = None, tlog: PacketLog | None = None,
                 epoch_offset_s: float = 0.0, timers: bool = True) -> None:
        self.endpoint = endpoint
        self.scheduler = scheduler
        self.transmit = transmit
        self.on_messages = on_messages
        self.tlog = tlog
        self.epoch_offset_s = epoch_offset_s
        self._timer = None
        self._timer_at: float | None = None
        self._closed = False
        self._self_timed = timers
        if tlog is not None:
            endpoint.on_valid_packet = self._log_received
        self._rearm()

    def _log_received(self, frame: bytes, now: float) -> None:
        self.tlog.write_frame(now + self.epoch_offset_s, frame)

    def deliver(self, datagram: bytes, source: Address, stream: bool = False) -> None:
        """A datagram (or stream chunk) arrived from `source`."""
        if self._closed:
            return
        ep = self.endpoint
        now = self.scheduler.time()
        msgs = ep.receive_bytes(datagram, source, now) if stream else ep.receive_datagram(datagram, source, now)
        if msgs and self.on_messages is not None:
            self.on_messages(msgs, source)
        self.flush()

    def deliver_messages(self, msgs: list, source: Address, now: float) -> None:
        """Messages a shared link already parsed."""
        if self._closed:
            return
        accepted = self.endpoint.receive_messages(msgs, source, now)
        if accepted and self.on_messages is not None:
            self.on_messages(accepted, source)
        self.flush()

    def send(self, msg, target_system: int | None = None) -> None:
        self.endpoint.send(msg, target_system)
        self.flush()

    def send_heartbeat(self, target_system: int | None = None) -> None:
        """Our HEARTBEAT now, besides the periodic one (to a system just heard: it learns of us at once)."""
        provider = self.endpoint.streams.provider(_ID_HEARTBEAT)
        if provider is not None:
            self.send(provider(self.scheduler.time()), target_system)

    def command_long(self, target_system: int, target_component: int, command: int, params=(),
                     timeout_s: float | None = None):
        """Start a COMMAND_LONG now; the returned PendingCommand reports the ACK (or the timeout)."""
        pending = self.endpoint.command_long(target_system, target_component, command, params,
                                             self.scheduler.time(), timeout_s)
        self.flush()
        return pending

    def command_int(self, target_system: int, target_component: int, command: int, frame: int, params=(),
                    x: int = 0, y: int = 0, z: float = 0.0, timeout_s: float | None = None):
        pending = self.endpoint.command_int(target_system, target_component, command, frame, params, x, y, z,
                                            self.scheduler.time(), timeout_s)
        self.flush()
        return pending

    def flush(self) -> None:
        out = self.endpoint.datagrams_to_send()
        if out:
            tlog, transmit = self.tlog, self.transmit
            t_unix = self.scheduler.time() + self.epoch_offset_s
            last = None
            for data, dst in out:
                if tlog is not None and data is not last:  # one log entry per packet, not per copy
                    tlog.write_frame(t_unix, data)
                    last = data
                transmit(data, dst)
        self._rearm()

    def poll(self, now: float) -> None:
        """Run the endpoint's due timers and flush (for owners that drive the timers)."""
        ep = self.endpoint
        deadline = ep.next_deadline()
        if deadline is not None and deadline <= now and not self._closed:
            ep.handle_timers(now)
        if ep._outbox or self._self_timed:
            self.flush()

    def _rearm(self) -> None:
        if not self._self_timed:
            return
        deadline = self.endpoint.next_deadline()
        if deadline is None or self._closed:
            return
        if self._timer_at is not None and self._timer_at <= deadline:
            return  # the armed timer fires first and re-arms
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = deadline
        self._timer = self.scheduler.call_at(deadline, self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_at = None
        if self._closed:
            return
        self.endpoint.handle_timers(self.scheduler.time())
        self.flush()

    def close(self) -> None:
        self._closed = True
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None


class SharedLinkRunner:
    """Many endpoints (systems) on one link, QGroundControl style: one socket or network address
    carries every sysid. Each datagram is parsed once, by the parser of its source address, and each
    endpoint gets the messages addressed to it (or to everyone)."""

    def __init__(self, scheduler: Scheduler, transmit: Callable[[bytes, Address], None],
                 epoch_offset_s: float = 0.0) -> None:
        from .codec import FrameParser
        from .fastcodec import LAYOUTS
        from .peers import AddressStats

        self._parser_cls = FrameParser
        self._stats_cls = AddressStats
        self.scheduler = scheduler
        self.transmit = transmit
        self.epoch_offset_s = epoch_offset_s
        self.runners: dict[int, EndpointRunner] = {}
        self.verifier = None  # the endpoints' signature verifier: each frame is verified once, here
        self.layouts = LAYOUTS  # and their codec choice (fastcodec.layouts_for): each frame is decoded once
        self.parsers: dict[Address, Any] = {}
        self.addresses: dict[Address, Any] = {}
        self.forgotten: Counter = Counter()  # drops of source addresses no longer kept

    def add(self, endpoint: Endpoint, on_messages: MessagesHandler | None = None,
            tlog: PacketLog | None = None, timers: bool = True) -> EndpointRunner:
        if endpoint.system_id in self.runners:
            raise ValueError(f"system {endpoint.system_id} is already on this shared link")
        signing = endpoint.config.signing
        verifier = signing.verifier if signing is not None else None
        if self.runners and verifier is not self.verifier:
            raise ValueError("every endpoint on a shared link must use the same signing (one Signing per process)")
        if self.runners and endpoint.layouts is not self.layouts:
            raise ValueError("every endpoint on a shared link must use the same codec")
        self.verifier = verifier
        self.layouts = endpoint.layouts
        for parser in self.parsers.values():
            parser.verifier = verifier
            parser.layouts = endpoint.layouts
        runner = EndpointRunner(endpoint, self.scheduler, self.transmit, on_messages, tlog, self.epoch_offset_s,
                                timers)
        self.runners[endpoint.system_id] = runner
        return runner

    def deliver(self, datagram: bytes, source: Address) -> None:
        parser = self.parsers.get(source)
        if parser is None:
            if len(self.parsers) >= MAX_SOURCES:
                live = {a for r in self.runners.values() for a in r.endpoint.destinations()}
                forget_oldest_source(self.parsers, self.addresses, live, self.forgotten)
            parser = self.parsers[source] = self._parser_cls(True, verifier=self.verifier, layouts=self.layouts)
            self.addresses[source] = self._stats_cls(drops=parser.drops)
        stats = self.addresses[source]
        stats.datagrams += 1
        stats.bytes += len(datagram)
        now = self.scheduler.time()
        msgs = parser.feed(datagram, now)
        if not msgs:
            return
        by_target: dict[int | None, list] = {}
        for m in msgs:
            target = getattr(m, "target_system", 0) or None
            by_target.setdefault(target, []).append(m)
        everyone = by_target.pop(None, [])
        if not everyone:  # only targeted messages (setpoints, commands): O(targets), not O(systems)
            for sysid, mine in by_target.items():
                runner = self.runners.get(sysid)
                if runner is not None:
                    runner.deliver_messages(mine, source, now)
            return
        for sysid, runner in self.runners.items():
            mine = by_target.get(sysid)
            runner.deliver_messages(everyone + mine if mine else everyone, source, now)

    def close(self) -> None:
        for runner in self.runners.values():
            runner.close()
