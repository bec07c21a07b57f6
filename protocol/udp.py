"""Real-time driver: endpoints on asyncio sockets (UDP in/out, TCP client, TCP server).

The only module besides the clocks that touches sockets and wall-clock time. Fault models apply
per direction: `faults_out` to what we send, `faults_in` to what we receive (so one side can give a
link both uplink and downlink faults without the other side's help); delayed datagrams are
delivered with `loop.call_at`. Each direction draws from its own random stream.

`open_link` puts one endpoint on a connection; `open_shared_link` puts many systems on one socket
(QGroundControl style), parsing each datagram once.

A TCP server (`tcpin:`, as ArduPilot SITL serves its SERIAL0) takes any number of clients: each is a
byte stream of its own, addressed by its peer address; while connected it is one of the endpoint's
fixed destinations (it hears the heartbeat and telemetry before it says anything), and it stops
being one when it hangs up.
"""
from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import numpy as np

from .commands import CommandResult, PendingCommand
from .connstr import ConnectionSpec, parse_connection
from .endpoint import Endpoint
from .runner import (Address, EndpointRunner, LinkPath, MessagesHandler, PacketLog, PacketRecorder,
                     SharedLinkRunner)

TCP_RECONNECT_S = 1.0
CLIENT_BUFFER_BYTES = 256 << 10
"""tcpin: unsent bytes kept for one client before its frames are dropped (a few seconds of telemetry)."""


DRAIN_MAX_DATAGRAMS = 64
"""Datagrams read per wake-up of a UDP socket before the loop runs other work."""
RECEIVE_BUFFER_BYTES = 4 << 20
"""Asked for every UDP socket (Linux caps it at net.core.rmem_max, often 208 KiB; see
docs/connecting.md). One ground-station socket may carry hundreds of vehicles: at the default,
a 250-vehicle burst of small datagrams (~1 KiB of kernel memory each) already overflows it."""


