"""In-memory datagram network on the virtual clock.

Nodes are endpoints at (host, port) addresses, exactly as they would be on UDP, so captures of a
virtual run look like captures of a real one. Every directed pair of addresses is a `LinkPath`
with its own fault model instance and its own random stream, derived from one run seed and the
pair's name: the same seed gives the same bytes at the same virtual times.
"""
from __future__ import annotations

from collections import Counter
from typing import Any, Callable, Hashable

from .clock import VirtualScheduler
from .endpoint import Endpoint
from .faults import link_rng
from .runner import EndpointRunner, LinkPath, MessagesHandler, PacketLog, PacketRecorder, SharedLinkRunner

Address = Hashable
# Builds the fault model for the directed link src -> dst (None for an ideal link).
ModelFactory = Callable[[Address, Address], Any]
RawHandler = Callable[[bytes, Address], None]  # (datagram, source address)

DEFAULT_EPOCH_S = 1_767_225_600.0  # 2026-01-01T00:00:00Z: UNIX time of virtual t = 0 in recordings


class VirtualNetwork:
    def __init__(self, scheduler: VirtualScheduler, seed: int = 0, pcap: PacketRecorder | None = None,
                 model_factory: ModelFactory | None = None, epoch_s: float = DEFAULT_EPOCH_S) -> None:
        self.scheduler = scheduler
        self.seed = seed
        self.pcap = pcap
        self.model_factory = model_factory
        self.epoch_s = epoch_s
        self.nodes: dict[Address, EndpointRunner | SharedLinkRunner | _RawNode] = {}
        self.paths: dict[tuple[Address, Address], LinkPath] = {}
        self.drops: Counter[str] = Counter()

    def attach(self, endpoint: Endpoint, address: Address, on_messages: MessagesHandler | None = None,
               tlog: PacketLog | None = None, timers: bool = True) -> EndpointRunner:
        if address in self.nodes:
            raise ValueError(f"address {address} is already in use on this network")
        runner = EndpointRunner(endpoint, self.scheduler, lambda data, dst: self._send(address, dst, data),
                                on_messages, tlog, self.epoch_s, timers)
        self.nodes[address] = runner
        return runner

    def attach_shared(self, address: Address) -> SharedLinkRunner:
        """One address for many systems (add endpoints to the returned runner)."""
        if address in self.nodes:
            raise ValueError(f"address {address} is already in use on this network")
        shared = SharedLinkRunner(self.scheduler, lambda data, dst: self._send(address, dst, data), self.epoch_s)
        self.nodes[address] = shared
        return shared

    def attach_raw(self, address: Address, deliver: RawHandler) -> Callable[[bytes, Address], None]:
        """A node that handles raw datagrams itself (no Endpoint: a relay, a proxy). `deliver(datagram,
        source)` gets what arrives at `address`; the returned `send(datagram, destination)` sends from it,
        through the network's paths (their models, the pcap) like any node's datagrams."""
        if address in self.nodes:
            raise ValueError(f"address {address} is already in use on this network")
        self.nodes[address] = _RawNode(deliver)
        return lambda data, dst: self._send(address, dst, data)

    def alias(self, address: Address, target: Address) -> None:
        """Datagrams sent to `address` arrive at the node at `target` (one socket bound to many
        ports, as a ground station listening for each vehicle on its own port)."""
        if address in self.nodes:
            raise ValueError(f"address {address} is already in use on this network")
        self.nodes[address] = self.nodes[target]

    def path(self, src: Address, dst: Address) -> LinkPath:
        path = self.paths.get((src, dst))
        if path is None:
            model = self.model_factory(src, dst) if self.model_factory is not None else None
            rng = link_rng(self.seed, f"{_fmt(src)}->{_fmt(dst)}", "net") if model is not None else None
            path = self.paths[(src, dst)] = LinkPath(self.scheduler, self._arrive, model, rng, self.pcap, self.epoch_s)
        return path

    def _send(self, src: Address, dst: Address, data: bytes) -> None:
        self.path(src, dst).push(data, src, dst)

    def _arrive(self, data: bytes, src: Address, dst: Address) -> None:
        node = self.nodes.get(dst)
        if node is None:
            self.drops["no_such_address"] += 1  # like ICMP port unreachable: silently gone
            return
        node.deliver(data, src)

    def inject(self, data: bytes, src: Address, dst: Address) -> None:
        """Deliver raw bytes to `dst` as if sent from `src` (fuzzing, malformed-input tests)."""
        self._arrive(data, src, dst)


class _RawNode:
    __slots__ = ("deliver",)

    def __init__(self, deliver: RawHandler) -> None:
        self.deliver = deliver


def _fmt(address: Address) -> str:
    if isinstance(address, tuple) and len(address) == 2:
        return f"{address[0]}:{address[1]}"
    return str(address)
