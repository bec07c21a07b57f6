"""Sans-I/O MAVLink endpoint: one MAVLink link (channel) of one system/component.

Feed it bytes with `receive_datagram(data, source, now)` and get back validated messages; queue
messages with `send()`, and take the datagrams to put on the wire from `datagrams_to_send()`; call
`handle_timers(now)` at `next_deadline()`. It never touches a socket or a clock, so the same object
runs on real UDP (asyncio) and on the virtual-time network.

One endpoint owns, for its link: its sequence number (per link, as PX4 and ArduPilot keep it, so a
peer's loss estimate from sequence gaps is meaningful), one parser per source address, a record per
remote (sysid, compid), a stream table (HEARTBEAT at 1 Hz and whatever the application registers)
and a command tracker.

Addresses are opaque hashable values ((host, port) for UDP). Where a message goes: to the address a
target system was last heard from, otherwise to every known address (the configured remotes plus
every address a valid packet came from), as a MAVLink router would. With signing on, only frames
that verified count as heard: one accepted unsigned (the allow-list) is handed to the application
and changes nothing here (protocol.signing.accepted_unsigned tells the application which it is).
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Iterable

from . import fastcodec
from .codec import FrameParser, mavlink, new_mav
from .commands import CommandTracker, PendingCommand
from .peers import MAX_SOURCES, AddressStats, PeerStats, forget_oldest_source
from .signing import accepted_unsigned
from .streams import MessageProvider, StreamTable

Address = Hashable

# Message ids whose payload names a target system (and component), for "is this for us?".
_TARGETED: dict[int, tuple[bool, bool]] = {
    msg_id: ("target_system" in cls.fieldnames, "target_component" in cls.fieldnames)
    for msg_id, cls in mavlink.mavlink_map.items()
}
_UNTARGETED = (False, False)
_ID_COMMAND_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
ROUTE_HOLD_S = 3.0
"""A sysid's route moves to a new datagram source only after the old one was silent this long (a new
byte-stream connection, TCP, takes the route at once; at a ground station so does a system's
autopilot, compid 1, from a route another of that system's components took)."""
_AUTOPILOT = mavlink.MAV_COMP_ID_AUTOPILOT1
_ID_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT


@dataclass(frozen=True)
class EndpointConfig:
    system_id: int
    """Our MAVLink system id (1-255; a ground station is usually 255)."""
    component_id: int
    """Our component id (1 = autopilot, 190 = MAV_COMP_ID_MISSIONPLANNER for a GCS)."""
    remotes: tuple[Address, ...] = ()
    """Fixed destinations (udpout); addresses learned from incoming packets are added to these."""
    heartbeat_interval_s: float | None = 1.0
    """HEARTBEAT period; None sends none. Applications replace the content with their own provider."""
    mav_type: int = mavlink.MAV_TYPE_GCS
    """Our HEARTBEAT type. A ground station (MAV_TYPE_GCS) commands vehicles' autopilots, so there a
    vehicle's autopilot (compid 1) takes the vehicle's route at once from a camera, gimbal or
    companion computer heard first from another address. Anywhere else the peers are ground stations,
    which have no autopilot: a frame claiming compid 1 from another address must not take their route."""
    autopilot: int = mavlink.MAV_AUTOPILOT_INVALID
    command_timeout_s: float = 1.0
    command_retries: int = 3
    accept_mavlink1: bool = False
    """MAVLink 1 frames are dropped (counted as 'mavlink1') unless this is set."""
    signing: Any = None
    """A protocol.signing.LinkSigner: sign every frame we send and verify every frame we receive
    (drops counted per address as 'unsigned', 'bad_signature', 'replayed', 'stale_timestamp').
    None: no signing."""
    codec: str = "fast"
    """Who packs and decodes the hot messages: "fast" (protocol.fastcodec) or "pymavlink" (all of
    them through pymavlink, the baseline tools/bench/batch.py measures). The same bytes either way."""

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system_id must be 1..255, got {self.system_id}")
        if not 0 <= self.component_id <= 255:
            raise ValueError(f"component_id must be 0..255, got {self.component_id}")
        fastcodec.layouts_for(self.codec)  # a clear error for an unknown choice