class _DatagramSocket:
    """A non-blocking UDP socket on the event loop, read by draining.

    asyncio's datagram transport reads one datagram per wake-up and wraps every send in buffer
    bookkeeping; a ground station with hundreds of vehicle links receives thousands of datagrams a
    second, so here one wake-up reads everything queued (up to DRAIN_MAX_DATAGRAMS) and a send is
    one `sendto`. UDP semantics stay: a send the kernel cannot take now is lost (and counted)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, address: tuple, link: "_SocketLink") -> None:
        family = socket.AF_INET6 if ":" in str(address[0]) else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
            except OSError:
                pass  # Linux caps the size silently; some systems refuse it (ENOBUFS): keep their default
            sock.bind(address)
        except OSError:
            sock.close()
            raise
        self._sock, self._loop, self._link = sock, loop, link
        self._closing = False
        loop.add_reader(sock.fileno(), self._drain)

    def _drain(self) -> None:
        recv, received = self._sock.recvfrom, self._link._received
        for _ in range(DRAIN_MAX_DATAGRAMS):
            try:
                data, addr = recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # ICMP port unreachable and the like: the peer is not (yet) listening. Count, carry on.
                self._link.socket_errors += 1
                continue
            received(data, addr[:2])

    def sendto(self, data: bytes, address: Address) -> None:
        self._sock.sendto(data, address)

    def get_extra_info(self, name: str) -> Any:
        return self._sock.getsockname() if name == "sockname" else None

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if not self._closing:
            self._closing = True
            self._loop.remove_reader(self._sock.fileno())
            self._sock.close()


class _Stream(asyncio.Protocol):
    def __init__(self, link: "_SocketLink") -> None:
        self.link = link

    def data_received(self, data: bytes) -> None:
        self.link._received(data, self.link.spec.address, stream=True)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._tcp_lost()


class _ServerStream(asyncio.Protocol):
    """One client of a TCP server link."""

    def __init__(self, link: "_SocketLink") -> None:
        self.link = link
        self.peer: Address | None = None

    def connection_made(self, transport) -> None:
        self.peer = transport.get_extra_info("peername")[:2]
        self.link._client_connected(self.peer, transport)

    def data_received(self, data: bytes) -> None:
        self.link._received(data, self.peer, stream=True)

    def connection_lost(self, exc: Exception | None) -> None:
        self.link._client_lost(self.peer)


class _SocketLink:
    """A socket, the two fault/capture paths around it, and a receiver (`self.runner`)."""

    def __init__(self, spec: ConnectionSpec, *, faults_out: Any = None, faults_in: Any = None,
                 rng: np.random.Generator | None = None, pcap: PacketRecorder | None = None,
                 run_start_s: float | None = None) -> None:
        self.loop = asyncio.get_running_loop()
        self.spec = spec
        self.socket_errors = 0
        self.connect_error: OSError | None = None  # tcp: why the first connection attempt failed
        self.runner: Any = None
        self._transport: asyncio.BaseTransport | None = None
        self._closed = False
        # Loop time of the run's t = 0 (fault models' outage windows count from it): share one
        # value across all links of a run.
        self.run_start_s = self.loop.time() if run_start_s is None else run_start_s
        self.epoch_offset_s = time.time() - self.loop.time()  # loop time -> UNIX time, for recordings
        if (faults_out is not None or faults_in is not None) and rng is None:
            raise ValueError("fault models need a seeded rng")
        rng_out, rng_in = rng.spawn(2) if rng is not None else (None, None)  # one stream per direction
        self.out_path = LinkPath(self.loop, self._sendto, faults_out, rng_out, pcap, self.epoch_offset_s,
                                 self.run_start_s)
        self.in_path = LinkPath(self.loop, self._to_receiver, faults_in, rng_in, pcap, self.epoch_offset_s,
                                self.run_start_s)
        self.local_address: tuple[str, int] | None = None
        self._clients: dict[Address, asyncio.Transport] = {}  # tcpin: connected clients by peer address
        self._reconnect_task: asyncio.Task | None = None
        self.client_frames_dropped = 0  # tcpin: frames not queued for a client that stopped reading
        self._server: asyncio.AbstractServer | None = None

    async def _open(self) -> None:
        spec = self.spec
        if spec.kind == "tcp":
            try:
                await self._connect_tcp()
            except OSError as exc:
                # The server is not up yet (SITL still starting, a vehicle rebooting): keep trying
                # every TCP_RECONNECT_S, as MAVProxy does; the caller may report `connect_error`.
                self.connect_error = exc
                self._tcp_lost()
            return
        if spec.kind == "tcpin":
            self._server = await self.loop.create_server(lambda: _ServerStream(self), spec.host, spec.port,
                                                         reuse_address=True)
            self.local_address = self._server.sockets[0].getsockname()[:2]
            return
        local = spec.address if spec.kind == "udpin" else (spec.bind or ("0.0.0.0", 0))
        transport = _DatagramSocket(self.loop, local, self)
        self._transport = transport
        self.local_address = transport.get_extra_info("sockname")[:2]

    async def _connect_tcp(self) -> None:
        transport, _ = await self.loop.create_connection(lambda: _Stream(self), self.spec.host, self.spec.port)
        self._transport = transport
        self.local_address = transport.get_extra_info("sockname")[:2]

    def _tcp_lost(self) -> None:
        self._transport = None
        if not self._closed:
            self.loop.call_later(TCP_RECONNECT_S, self._reconnect)

    def _client_connected(self, peer: Address, transport) -> None:
        if self._closed:
            transport.close()
            return
        self._clients[peer] = transport
        self._on_client(peer, True)

    def _client_lost(self, peer: Address) -> None:
        if self._clients.pop(peer, None) is not None:
            self._on_client(peer, False)

    def _on_client(self, peer: Address, connected: bool) -> None:
        """A TCP client came or went (the link's endpoints learn it as a destination)."""

    def _reconnect(self) -> None:
        if self._closed:
            return

        async def attempt() -> None:
            try:
                await self._connect_tcp()
            except OSError:
                self._tcp_lost()

        self._reconnect_task = self.loop.create_task(attempt())  # kept: the loop holds tasks only weakly

    # datagram plumbing: receiver -> out_path -> socket; socket -> in_path -> receiver
    def _transmit(self, data: bytes, dst: Address) -> None:
        self.out_path.push(data, self._local_for(dst), dst)

    def _local_for(self, peer: Address) -> Address:
        # A socket bound to 0.0.0.0 talks to a loopback peer from 127.0.0.1; say so in captures.
        local = self.local_address
        if local is not None and local[0] == "0.0.0.0" and isinstance(peer, tuple):
            return (peer[0], local[1])
        return local

    def _sendto(self, data: bytes, src: Address, dst: Address) -> bool:
        transport = self._transport if self.spec.kind != "tcpin" else self._server
        if transport is None or (self.spec.kind != "tcpin" and transport.is_closing()):
            return False  # reconnecting: counted as not sent, not recorded as delivered
        if self.spec.kind == "tcp":
            transport.write(data)
            return True
        if self.spec.kind == "tcpin":
            client = self._clients.get(dst)
            if client is None or client.is_closing():
                return False  # that client hung up
            if client.get_write_buffer_size() > CLIENT_BUFFER_BYTES:
                # A client that stopped reading (a suspended MAVProxy): lose what it cannot take, as
                # a radio would, instead of buffering 50 Hz telemetry without end.
                self.client_frames_dropped += 1
                return False
            client.write(data)
            return True
        try:
            transport.sendto(data, dst)
        except OSError:  # no route, peer's ICMP error, or the send buffer full: lost, counted
            self.socket_errors += 1
            return False
        return True

    def _received(self, data: bytes, addr: Address, stream: bool = False) -> None:
        if self.runner is None:
            return
        if stream:
            # A byte stream has no datagram boundaries to drop or delay as units: deliver as is.
            self.runner.deliver(data, addr, stream=True)
            return
        self.in_path.push(data, addr, self._local_for(addr))

    def _to_receiver(self, data: bytes, src: Address, dst: Address) -> bool:
        self.runner.deliver(data, src)
        return True

    def close(self) -> None:
        self._closed = True
        if self.runner is not None:
            self.runner.close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._server is not None:
            self._server.close()
            self._server = None
        for client in list(self._clients.values()):
            client.close()
        self._clients.clear()


class MavlinkLink(_SocketLink):
    """One endpoint on one connection. Create with `await open_link(...)`."""

    def __init__(self, endpoint: Endpoint, spec: ConnectionSpec, **options: Any) -> None:
        super().__init__(spec, **options)
        self.endpoint = endpoint

    def _start(self, on_messages: MessagesHandler | None, tlog: PacketLog | None, timers: bool) -> None:
        # Only once the socket exists: the first heartbeat is due at once and must not be lost.
        self.runner = EndpointRunner(self.endpoint, self.loop, self._transmit, on_messages, tlog,
                                     self.epoch_offset_s, timers)

    def _on_client(self, peer: Address, connected: bool) -> None:
        if connected:
            self.endpoint.add_remote(peer)
        else:
            self.endpoint.remove_remote(peer)

    def send(self, msg, target_system: int | None = None) -> None:
        self.runner.send(msg, target_system)

    def flush(self) -> None:
        self.runner.flush()

    async def wait(self, pending: PendingCommand) -> CommandResult:
        """Await a command started on this link (see command_long / command_int)."""
        future: asyncio.Future = self.loop.create_future()
        pending.add_done_callback(lambda result: future.done() or future.set_result(result))
        return await future

    async def command_long(self, target_system: int, target_component: int, command: int, params=(),
                           timeout_s: float | None = None) -> CommandResult:
        return await self.wait(self.runner.command_long(target_system, target_component, command, params, timeout_s))

    async def command_int(self, target_system: int, target_component: int, command: int, frame: int, params=(),
                          x: int = 0, y: int = 0, z: float = 0.0, timeout_s: float | None = None) -> CommandResult:
        return await self.wait(self.runner.command_int(target_system, target_component, command, frame, params,
                                                       x, y, z, timeout_s))

    def close(self) -> None:
        super().close()
        self.endpoint.commands.cancel_all(self.loop.time())


class SharedMavlinkLink(_SocketLink):
    """Many systems on one socket. Create with `await open_shared_link(...)`, then `add()` endpoints."""

    def _start(self) -> None:
        self.runner = SharedLinkRunner(self.loop, self._transmit, self.epoch_offset_s)

    def add(self, endpoint: Endpoint, on_messages: MessagesHandler | None = None,
            tlog: PacketLog | None = None, timers: bool = True) -> EndpointRunner:
        if self.spec.kind in ("udpout", "tcp"):
            endpoint.add_remote(self.spec.address)
        for peer in self._clients:
            endpoint.add_remote(peer)
        return self.runner.add(endpoint, on_messages, tlog, timers)

    def _on_client(self, peer: Address, connected: bool) -> None:
        for runner in self.runner.runners.values():
            if connected:
                runner.endpoint.add_remote(peer)
            else:
                runner.endpoint.remove_remote(peer)


async def _resolved(spec: ConnectionSpec) -> ConnectionSpec:
    """Destinations as IPv4 literals, so replies (which come from an IP) match the fixed remote."""
    if spec.kind == "udpin":
        return spec
    infos = await asyncio.get_running_loop().getaddrinfo(spec.host, spec.port, family=socket.AF_INET,
                                                         type=socket.SOCK_DGRAM)
    if not infos:
        raise OSError(f"cannot resolve {spec.host!r}")
    return ConnectionSpec(spec.kind, infos[0][4][0], spec.port, spec.bind)


async def open_link(connection: str | ConnectionSpec, endpoint: Endpoint, on_messages: MessagesHandler | None = None,
                    *, tlog: PacketLog | None = None, timers: bool = True, **options: Any) -> MavlinkLink:
    """Open `connection` for `endpoint`. Options: faults_out, faults_in, rng, tlog, pcap, run_start_s;
    timers=False when the caller drives the endpoint's timers (EndpointRunner.poll)."""
    spec = await _resolved(parse_connection(connection) if isinstance(connection, str) else connection)
    link = MavlinkLink(endpoint, spec, **options)
    if spec.kind in ("udpout", "tcp"):
        endpoint.add_remote(spec.address)
    await link._open()
    link._start(on_messages, tlog, timers)
    return link


async def open_shared_link(connection: str | ConnectionSpec, **options: Any) -> SharedMavlinkLink:
    spec = await _resolved(parse_connection(connection) if isinstance(connection, str) else connection)
    link = SharedMavlinkLink(spec, **options)
    await link._open()
    link._start()
    return link
