"""`formation mesh-relay`: the inter-vehicle radio mesh in real time, on one UDP socket.

    formation mesh-relay --scenario paper_4_circle [--stats mesh.json] [--lifeline-fd FD]
    formation mesh-relay --range-m 10 --seed 1            # a bare relay, no scenario

Every mesh node (vehicle i's formation companion on 127.0.0.1:25000+i, the ground station's mesh
radio on 26001) sends all its mesh datagrams here (127.0.0.1:26000, protocol/layout.py); the relay
decides who hears each one and when (protocol/mesh.py MeshRelay: range, ground nodes, targeted
frames, a fault model and seeded stream per directed pair) and sends it on from this socket, byte for
byte, delayed with `loop.call_at`. Models see run time (seconds since the relay started).

--scenario FILE (or a shipped name): its [mesh] table, geo_origin, seed, vehicle sysids and ground
station sysid. The default radio range is the law's sensing range, plus its hysteresis margin when the
neighbour sets keep edges that far (the companions must hear a neighbour as long as they keep it).
--range-m and --seed override. Without a scenario --range-m is required (the origin: --origin).

Prints "mesh relay listening on HOST:PORT" once bound. Stops on SIGINT, SIGTERM or SIGHUP, after
--duration, or when the process that started it is gone (--lifeline-fd, protocol/lifeline.py);
--stats FILE then receives the relay's report (JSON, written atomically): counters, nodes, and per
directed pair sent, delivered, lost, out_of_range, delay. Exit status 0, or 2 on bad input or a
socket that cannot be bound.
"""
from __future__ import annotations

import argparse
import asyncio
import errno
import signal
import sys
from dataclasses import replace
from typing import Callable

from protocol import eventloop, layout, lifeline
from protocol.atomicfile import write_json
from protocol.geo import GeoOrigin
from protocol.mesh import MeshRelay, MeshSpec

HELP = "the inter-vehicle radio mesh: range, loss and delay between the companions' mesh radios"
READY = "mesh relay listening on {host}:{port}"


def scenario_mesh(name_or_path: str) -> tuple[MeshSpec, GeoOrigin, int]:
    """(spec, geo origin, seed) of a scenario: its [mesh] table as the scenario resolved it."""
    from gcs.scenario import load, locate
    scenario = load(locate(name_or_path))
    return scenario.mesh, scenario.geo_origin, scenario.seed


class RelayProtocol(asyncio.DatagramProtocol):
    """The socket glue: each datagram to the relay core, each output sent at its time from this socket."""

    def __init__(self, relay: MeshRelay, loop: asyncio.AbstractEventLoop) -> None:
        self.relay = relay
        self.loop = loop
        self.transport: asyncio.DatagramTransport | None = None
        self.sent = 0
        self.pending = 0  # delayed sends not yet made
        self.not_sent = 0  # due after the socket closed
        self.socket_errors = 0

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        now = self.loop.time()
        for deliver_at, destination, datagram in self.relay.receive(data, addr, now):
            if deliver_at <= now:
                self._send(datagram, destination, False)
            else:
                self.pending += 1
                self.loop.call_at(deliver_at, self._send, datagram, destination, True)

    def _send(self, datagram: bytes, destination, delayed: bool) -> None:
        if delayed:
            self.pending -= 1
        if self.transport is None or self.transport.is_closing():
            self.not_sent += 1
            return
        self.transport.sendto(datagram, destination)
        self.sent += 1

    def error_received(self, exc: Exception) -> None:
        self.socket_errors += 1  # e.g. ICMP port unreachable: a node that is not (yet) listening


def report(relay: MeshRelay, proto: RelayProtocol, listen: tuple[str, int], run_s: float) -> dict:
    return {"listen": f"{listen[0]}:{listen[1]}", "run_s": round(run_s, 3), "sent": proto.sent,
            "pending_at_exit": proto.pending, "not_sent": proto.not_sent, "socket_errors": proto.socket_errors,
            **relay.as_dict()}


