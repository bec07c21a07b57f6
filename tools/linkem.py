"""`formation linkem`: a UDP link emulator to put lag and loss between a ground station and a vehicle.

    formation linkem --listen udpin:0.0.0.0:14540 --to udpout:127.0.0.1:14580 \\
                     --uplink "delay_ms=100,loss=0.2" --downlink "delay_ms=100" [--seed N] [--pcap FILE]

Point the ground station (QGroundControl, MAVSDK, `gcs`) at the --listen address and the proxy at
the vehicle (e.g. PX4 SITL) with --to. Datagrams are forwarded byte for byte, never re-encoded:

* uplink   = ground station -> vehicle: what arrives on the --listen socket goes to the --to peer;
* downlink = vehicle -> ground station: what arrives on the --to socket goes to the client.

Each direction has its own fault model (protocol/faults.py shorthand, e.g. "delay_ms=100,loss=0.2",
or "@FILE.toml[#dotted.table]" naming a TOML table) and its own random stream,
`link_rng(seed, "linkem", direction)`. Delays, losses, duplicates and queues are applied by
protocol.runner.LinkPath on the asyncio loop; models see run time (seconds since the proxy started),
so `outages=10-12` means 10 s after start. A TOML table that has `uplink`/`downlink` sub-tables (a
scenario's `[links.default]`) is read as one link: common keys plus that direction's overrides.

Peers. A `udpin:` side (the usual --listen) answers whoever sent to it most recently, like
pymavlink's udpin: with several clients (two ground stations, a restarted one on a new port),
replies go to the one heard from last; every client's datagrams are forwarded uplink, and the
summary lists the clients with their datagram counts and the number of switches. Downlink
datagrams that arrive before any client has been heard have nowhere to go: counted as `no_peer`.
A `udpout:` side sends to its fixed address. Either side may be either kind (--listen udpout:... for
a ground station that itself listens, e.g. QGroundControl on 14550; --to udpin:... for a vehicle
that sends first). One special case: a datagram arriving on the --listen socket *from the --to
address* is the vehicle talking to the port it was configured for (PX4 sends to 14540 until it
hears from someone); it is treated as downlink traffic, never taken as a client, which would loop.

Not a filter: any bytes are forwarded, MAVLink or not. For the statistics each arriving datagram is
also fed (a copy, up to 4096 bytes) to a protocol.codec.FrameParser per source: MAVLink packets
(v1 and v2) by message id, datagrams without any valid packet ("non-MAVLink": garbage, bad CRC,
message ids unknown to the ardupilotmega dialect), and the loss estimated from sequence gaps per
(sysid, compid). That estimate is of what reached the proxy, i.e. loss *before* the emulated link;
what the emulator itself drops is `dropped`.

Statistics: every --stats-every seconds one line per direction; on exit (Ctrl-C, SIGTERM,
--duration) a summary. Datagrams still queued in the emulated link at exit are discarded (counted
as `queued`). --pcap writes both directions as they leave the proxy (dropped ones at the moment of
the drop, with IPv4 TTL 0: Wireshark filter `ip.ttl == 0`), flushed with every stats line, closed at
exit. IPv4 only (the pcap format is IPv4).

Exit status: 0 after a normal stop, 2 on bad arguments (naming the problem) or when a socket
cannot be opened.
"""
from __future__ import annotations

import argparse
import asyncio
import errno
import functools
import os
import signal
import socket
import sys
import time
import tomllib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from protocol.codec import FrameParser, mavlink
from protocol.connstr import ConnectionSpec, ConnectionStringError, parse_connection
from protocol.faults import FaultConfigError, build_link, build_model, format_shorthand, link_rng, parse_shorthand
from protocol.peers import PeerStats
from protocol.recording import PcapWriter
from protocol.runner import LinkPath

__all__ = ["LinkEmulator", "Direction", "FaultSpec", "fault_spec", "summary_text", "run_proxy", "run_cli",
           "add_subparser", "configure_parser", "build_parser", "main",
           "UPLINK", "DOWNLINK", "LINK_NAME", "MAX_PARSED_BYTES"]