class Endpoint:
    def __init__(self, config: EndpointConfig, now: float = 0.0) -> None:
        self.config = config
        self.system_id = config.system_id
        self.component_id = config.component_id
        self.mav = new_mav(config.system_id, config.component_id)  # our encoder; owns our seq
        self.peers: dict[tuple[int, int], PeerStats] = {}
        self.addresses: dict[Address, AddressStats] = {}
        self.drops: Counter[str] = Counter()  # well-formed packets we refuse or do not follow: not_for_us, bad_sysid, own_echo, route_kept, ack_wrong_source
        self.packets_sent = 0
        self.bytes_sent = 0
        self.forwarded = 0  # frames of our system's other components sent on their behalf (forward())
        self.commands = CommandTracker(config.command_timeout_s, config.command_retries)
        self.streams = StreamTable()
        self.on_valid_packet: Callable[[bytes, float], None] | None = None  # tap for recorders (.tlog): (frame, now)
        self._parsers: dict[Address, FrameParser] = {}
        self._forgotten: Counter[str] = Counter()  # drops of source addresses no longer kept
        self._routes: dict[int, Address] = {}
        self._route_heard_s: dict[int, float] = {}
        self._route_by_other: set[int] = set()  # sysids whose route a component other than the autopilot took
        self._autopilot_takes_route = config.mav_type == mavlink.MAV_TYPE_GCS
        self._remotes: tuple[Address, ...] = tuple(config.remotes)
        self._broadcast: tuple[Address, ...] = ()
        self._rebuild_broadcast()
        self._outbox: list[tuple[bytes, Address]] = []
        self._sign = config.signing.sign if config.signing is not None else None
        self._verifier = config.signing.verifier if config.signing is not None else None
        self.layouts = fastcodec.layouts_for(config.codec)
        if config.heartbeat_interval_s is not None:
            self.streams.register(_ID_HEARTBEAT, self._default_heartbeat, config.heartbeat_interval_s, now)

    # ----------------------------------------------------------------- receiving
    def receive_datagram(self, data: bytes, source: Address, now: float) -> list[mavlink.MAVLink_message]:
        """Validated messages for us in one datagram (UDP: a datagram holds whole packets)."""
        return self._receive(data, source, now, True)

    def receive_bytes(self, data: bytes, source: Address, now: float) -> list[mavlink.MAVLink_message]:
        """Same for a byte stream (TCP, serial), where a packet may continue in the next chunk."""
        return self._receive(data, source, now, False)

    def _receive(self, data: bytes, source: Address, now: float, datagram: bool) -> list[mavlink.MAVLink_message]:
        parser = self._parsers.get(source)
        if parser is None:
            if len(self._parsers) >= MAX_SOURCES:
                forget_oldest_source(self._parsers, self.addresses, set(self._routes.values()), self._forgotten)
            parser = self._parsers[source] = FrameParser(datagram, self.config.accept_mavlink1, self._verifier,
                                                         self.layouts)
            self.addresses[source] = AddressStats(drops=parser.drops)
        stats = self.addresses[source]
        stats.datagrams += 1
        stats.bytes += len(data)
        return self.receive_messages(parser.feed(data, now), source, now, stream=not datagram)

    def receive_messages(self, msgs: list, source: Address, now: float,
                         stream: bool = False) -> list[mavlink.MAVLink_message]:
        """Accept messages another parser already validated (a link shared by many endpoints
        parses each datagram once and hands each endpoint its messages)."""
        out = []
        log, peers, routes = self.on_valid_packet, self.peers, self._routes
        verifying = self._verifier is not None
        for m in msgs:
            header = m._header
            src_sys, src_comp, msg_id = header.srcSystem, header.srcComponent, header.msgId
            if src_sys == 0:
                self.drops["bad_sysid"] += 1
                continue
            if src_sys == self.system_id and src_comp == self.component_id:
                self.drops["own_echo"] += 1  # our own packet looped back (shared links)
                continue
            if log is not None:
                log(m._msgbuf, now)
            peer = peers.get((src_sys, src_comp))
            if verifying and accepted_unsigned(m):
                # Signing is on and this frame was accepted unsigned (the allow-list): anyone's claim.
                # Handed to the application; it moves no route, peer record, broadcast set or command.
                pass
            elif peer is not None and routes.get(src_sys) == source:
                # The usual packet: a known peer on its live route (what _observe_peer does, inline).
                peer.observe(header.seq, now)
                peer.address = source
                peer.by_type[msg_id] += 1
                self._route_heard_s[src_sys] = now
            else:
                self._observe_peer(src_sys, src_comp, header.seq, msg_id, source, now, stream)
            has_ts, has_tc = _TARGETED.get(msg_id, _UNTARGETED)
            if has_ts:
                ts = m.target_system
                if ts != 0 and ts != self.system_id:
                    self.drops["not_for_us"] += 1
                    continue
                if has_tc and ts != 0 and m.target_component not in (0, self.component_id):
                    self.drops["not_for_us"] += 1
                    continue
            if msg_id == _ID_COMMAND_ACK and not (verifying and accepted_unsigned(m)):
                if self._routes.get(src_sys) == source:
                    self.commands.on_ack(m, src_sys, src_comp, now)
                else:
                    self.drops["ack_wrong_source"] += 1  # not from where that system lives
            out.append(m)
        return out

    def _observe_peer(self, sysid: int, compid: int, seq: int, msg_id: int, source: Address, now: float,
                      stream: bool = False) -> None:
        peer = self.peers.get((sysid, compid))
        if peer is None:
            peer = self.peers[(sysid, compid)] = PeerStats(sysid, compid, source, now, now, seq)
        else:
            peer.observe(seq, now)
            peer.address = source
        peer.by_type[msg_id] += 1
        route = self._routes.get(sysid)
        if route == source:
            self._route_heard_s[sysid] = now
            if compid == _AUTOPILOT:
                self._route_by_other.discard(sysid)  # the autopilot lives there too
        elif (route is None or stream or now - self._route_heard_s[sysid] > ROUTE_HOLD_S
              or (compid == _AUTOPILOT and sysid in self._route_by_other)):
            # First heard, the old address went quiet (a restart), a new byte-stream connection
            # (TCP: a handshake, not a spoofable datagram; the newest connection is the live one), or
            # (at a ground station) the autopilot, whose route a camera or companion computer heard
            # first had taken: commands and setpoints are for the autopilot.
            self._routes[sysid] = source
            self._route_heard_s[sysid] = now
            if compid == _AUTOPILOT:
                self._route_by_other.discard(sysid)
            elif self._autopilot_takes_route:
                self._route_by_other.add(sysid)
            self._rebuild_broadcast()
        else:
            # Another address claims a sysid whose route is alive: a second system with the same id
            # or a forgery. Keep sending where the live one is; one packet must not redirect us.
            self.drops["route_kept"] += 1

    @property
    def malformed(self) -> Counter:
        """Drop reasons summed over all source addresses."""
        total: Counter = Counter(self._forgotten)
        for stats in self.addresses.values():
            total.update(stats.drops)
        return total

    # ----------------------------------------------------------------- sending
    def send(self, msg: mavlink.MAVLink_message, target_system: int | None = None) -> None:
        """Encode with our ids and next sequence number; queue for the target (or everyone)."""
        mav = self.mav
        data = fastcodec.pack(msg, mav, self.layouts)
        if self._sign is not None:
            data = self._sign(data)  # protocol/signing.py: on the packed bytes
        mav.seq = (mav.seq + 1) & 0xFF
        self.packets_sent += 1
        self.bytes_sent += len(data)
        outbox = self._outbox
        if target_system is not None:
            address = self._routes.get(target_system)
            if address is not None:
                outbox.append((data, address))
                return
        for address in self._broadcast:
            outbox.append((data, address))

    def forward(self, frame: bytes, target_system: int | None = None) -> None:
        """Queue a frame another component of our system packed, as a MAVLink router forwards it:
        to the target's route, otherwise to every destination. Not counted as ours."""
        self.forwarded += 1
        address = self._routes.get(target_system) if target_system is not None else None
        if address is not None:
            self._outbox.append((frame, address))
            return
        for address in self._broadcast:
            self._outbox.append((frame, address))

    def datagrams_to_send(self) -> list[tuple[bytes, Address]]:
        out = self._outbox
        if not out:
            return []  # asked after every tick and datagram: most of the time there is nothing
        self._outbox = []
        return out

    def add_remote(self, address: Address) -> None:
        """A fixed destination (udpout, tcp): broadcasts go there even before anything was heard."""
        if address not in self._remotes:
            self._remotes = (*self._remotes, address)
            self._rebuild_broadcast()

    def remove_remote(self, address: Address) -> None:
        """A destination went away (a TCP client hung up): nothing goes there any more, neither
        broadcasts nor replies to the systems last heard there (they take a route again when heard)."""
        gone = [sysid for sysid, route in self._routes.items() if route == address]
        for sysid in gone:
            del self._routes[sysid]
            self._route_heard_s.pop(sysid, None)
            self._route_by_other.discard(sysid)
        if address in self._remotes or gone:
            self._remotes = tuple(a for a in self._remotes if a != address)
            self._rebuild_broadcast()

    def _rebuild_broadcast(self) -> None:
        self._broadcast = tuple(dict.fromkeys((*self._remotes, *self._routes.values())))

    def destinations(self) -> tuple[Address, ...]:
        return self._broadcast

    def address_of(self, system_id: int) -> Address | None:
        return self._routes.get(system_id)

    # ----------------------------------------------------------------- timers
    def next_deadline(self) -> float | None:
        a, b = self.streams.next_deadline(), self.commands.next_deadline()
        if a is None:
            return b
        return a if b is None or a < b else b

    def handle_timers(self, now: float) -> None:
        for stream in self.streams.due(now):
            msg = stream.provider(now)
            if msg is not None:
                self.send(msg)
        for pending, msg in self.commands.due(now):
            self.send(msg, pending.target_system)

    # ----------------------------------------------------------------- streams
    def register_stream(self, msg_id: int, provider: MessageProvider, default_interval_s: float | None,
                        now: float) -> None:
        """Make `msg_id` available for streaming/requests; streamed at the default interval if given."""
        self.streams.register(msg_id, provider, default_interval_s, now)

    def set_message_interval(self, msg_id: int, interval_us: float, now: float) -> bool:
        return self.streams.set_interval(msg_id, interval_us, now)

    def handle_stream_command(self, cmd: mavlink.MAVLink_message, now: float) -> int | None:
        """Serve MAV_CMD_SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE.

        Returns the MAV_RESULT to ACK with, or None if `cmd` is not one of these."""
        command = cmd.command
        msg_id = int(cmd.param1) if abs(cmd.param1) < 1 << 24 else -1  # NaN, inf, absurd -> invalid
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if not abs(cmd.param2) < 2 ** 31 - 1:  # NaN, inf, beyond MESSAGE_INTERVAL's int32 us
                return mavlink.MAV_RESULT_DENIED
            ok = self.streams.set_interval(msg_id, cmd.param2, now)
            return mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_UNSUPPORTED
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            if self.streams.provider(msg_id) is None:
                return mavlink.MAV_RESULT_UNSUPPORTED
            interval_s = self.streams.interval_s(msg_id)
            interval_us = -1 if interval_s is None else int(round(interval_s * 1e6))
            self.send(mavlink.MAVLink_message_interval_message(msg_id, interval_us), cmd.get_srcSystem())
            return mavlink.MAV_RESULT_ACCEPTED
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            provider = self.streams.provider(msg_id)
            msg = provider(now) if provider is not None else None
            if msg is None:
                return mavlink.MAV_RESULT_UNSUPPORTED
            self.send(msg, cmd.get_srcSystem())
            return mavlink.MAV_RESULT_ACCEPTED
        return None

    def _default_heartbeat(self, now: float) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_heartbeat_message(self.config.mav_type, self.config.autopilot, 0, 0,
                                                 mavlink.MAV_STATE_ACTIVE, 3)

    # ----------------------------------------------------------------- commands
    def command_long(self, target_system: int, target_component: int, command: int, params: Iterable[float],
                     now: float, timeout_s: float | None = None) -> PendingCommand:
        p = [float(x) for x in params] + [0.0] * 7
        if len(p) > 14:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")

        def build(attempt: int) -> mavlink.MAVLink_message:
            return mavlink.MAVLink_command_long_message(target_system, target_component, command,
                                                        min(attempt, 255), *p[:7])

        return self._start_command(command, target_system, target_component, build, now, timeout_s)

    def command_int(self, target_system: int, target_component: int, command: int, frame: int,
                    params: Iterable[float] = (), x: int = 0, y: int = 0, z: float = 0.0,
                    now: float = 0.0, timeout_s: float | None = None) -> PendingCommand:
        p = ([float(v) for v in params] + [0.0] * 4)[:4]

        def build(attempt: int) -> mavlink.MAVLink_message:
            return mavlink.MAVLink_command_int_message(target_system, target_component, frame, command,
                                                       0, 0, *p, x, y, z)

        return self._start_command(command, target_system, target_component, build, now, timeout_s)

    def _start_command(self, command, target_system, target_component, build, now, timeout_s) -> PendingCommand:
        pending = self.commands.start(command, target_system, target_component, build, now, timeout_s)
        self.send(build(0), target_system)
        return pending

    def ack(self, cmd: mavlink.MAVLink_message, result: int, progress: int = 0, result_param2: int = 0) -> None:
        """Answer a COMMAND_LONG / COMMAND_INT we received."""
        src_sys, src_comp = cmd.get_srcSystem(), cmd.get_srcComponent()
        self.send(mavlink.MAVLink_command_ack_message(cmd.command, result, progress, result_param2, src_sys, src_comp),
                  src_sys)