async def serve(args: argparse.Namespace, out: Callable[[str], None] = print,
                stop: asyncio.Event | None = None) -> dict:
    """Run the relay until `stop`, a signal, --duration or the lifeline; returns the report."""
    loop = asyncio.get_running_loop()
    stop = stop or asyncio.Event()
    if args.lifeline_fd is not None:
        lifeline.check_fd(args.lifeline_fd)  # before the port is bound
    spec, geo, seed = args.mesh
    start_s = loop.time()
    relay = MeshRelay(spec, geo, seed, run_start_s=start_s)
    transport, proto = await loop.create_datagram_endpoint(lambda: RelayProtocol(relay, loop),
                                                           local_addr=(args.host, args.port))
    listen = transport.get_extra_info("sockname")[:2]
    why: list[str] = []
    installed = []
    for sig in eventloop.stop_signals((signal.SIGINT, signal.SIGTERM, signal.SIGHUP)):  # not SIGHUP under nohup
        loop.add_signal_handler(sig, stop.set)
        installed.append(sig)
    if args.lifeline_fd is not None:
        def gone() -> None:
            why.append(f"the process that started it is gone (lifeline fd {args.lifeline_fd} closed)")
            stop.set()
        lifeline.watch(loop, args.lifeline_fd, gone)
    if args.duration is not None:
        loop.call_later(args.duration, stop.set)
    try:
        out(READY.format(host=listen[0], port=listen[1]))
        await stop.wait()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        transport.close()
        summary = report(relay, proto, listen, loop.time() - start_s)
        if args.stats:
            write_json(args.stats, summary)
    if why:
        try:
            print(f"mesh-relay: {why[0]}; stopped", file=sys.stderr, flush=True)
        except OSError:  # stderr was a pipe to that process
            pass
    return summary


def _mesh_of(args: argparse.Namespace) -> tuple[MeshSpec, GeoOrigin, int]:
    if args.scenario:
        spec, geo, seed = scenario_mesh(args.scenario)
    else:
        if args.range_m is None:
            raise ValueError("--range-m: needed without --scenario (the radio range between vehicles, m)")
        spec, geo, seed = MeshSpec(comm_range_m=args.range_m), args.origin, 0
    if args.range_m is not None:
        spec = replace(spec, comm_range_m=args.range_m)  # validated again (e.g. against distance_loss.from_m)
    if args.seed is not None:
        seed = args.seed
    if seed < 0:
        raise ValueError(f"--seed: must be a non-negative integer, got {seed}")
    return spec, geo, seed


def run_cli(args: argparse.Namespace) -> int:
    try:
        args.mesh = _mesh_of(args)
        eventloop.run(serve(args, lambda line: print(line, flush=True)), args.event_loop)
    except ValueError as exc:  # ScenarioError, MeshConfigError, a bad --lifeline-fd: say what, no traceback
        print(f"mesh-relay: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        hint = " (is another mesh relay running?)" if exc.errno == errno.EADDRINUSE else ""
        print(f"mesh-relay: cannot bind {args.host}:{args.port}: {exc}{hint}", file=sys.stderr)
        return 2
    return 0


def _origin(text: str) -> GeoOrigin:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT_AMSL, got {text!r}") from None
    return GeoOrigin(lat, lon, alt)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario file or shipped name: its [mesh] table, geo "
                   "origin, seed and sysids")
    p.add_argument("--range-m", type=float, metavar="M", help="radio range between vehicles, m (overrides the "
                   "scenario's; required without one)")
    p.add_argument("--seed", type=int, help="seed of the pairs' random streams (default: the scenario's, else 0)")
    p.add_argument("--origin", type=_origin, default=GeoOrigin(), metavar="LAT,LON,ALT",
                   help="geo origin without a scenario (default PX4 SITL's home)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=layout.MESH_RELAY_PORT,
                   help=f"UDP port to bind (default {layout.MESH_RELAY_PORT})")
    p.add_argument("--stats", metavar="FILE", help="write the relay's report (JSON) here at exit")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until a signal)")
    p.add_argument("--lifeline-fd", type=int, metavar="FD",
                   help="read end of a pipe whose write end only the starting process holds: exit when it closes")
    eventloop.add_argument(p)
    p.set_defaults(fn=run_cli)


def main(argv: list[str] | None = None) -> int:
    """`python -m tools.mesh_relay ...` (the same as `formation mesh-relay ...`)."""
    p = argparse.ArgumentParser(prog="mesh-relay", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