UPLINK, DOWNLINK = "uplink", "downlink"
LINK_NAME = "linkem"          # the link name in link_rng(seed, LINK_NAME, direction)
MAX_PARSED_BYTES = 4096       # longer datagrams are forwarded but not parsed (crafted garbage costs ~6 us/byte)
_MAX_PARSERS = 256            # per direction; sources beyond that share one parser
_MAX_TRACKED_SOURCES = 1024   # per side, for the client list
Address = tuple[str, int]


# --- fault specifications -------------------------------------------------------------------------

@dataclass(frozen=True)
class FaultSpec:
    """A direction's fault model and how the user wrote it (for the startup line and the summary)."""

    text: str
    model: Any = None  # None: an ideal link (forwarded at once, no random draws)

    def describe(self) -> str:
        if self.model is None:
            return "ideal"
        return f"{self.text} -> {self.model!r}"


def _toml_table(text: str, direction: str) -> Any:
    """'@FILE[#dotted.table]' -> that direction's model (a link table with uplink/downlink is split)."""
    file_name, _, table_path = text[1:].partition("#")
    if not file_name:
        raise FaultConfigError(f"{text!r}: expected @FILE.toml or @FILE.toml#table.path")
    try:
        data: Any = tomllib.loads(Path(file_name).read_text(encoding="utf-8"))
    except OSError as exc:
        raise FaultConfigError(f"{file_name}: cannot read ({exc.strerror or exc})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise FaultConfigError(f"{file_name}: not valid TOML ({exc})") from exc
    walked = []
    for part in table_path.split(".") if table_path else ():
        walked.append(part)
        if not isinstance(data, Mapping) or part not in data:
            raise FaultConfigError(f"{file_name}: no table [{'.'.join(walked)}]")
        data = data[part]
    if not isinstance(data, Mapping):
        raise FaultConfigError(f"{file_name}: [{table_path}] is not a table")
    try:
        if UPLINK in data or DOWNLINK in data:
            uplink, downlink = build_link(data, table_path)
            return uplink if direction == UPLINK else downlink
        return build_model(data, table_path)
    except FaultConfigError as exc:
        raise FaultConfigError(f"{file_name}: {exc}") from exc


def fault_spec(value: Any, direction: str) -> FaultSpec:
    """A direction's fault model from shorthand text, '@FILE.toml[#table]', a config dict or a model.

    Raises FaultConfigError (a ValueError) naming the problem."""
    if isinstance(value, FaultSpec):
        return value
    if value is None:
        return FaultSpec("ideal")
    if isinstance(value, Mapping):
        return FaultSpec(str(dict(value)), build_model(value, direction) if value else None)
    if callable(getattr(value, "transmit", None)):
        return FaultSpec(repr(value), value)
    if not isinstance(value, str):
        raise FaultConfigError(f"{direction}: expected shorthand text, a table or a model, got {value!r}")
    text = value.strip()
    if text.startswith("@"):
        return FaultSpec(text, _toml_table(text, direction))
    config = parse_shorthand(text)
    if not config:
        return FaultSpec("ideal")
    return FaultSpec(format_shorthand(config), build_model(config))


# --- one socket of the proxy ---------------------------------------------------------------------

@functools.lru_cache(maxsize=128)
def _route_source_ip(host: str) -> str:
    """The local IPv4 address the kernel sends from towards `host` (for sockets bound to 0.0.0.0)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect((host, 9))  # UDP connect sends nothing; it only picks the route
            return probe.getsockname()[0]
    except OSError:
        return "127.0.0.1" if host.startswith("127.") else "0.0.0.0"


class _Side(asyncio.DatagramProtocol):
    """One socket: `udpout` sends to its fixed address, `udpin` to whoever sent to it most recently."""

    def __init__(self, emulator: "LinkEmulator", spec: ConnectionSpec, role: str) -> None:
        self.emulator = emulator
        self.spec = spec
        self.role = role  # "ground" | "vehicle"
        self.fixed_peer: Address | None = spec.address if spec.kind == "udpout" else None
        self.peer: Address | None = self.fixed_peer
        self.sources: Counter[Address] = Counter()  # datagrams per source address (first 1024 sources)
        self.other_sources = 0    # datagrams from sources beyond the tracked ones
        self.peer_switches = 0    # udpin: times the reply address changed to another source
        self.socket_errors = 0
        self.transport: asyncio.DatagramTransport | None = None
        self._sock: socket.socket | None = None
        self.local_address: Address | None = None

    async def open(self, loop: asyncio.AbstractEventLoop) -> None:
        if self.spec.kind == "udpin":
            local = self.spec.address
        else:
            local = self.spec.bind or ("0.0.0.0", 0)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(local)
            sock.setblocking(False)
            transport, _ = await loop.create_datagram_endpoint(lambda: self, sock=sock)
        except BaseException:
            sock.close()
            raise
        self._sock = sock  # kept for zero-length datagrams, which asyncio's sendto silently skips
        self.transport = transport
        self.local_address = transport.get_extra_info("sockname")[:2]

    # asyncio callbacks
    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.emulator._arrived(self, data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:
        self.socket_errors += 1  # ICMP port unreachable and the like: the peer is not (yet) there

    def heard(self, source: Address) -> None:
        """Count a datagram from `source`; a udpin side replies to it from now on."""
        if source in self.sources or len(self.sources) < _MAX_TRACKED_SOURCES:
            self.sources[source] += 1
        else:
            self.other_sources += 1
        if self.fixed_peer is None and source != self.peer:
            if self.peer is not None:
                self.peer_switches += 1
            self.peer = source

    def local_for(self, peer: Address) -> Address:
        """Our address as `peer` sees it (a socket bound to 0.0.0.0 sends from the route's address)."""
        host, port = self.local_address or ("0.0.0.0", 0)
        if host == "0.0.0.0":
            host = _route_source_ip(peer[0])
        return host, port

    def sendto(self, data: bytes, dst: Address) -> bool:
        transport = self.transport
        if transport is None or transport.is_closing():
            return False
        try:
            if data:
                transport.sendto(data, dst)
            else:
                self._sock.sendto(data, dst)  # a link, not a filter: even an empty datagram goes through
        except OSError:
            self.socket_errors += 1
            return False
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


# --- one direction ---------------------------------------------------------------------------------

class Direction:
    """One direction of the proxy: arrival counters, MAVLink statistics, and the LinkPath that applies
    the fault model and sends (and records) what leaves."""

    def __init__(self, name: str, out_side: _Side, path_factory: Callable[[Callable], LinkPath],
                 mavlink_stats: bool = True) -> None:
        self.name = name
        self.out_side = out_side
        self.path = path_factory(self._sink)
        self.mavlink_stats = mavlink_stats
        self.received = 0
        self.bytes_received = 0
        self.no_peer = 0          # arrived while the outgoing side had no peer yet (udpin, nobody heard)
        self.mavlink_packets = 0
        self.non_mavlink = 0      # datagrams with no valid MAVLink packet in them
        self.unparsed = 0         # longer than MAX_PARSED_BYTES: forwarded, not parsed
        self.stats_errors = 0     # the statistics code failed on a datagram (forwarded anyway)
        self.by_msgid: Counter[int] = Counter()
        self.components: dict[tuple[int, int], PeerStats] = {}
        self._parsers: dict[Any, FrameParser] = {}
        self.closed = False

    # counters the LinkPath keeps
    @property
    def forwarded(self) -> int:
        return self.path.stats.delivered

    @property
    def dropped(self) -> int:
        return self.path.stats.lost

    @property
    def duplicated(self) -> int:
        return self.path.stats.duplicated

    @property
    def not_sent(self) -> int:
        return self.path.stats.not_sent

    @property
    def queued(self) -> int:
        """Deliveries scheduled by the model that have not left yet."""
        s = self.path.stats
        return s.sent - s.lost + s.duplicated - s.delivered - s.not_sent

    @property
    def mean_latency_ms(self) -> float:
        return self.path.stats.mean_latency_s * 1e3

    @property
    def malformed(self) -> Counter[str]:
        """FrameParser drop reasons summed over the sources."""
        total: Counter[str] = Counter()
        for parser in self._parsers.values():
            total.update(parser.drops)
        return total

    def push(self, data: bytes, source: Address, now: float) -> None:
        self.received += 1
        self.bytes_received += len(data)
        if self.mavlink_stats:
            try:
                self.observe(data, source, now)
            except Exception:  # noqa: BLE001 - statistics must never stop the forwarding
                self.stats_errors += 1
        side = self.out_side
        dst = side.peer
        if dst is None:
            self.no_peer += 1
            return
        self.path.push(data, side.local_for(dst), dst)

    def observe(self, data: bytes, source: Any, now: float) -> None:
        """MAVLink statistics of one arriving datagram (a copy is parsed; `data` is not touched)."""
        if len(data) > MAX_PARSED_BYTES:
            self.unparsed += 1
            return
        parser = self._parsers.get(source)
        if parser is None:
            key = source if len(self._parsers) < _MAX_PARSERS else "(other sources)"
            parser = self._parsers.get(key)
            if parser is None:
                parser = self._parsers[key] = FrameParser(datagram_framing=True, accept_mavlink1=True)
        msgs = parser.feed(bytes(data))
        if not msgs:
            self.non_mavlink += 1
            return
        for msg in msgs:
            self.mavlink_packets += 1
            self.by_msgid[msg.get_msgId()] += 1
            key = (msg.get_srcSystem(), msg.get_srcComponent())
            seq = msg.get_seq()
            peer = self.components.get(key)
            if peer is None:
                self.components[key] = PeerStats(key[0], key[1], source, now, now, seq)
            else:
                peer.observe(seq, now)

    def _sink(self, data: bytes, src: Address, dst: Address) -> bool:
        if self.closed:
            return False  # a delivery scheduled before the proxy stopped: not sent, not recorded
        return self.out_side.sendto(data, dst)

    def seq_loss(self) -> tuple[int, int]:
        """(lost, expected) over all components, from sequence gaps."""
        lost = sum(p.lost for p in self.components.values())
        expected = sum(p.received - p.duplicates + p.lost for p in self.components.values())
        return lost, expected

    def snapshot(self) -> dict[str, Any]:
        lost, expected = self.seq_loss()
        return {
            "received": self.received, "bytes_received": self.bytes_received,
            "forwarded": self.forwarded, "dropped": self.dropped, "duplicated": self.duplicated,
            "queued": self.queued, "no_peer": self.no_peer, "not_sent": self.not_sent,
            "mean_latency_ms": round(self.mean_latency_ms, 3),
            "mavlink_packets": self.mavlink_packets, "non_mavlink": self.non_mavlink,
            "unparsed": self.unparsed, "stats_errors": self.stats_errors,
            "malformed": dict(self.malformed),
            "by_message": {_msg_name(mid): n for mid, n in self.by_msgid.most_common()},
            "seq_loss": {"lost": lost, "expected": expected,
                         "ratio": round(lost / expected, 6) if expected else 0.0},
            "components": {f"{s}/{c}": {"received": p.received, "lost": p.lost, "duplicates": p.duplicates,
                                        "reordered": p.reordered, "loss_ratio": round(p.loss_ratio, 6)}
                           for (s, c), p in sorted(self.components.items())},
        }

    def line(self) -> str:
        """The live statistics line's fields (plain key=value)."""
        lost, expected = self.seq_loss()
        seq = f"{100.0 * lost / expected:.1f}%" if expected else "-"
        return (f"{self.name:<8} received={self.received} forwarded={self.forwarded} dropped={self.dropped} "
                f"duplicated={self.duplicated} queued={self.queued} no_peer={self.no_peer} "
                f"not_sent={self.not_sent} latency_ms={self.mean_latency_ms:.1f} "
                f"mavlink={self.mavlink_packets} non_mavlink={self.non_mavlink} seq_loss={seq}")


def _msg_name(msgid: int) -> str:
    cls = mavlink.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"MSG_{msgid}"


# --- the proxy ---------------------------------------------------------------------------------------

class LinkEmulator:
    """A UDP proxy with one fault model per direction. Use as `async with LinkEmulator(...) as em:`
    or `await em.start()` ... `em.close()`, on a running asyncio loop.

    `listen`, `to`: connection strings (or ConnectionSpecs) of the ground-station side and the vehicle
    side; `uplink`, `downlink`: anything `fault_spec` takes; `pcap`: a path (opened and closed here) or
    a PcapWriter-like recorder (flushed, left open)."""

    def __init__(self, listen: str | ConnectionSpec, to: str | ConnectionSpec, *, uplink: Any = None,
                 downlink: Any = None, seed: int = 0, pcap: Any = None, mavlink_stats: bool = True) -> None:
        self.listen_spec = _udp_spec(listen, "--listen")
        self.to_spec = _udp_spec(to, "--to")
        self.seed = seed
        self.specs = {UPLINK: fault_spec(uplink, UPLINK), DOWNLINK: fault_spec(downlink, DOWNLINK)}
        self.rngs = {d: link_rng(seed, LINK_NAME, d) for d in (UPLINK, DOWNLINK)}  # checks the seed too
        self._pcap_arg = pcap
        self.pcap: Any = None
        self._owns_pcap = False
        self.mavlink_stats = mavlink_stats
        self.vehicle_on_listen = 0  # datagrams from the --to address that arrived on the --listen socket
        self.ground: _Side | None = None
        self.vehicle: _Side | None = None
        self.uplink: Direction | None = None
        self.downlink: Direction | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.run_start_s = 0.0
        self.stopped_at_s: float | None = None
        self._final: dict | None = None

    # lifecycle
    async def start(self) -> "LinkEmulator":
        loop = self.loop = asyncio.get_running_loop()
        to_spec = await _resolved(loop, self.to_spec)
        listen_spec = await _resolved(loop, self.listen_spec)
        self.ground, self.vehicle = _Side(self, listen_spec, "ground"), _Side(self, to_spec, "vehicle")
        try:
            await self.ground.open(loop)
            await self.vehicle.open(loop)
            if isinstance(self._pcap_arg, (str, os.PathLike)):
                self.pcap, self._owns_pcap = PcapWriter(self._pcap_arg), True
            else:
                self.pcap = self._pcap_arg
        except BaseException:
            self.ground.close()
            self.vehicle.close()
            raise
        self.run_start_s = loop.time()
        epoch_offset_s = time.time() - loop.time()  # loop time -> UNIX time, for the pcap

        def path_factory(direction: str) -> Callable[[Callable], LinkPath]:
            return lambda sink: LinkPath(loop, sink, self.specs[direction].model, self.rngs[direction], self.pcap,
                                         epoch_offset_s, self.run_start_s)
        self.uplink = Direction(UPLINK, self.vehicle, path_factory(UPLINK), self.mavlink_stats)
        self.downlink = Direction(DOWNLINK, self.ground, path_factory(DOWNLINK), self.mavlink_stats)
        return self

    async def __aenter__(self) -> "LinkEmulator":
        return await self.start()

    async def __aexit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> dict:
        """Stop: close the sockets, discard what is still queued, flush/close the pcap. Returns the
        summary (frozen: later calls return the same)."""
        if self._final is not None:
            return self._final
        if self.loop is None or self.uplink is None:
            raise RuntimeError("LinkEmulator.close() before start()")
        self.stopped_at_s = self.loop.time()
        self._final = self.summary()
        for direction in (self.uplink, self.downlink):
            direction.closed = True
        for side in (self.ground, self.vehicle):
            side.close()
        if self.pcap is not None:
            if self._owns_pcap:
                self.pcap.close()
            elif hasattr(self.pcap, "flush"):
                self.pcap.flush()
        return self._final

    @property
    def closed(self) -> bool:
        return self._final is not None

    # addresses
    @property
    def listen_address(self) -> Address:
        """Where ground stations send (with 0.0.0.0 bound: 127.0.0.1 works on this machine)."""
        return self.ground.local_address

    @property
    def vehicle_side_address(self) -> Address:
        """The socket that talks to the vehicle (the vehicle's replies come here)."""
        return self.vehicle.local_address

    @property
    def client(self) -> Address | None:
        """Where downlink datagrams go now."""
        return self.ground.peer

    def elapsed_s(self) -> float:
        end = self.stopped_at_s if self.stopped_at_s is not None else self.loop.time()
        return end - self.run_start_s

    # datagrams
    def _arrived(self, side: _Side, data: bytes, source: Address) -> None:
        if self._final is not None:
            return
        now = self.loop.time()
        if side is self.ground:
            if source == self.vehicle.fixed_peer and source != self.ground.fixed_peer:
                # The vehicle sending to the port it was configured for (PX4 before it hears us): its
                # traffic is downlink; taking it as a client would send the vehicle its own datagrams.
                self.vehicle_on_listen += 1
                self.vehicle.heard(source)
                self.downlink.push(data, source, now)
                return
            side.heard(source)
            self.uplink.push(data, source, now)
        else:
            side.heard(source)
            self.downlink.push(data, source, now)

    # statistics
    def stats_lines(self) -> list[str]:
        t = self.elapsed_s()
        return [f"linkem t={t:.1f}s {d.line()}" for d in (self.uplink, self.downlink)]

    def flush(self) -> None:
        if self.pcap is not None and hasattr(self.pcap, "flush") and not getattr(self.pcap, "closed", False):
            self.pcap.flush()

    def summary(self) -> dict:
        if self._final is not None:
            return self._final

        def side_info(side: _Side) -> dict:
            return {"connection": str(side.spec), "local_address": _fmt(side.local_address),
                    "peer": _fmt(side.peer) if side.peer else None,
                    "sources": {_fmt(a): n for a, n in side.sources.most_common()},
                    "other_sources_datagrams": side.other_sources, "peer_switches": side.peer_switches,
                    "socket_errors": side.socket_errors}
        return {
            "elapsed_s": round(self.elapsed_s(), 3), "seed": self.seed,
            "faults": {d: s.text for d, s in self.specs.items()},
            UPLINK: self.uplink.snapshot(), DOWNLINK: self.downlink.snapshot(),
            "ground_side": side_info(self.ground), "vehicle_side": side_info(self.vehicle),
            "vehicle_on_listen": self.vehicle_on_listen,
            "pcap": ({"path": str(getattr(self.pcap, "path", "")), "records": getattr(self.pcap, "packets_written", None)}
                     if self.pcap is not None else None),
        }


def _fmt(address: Address | None) -> str:
    return f"{address[0]}:{address[1]}" if address else "-"


def summary_text(summary: dict) -> str:
    """The exit summary as plain lines."""
    lines = [f"linkem: summary after {summary['elapsed_s']:.1f} s (seed {summary['seed']})"]
    for name in (UPLINK, DOWNLINK):
        d = summary[name]
        lines.append(f"  {name:<8} faults: {summary['faults'][name]}")
        lines.append(f"           received={d['received']} forwarded={d['forwarded']} dropped={d['dropped']} "
                     f"duplicated={d['duplicated']} queued={d['queued']}{' (discarded at exit)' if d['queued'] else ''} "
                     f"no_peer={d['no_peer']} "
                     f"not_sent={d['not_sent']} mean_latency_ms={d['mean_latency_ms']:.1f}")
        extra = f" unparsed(>{MAX_PARSED_BYTES} B)={d['unparsed']}" if d["unparsed"] else ""
        malformed = " ".join(f"{k}={v}" for k, v in sorted(d["malformed"].items()))
        lines.append(f"           mavlink={d['mavlink_packets']} non_mavlink={d['non_mavlink']}{extra}"
                     + (f" malformed: {malformed}" if malformed else ""))
        if d["by_message"]:
            top = list(d["by_message"].items())
            shown = " ".join(f"{k}={v}" for k, v in top[:12]) + (f" (+{len(top) - 12} more)" if len(top) > 12 else "")
            lines.append(f"           by message: {shown}")
        if d["components"]:
            parts = [f"{key}: {100 * c['loss_ratio']:.1f}% ({c['lost']} lost of {c['received'] + c['lost']})"
                     for key, c in d["components"].items()]
            lines.append(f"           seq loss before the proxy (sysid/compid): {', '.join(parts)}")
    for label, key in (("ground side", "ground_side"), ("vehicle side", "vehicle_side")):
        s = summary[key]
        sources = ", ".join(f"{a} ({n})" for a, n in s["sources"].items()) or "none"
        lines.append(f"  {label}: {s['connection']} on {s['local_address']}, replies to {s['peer'] or 'nobody yet'}; "
                     f"heard from {sources}; peer switches {s['peer_switches']}"
                     + (f"; {s['other_sources_datagrams']} datagrams from further sources" if s["other_sources_datagrams"] else "")
                     + (f"; socket errors {s['socket_errors']}" if s["socket_errors"] else ""))
    if summary["vehicle_on_listen"]:
        lines.append(f"  {summary['vehicle_on_listen']} datagrams from the vehicle arrived on the --listen socket "
                     "(forwarded downlink)")
    if summary["pcap"]:
        lines.append(f"  pcap: {summary['pcap']['path']} ({summary['pcap']['records']} records)")
    return "\n".join(lines)


# --- connection helpers ---------------------------------------------------------------------------

def _udp_spec(value: str | ConnectionSpec, option: str) -> ConnectionSpec:
    spec = parse_connection(value) if isinstance(value, str) else value
    if spec.kind not in ("udpin", "udpout"):
        raise ConnectionStringError(f"{spec}: linkem forwards UDP datagrams; use udpin: or udpout:")
    return spec


async def _resolved(loop: asyncio.AbstractEventLoop, spec: ConnectionSpec) -> ConnectionSpec:
    """Hosts as IPv4 literals: replies come from an IP, and the pcap records IPv4."""
    async def ipv4(host: str, port: int) -> str:
        infos = await loop.getaddrinfo(host, port, family=socket.AF_INET, type=socket.SOCK_DGRAM)
        if not infos:
            raise OSError(f"cannot resolve {host!r} to an IPv4 address")
        return infos[0][4][0]
    host = await ipv4(spec.host, spec.port)
    bind = (await ipv4(spec.bind[0], spec.bind[1]), spec.bind[1]) if spec.bind else None
    return ConnectionSpec(spec.kind, host, spec.port, bind)


# --- command line -----------------------------------------------------------------------------------

def _connection_arg(option: str) -> Callable[[str], ConnectionSpec]:
    def parse(text: str) -> ConnectionSpec:
        try:
            return _udp_spec(text, option)
        except ConnectionStringError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = "connection string"
    return parse


def _fault_arg(direction: str) -> Callable[[str], FaultSpec]:
    def parse(text: str) -> FaultSpec:
        try:
            return fault_spec(text, direction)
        except ValueError as exc:  # FaultConfigError and range errors
            raise argparse.ArgumentTypeError(str(exc)) from None
    parse.__name__ = "fault model"
    return parse


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


HELP = "UDP link emulator: lag, loss, bursts, outages between a ground station and a vehicle"
EPILOG = """\
fault models (protocol/faults.py shorthand, comma-separated key=value):
  delay_ms=100            fixed one-way delay        jitter_ms=20  jitter_distribution=normal  reorder=true
  loss=0.2                independent loss           burst=P_GB/P_BG[/LOSS_GOOD[/LOSS_BAD]]  (Gilbert-Elliott)
  duplicate=0.01          duplicates                 duplicate_gap_ms=5
  bandwidth_bps=57600     serialisation rate         queue_bytes=64000
  outages=10-12;30-31.5   blackouts, seconds since the proxy started
  @FILE.toml[#table]      a TOML table (shorthand keys, chain = [...] or model = ...); a table with
                          uplink/downlink sub-tables, like a scenario's links.default, is split by direction

examples:
  # QGroundControl/MAVSDK sends to 14540, PX4 SITL listens on 14580
  formation linkem --listen udpin:0.0.0.0:14540 --to udpout:127.0.0.1:14580 \\
      --uplink "delay_ms=100,loss=0.2" --downlink "delay_ms=100"
  # a scenario's link table, recorded for Wireshark (dropped datagrams: ip.ttl == 0)
  formation linkem --listen udpin:0.0.0.0:14540 --to udpout:127.0.0.1:14580 \\
      --uplink @scenarios/paper_4_circle.toml#links.default --downlink @scenarios/paper_4_circle.toml#links.default \\
      --pcap linkem.pcap

Replies go to the client heard from most recently (like pymavlink's udpin); all clients are listed in the
summary. Datagrams are forwarded unchanged, MAVLink or not; the MAVLink counts are statistics only.
Ctrl-C or SIGTERM stops and prints the summary. Exit status 2 on bad arguments."""


def configure_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--listen", required=True, type=_connection_arg("--listen"), metavar="CONN",
                   help="ground-station side: udpin:HOST:PORT (clients send here) or udpout:HOST:PORT[?bind=HOST:PORT]")
    p.add_argument("--to", required=True, type=_connection_arg("--to"), metavar="CONN",
                   help="vehicle side: udpout:HOST:PORT[?bind=HOST:PORT] (the vehicle's address) or udpin:HOST:PORT")
    p.add_argument("--uplink", type=_fault_arg(UPLINK), default=FaultSpec("ideal"), metavar="FAULTS",
                   help="fault model ground station -> vehicle (default: ideal)")
    p.add_argument("--downlink", type=_fault_arg(DOWNLINK), default=FaultSpec("ideal"), metavar="FAULTS",
                   help="fault model vehicle -> ground station (default: ideal)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="seed of both directions' random streams (default 0; same seed, same drops)")
    p.add_argument("--pcap", metavar="FILE", help="record both directions as they leave the proxy (dropped: TTL 0)")
    p.add_argument("--stats-every", type=_non_negative_float, default=5.0, metavar="S",
                   help="print a statistics line per direction every S seconds (default 5, 0: only the summary)")
    p.add_argument("--duration", type=_non_negative_float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--no-mavlink-stats", action="store_true", help="do not parse the traffic for MAVLink statistics")
    p.set_defaults(fn=run_cli)
    return p


def add_subparser(subparsers: Any) -> argparse.ArgumentParser:
    """Register `linkem` on an argparse subparsers object (the `formation` command)."""
    p = subparsers.add_parser("linkem", help=HELP, description=HELP + ".\n\n" + _usage_text(), epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    return configure_parser(p)


def _usage_text() -> str:
    return ("A proxy: datagrams from the ground station (--listen) go to the vehicle (--to) through the uplink\n"
            "model, the vehicle's replies go back through the downlink model, each with its own seeded stream.")


async def run_proxy(args: argparse.Namespace, out: Callable[[str], None] = print,
                    stop: asyncio.Event | None = None) -> dict:
    """The `linkem` command's body: run until `stop`, SIGINT/SIGTERM or --duration; returns the summary."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    emulator = LinkEmulator(args.listen, args.to, uplink=args.uplink, downlink=args.downlink, seed=args.seed,
                            pcap=args.pcap, mavlink_stats=not args.no_mavlink_stats)
    await emulator.start()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread / not supported
            pass
    try:
        out(f"linkem: ground side {emulator.ground.spec} on {_fmt(emulator.listen_address)}; "
            f"vehicle side {emulator.vehicle.spec} on {_fmt(emulator.vehicle_side_address)}; seed {args.seed}")
        for name in (UPLINK, DOWNLINK):
            out(f"linkem: {name} {emulator.specs[name].describe()}")
        if args.pcap:
            out(f"linkem: recording to {args.pcap}")
        deadline = None if args.duration is None else emulator.run_start_s + args.duration
        every = args.stats_every
        next_stats = emulator.run_start_s + every if every else None
        while not stop.is_set():
            now = loop.time()
            if deadline is not None and now >= deadline:
                break
            wake = min(t for t in (deadline, next_stats, now + 3600.0) if t is not None)
            try:
                await asyncio.wait_for(stop.wait(), max(0.0, wake - now))
            except TimeoutError:
                pass
            if next_stats is not None and loop.time() >= next_stats and not stop.is_set():
                for line in emulator.stats_lines():
                    out(line)
                emulator.flush()
                next_stats += every * max(1, int((loop.time() - next_stats) // every) + 1)
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        summary = emulator.close()
    out(summary_text(summary))
    return summary


def run_cli(args: argparse.Namespace) -> int:
    def out(line: str) -> None:
        print(line, flush=True)
    try:
        asyncio.run(run_proxy(args, out))
    except OSError as exc:
        hint = " (is another proxy or ground station using this port?)" if exc.errno == errno.EADDRINUSE else ""
        print(f"formation linkem: cannot open the sockets or the pcap: {exc}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a Ctrl-C before the handlers were installed
        return 130
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="linkem", description=HELP + ".\n\n" + _usage_text(), epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    return configure_parser(p)


def main(argv: list[str] | None = None) -> int:
    """`python -m tools.linkem ...` (the same as `formation linkem ...`)."""
    args = build_parser().parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
