"""`vehicle-sim`: run N simulated quadrotors, each a MAVLink endpoint on UDP, in real time.

    vehicle-sim --count 4                      # PX4 SITL ports: vehicle i listens on 14580+i,
                                               # sends to the ground station on 14540+i
    vehicle-sim --count 4 --autopilot ardupilot
    vehicle-sim --count 20 --shared udpout:127.0.0.1:14550   # all on one link (QGroundControl)
    vehicle-sim --count 4 --autopilot ardupilot --tcp   # ArduPilot SITL's layout: vehicle i serves
                                               # TCP on 127.0.0.1:5760+10i (gcs --connect tcp:...)
    vehicle-sim --count 100 --first-index 100  # a second host serving vehicles 100..199
    vehicle-sim --count 4 --signing-key fleet.key  # MAVLink 2 signing (key: `formation keygen fleet.key`)
    vehicle-sim --count 4 --components camera,companion   # each vehicle also carries a camera (compid 100)
                                               # and a companion computer (191), heartbeats and all
    vehicle-sim --count 4 --onboard-links      # also an onboard link per vehicle for a companion computer:
                                               # udpin on 14280+i (PX4 SITL's onboard payload port), its own
                                               # streams (HEARTBEAT, HOME_POSITION until asked), replies to its sender

Ctrl-C, SIGTERM or SIGHUP stops cleanly (exit 0); an unexpected error stops the host with a message (exit 4).
With --lifeline-fd (how `formation run` starts it) it also stops, with one line on stderr, once the
process that started it is gone, even by kill -9: after --lifeline-grace seconds of the vehicles'
own failsafes, or as soon as every vehicle is disarmed on the ground.
It writes no logs (the ground station records the traffic). Port layout for more than 40 vehicles:
see protocol/layout.py.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
import time
import traceback
from typing import Awaitable, Callable

from protocol import eventloop, layout, lifeline
from protocol.components import KINDS, parse_kinds
from protocol.geo import GeoOrigin
from protocol.signing import DEFAULT_ALLOW_UNSIGNED, load_key_file
from protocol.udp import open_link, open_shared_link

from . import orphaned
from .host import HostConfig, VehicleHost, grid_spawn


def parse_spawn(text: str) -> list[list[float]]:
    """'x,y;x,y;...' or 'x,y,z;...' in world NED metres."""
    points = []
    for k, item in enumerate(filter(None, (p.strip() for p in text.split(";")))):
        try:
            values = [float(v) for v in item.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"--spawn point {k + 1} {item!r}: not numbers") from None
        if len(values) not in (2, 3):
            raise argparse.ArgumentTypeError(f"--spawn point {k + 1} {item!r}: give x,y or x,y,z")
        points.append(values + [0.0] * (3 - len(values)))
    return points


def parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param {text!r}: use NAME=VALUE, e.g. COM_OF_LOSS_T=1.0") from None


def parse_rate(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rate {text!r}: use MESSAGE=HZ, e.g. LOCAL_POSITION_NED=50") from None


def parse_components(text: str) -> tuple[str, ...]:
    try:
        return parse_kinds([name.strip() for name in text.split(",") if name.strip()], "--components")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_origin(text: str) -> GeoOrigin:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: use LAT,LON,ALT_AMSL") from None
    return GeoOrigin(lat, lon, alt)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vehicle-sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, required=True, help="number of vehicles on this host")
    ap.add_argument("--first-index", type=int, default=0,
                    help="index of the first vehicle (sysid = index + 1); for several hosts per fleet")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="MAVLink behaviour")
    ap.add_argument("--spawn", type=parse_spawn, help="world NED spawn points 'x,y;x,y;...' (default: 3 m grid)")
    ap.add_argument("--gcs-host", default="127.0.0.1", help="where the ground station listens")
    ap.add_argument("--bind-host", default="127.0.0.1", help="address the vehicles bind to")
    ap.add_argument("--vehicle-port", type=int,
                    help="port of vehicle 0, consecutive for the others (default: PX4 layout)")
    ap.add_argument("--gcs-port", type=int,
                    help="ground-station port for vehicle 0, consecutive for the others (default: PX4 layout)")
    ap.add_argument("--shared", metavar="CONN", help="put every vehicle on this one link, e.g. udpout:127.0.0.1:14550")
    ap.add_argument("--tcp", action="store_true",
                    help="serve each vehicle on TCP instead of UDP, ArduPilot SITL's layout: vehicle i listens "
                         "on --bind-host:5760+10i (any number of clients)")
    ap.add_argument("--tcp-port", type=int, default=layout.SITL_TCP_PORT,
                    help=f"with --tcp: port of vehicle 0 (default {layout.SITL_TCP_PORT}), +10 per vehicle")
    ap.add_argument("--onboard-links", action="store_true",
                    help="a second MAVLink link per vehicle for its companion computer, with its own streams "
                         "(HEARTBEAT 1 Hz, HOME_POSITION 0.5 Hz until asked): UDP on --bind-host:14280+i, "
                         "answering whoever sends to it")
    ap.add_argument("--onboard-port", type=int, metavar="BASE",
                    help="with --onboard-links: port of vehicle 0's onboard link, consecutive for the others "
                         "(default 14280+i, protocol/layout.py)")
    ap.add_argument("--param", type=parse_param, action="append", default=[], metavar="NAME=VALUE",
                    help="autopilot parameter for every vehicle (repeatable)")
    ap.add_argument("--rate", type=parse_rate, action="append", default=[], metavar="MESSAGE=HZ",
                    help="default telemetry rate, e.g. LOCAL_POSITION_NED=50 (repeatable; 0 disables)")
    ap.add_argument("--origin", type=parse_origin, default=GeoOrigin(), help="LAT,LON,ALT of the world origin")
    ap.add_argument("--physics-rate", type=float, default=500.0, help="physics rate, Hz (default 500)")
    ap.add_argument("--control-rate", type=float, default=100.0, help="autopilot tick, Hz (default 100)")
    ap.add_argument("--signing-key", metavar="FILE",
                    help="sign every frame and refuse unsigned or badly signed ones (32-byte key file, mode 600)")
    ap.add_argument("--allow-unsigned", action="append", metavar="MESSAGE",
                    help=f"with --signing-key: accept this message unsigned (repeatable; default "
                         f"{', '.join(DEFAULT_ALLOW_UNSIGNED)})")
    ap.add_argument("--components", type=parse_components, default=(), metavar="KIND,...",
                    help=f"other MAVLink components on every vehicle, forwarded over its link with their own "
                         f"HEARTBEATs ({', '.join(f'{k}: {v.description}' for k, v in KINDS.items())})")
    ap.add_argument("--clock-spread", type=float, default=0.0, metavar="S",
                    help="each vehicle booted up to S seconds before this host started (its time_boot_ms and "
                         "TIMESYNC clock), drawn per vehicle (default 0)")
    ap.add_argument("--clock-drift", type=float, default=0.0, metavar="PPM",
                    help="each vehicle's clock runs fast or slow by up to PPM parts per million (default 0)")
    ap.add_argument("--clock-seed", type=int, default=0, help="seed of the clocks' draws (default 0)")
    ap.add_argument("--duration", type=float, help="stop after this many seconds (default: run until Ctrl-C)")
    eventloop.add_argument(ap)
    ap.add_argument("--lifeline-fd", type=int, metavar="FD",
                    help="read end of a pipe whose write end only the starting process holds: when it closes "
                         "(that process is gone, even by kill -9) leave the vehicles to their own failsafes for "
                         "--lifeline-grace, then exit")
    ap.add_argument("--lifeline-grace", type=float, default=orphaned.DEFAULT_GRACE_S, metavar="S",
                    help=f"seconds to keep simulating once the lifeline closes (default {orphaned.DEFAULT_GRACE_S:g}; "
                         f"less once every vehicle is disarmed on the ground)")
    ap.add_argument("--stats-json", metavar="PATH", help="write tick timing and CPU use here at exit (benchmarks)")
    ap.add_argument("--quiet", action="store_true", help="no status lines")
    return ap


def ports(args, index: int) -> tuple[int, int]:
    offset = index - args.first_index
    vehicle = args.vehicle_port + offset if args.vehicle_port else layout.vehicle_port(index)
    gcs = args.gcs_port + offset if args.gcs_port else layout.gcs_port(index)
    return vehicle, gcs


def onboard_port(args, index: int) -> int:
    """Where vehicle `index` listens on its onboard link (--onboard-links)."""
    return args.onboard_port + index - args.first_index if args.onboard_port else layout.onboard_port(index)


async def run(args, extra: Callable[[VehicleHost], Awaitable[None]] | None = None) -> int:
    """Serve the vehicles until a signal, --duration or the lifeline. `extra(host)`: a coroutine
    started on this loop once the vehicles' links are open and their simulation runs (another
    program's components beside the vehicles, e.g. tools/onboard_host.py's companions); it runs for
    the host's lifetime and is cancelled, and awaited, when the host stops (its own `finally` closes
    what it opened). If it fails the host stops: OSError (a port it cannot open) exits 2, anything
    else 4."""
    loop = asyncio.get_running_loop()
    if args.lifeline_fd is not None:
        lifeline.check_fd(args.lifeline_fd)  # before any port is bound
    config = HostConfig(count=args.count, first_index=args.first_index, autopilot=args.autopilot,
                        spawn_ned=args.spawn or grid_spawn(args.count), physics_rate_hz=args.physics_rate,
                        control_rate_hz=args.control_rate, geo_origin=args.origin, params=dict(args.param),
                        rates_hz=dict(args.rate),
                        signing_key=load_key_file(args.signing_key) if args.signing_key else None,
                        allow_unsigned=tuple(args.allow_unsigned or DEFAULT_ALLOW_UNSIGNED),
                        components=args.components, clock_spread_s=args.clock_spread,
                        clock_drift_ppm=args.clock_drift, clock_seed=args.clock_seed,
                        onboard_links=args.onboard_links)
    host = VehicleHost(config, loop, epoch_unix_s=time.time() - loop.time())
    links = []
    try:
        if args.shared:
            shared = await open_shared_link(args.shared)
            links.append(shared)
            for ep, ap in zip(host.endpoints, host.autopilots):
                host.add_runner(shared.add(ep, ap.on_messages, timers=False))
        elif args.tcp:
            for k, (ep, ap) in enumerate(zip(host.endpoints, host.autopilots)):
                port = layout.tcp_port(host.index_of(k), args.tcp_port)  # by fleet index, as the UDP layout
                link = await open_link(f"tcpin:{args.bind_host}:{port}", ep, ap.on_messages, timers=False)
                links.append(link)
                host.add_runner(link.runner)
        else:
            for k, (ep, ap) in enumerate(zip(host.endpoints, host.autopilots)):
                vport, gport = ports(args, host.index_of(k))
                link = await open_link(f"udpout:{args.gcs_host}:{gport}?bind={args.bind_host}:{vport}", ep,
                                       ap.on_messages, timers=False)
                links.append(link)
                host.add_runner(link.runner)
        for k, (ep, ap) in enumerate(zip(host.onboard_endpoints, host.autopilots)):  # none unless --onboard-links
            # udpin: the companion speaks first (its HEARTBEAT), replies go where it was heard from.
            link = await open_link(f"udpin:{args.bind_host}:{onboard_port(args, host.index_of(k))}", ep,
                                   ap.on_onboard_messages, timers=False)
            links.append(link)
            host.add_runner(link.runner)
    except OSError as exc:
        for link in links:
            link.close()
        print(f"vehicle-sim: cannot open the vehicle ports: {exc}", file=sys.stderr)
        return 2
    first_v, first_g = ports(args, args.first_index)
    if not args.quiet:
        where = args.shared or (f"vehicle 0 serving tcp {args.bind_host}:{args.tcp_port} (+10 per vehicle)" if args.tcp
                                else f"vehicle 0 on {args.bind_host}:{first_v} -> {args.gcs_host}:{first_g}")
        if args.onboard_links:
            where += f", onboard links on {args.bind_host}:{onboard_port(args, args.first_index)} (+1 per vehicle)"
        signed = f", signed (unsigned accepted: {', '.join(config.allow_unsigned) or 'none'})" if host.signing else ""
        print(f"vehicle-sim: {args.count} {args.autopilot} vehicles, sysids {args.first_index + 1}.."
              f"{args.first_index + args.count}, {where}{signed}", flush=True)
    stop = asyncio.Event()
    for sig in eventloop.stop_signals((signal.SIGINT, signal.SIGTERM, signal.SIGHUP)):  # not SIGHUP under nohup
        loop.add_signal_handler(sig, stop.set)
    if args.duration:
        loop.call_later(args.duration, stop.set)
    orphan_why: list[str] = []
    if args.lifeline_fd is not None:
        def stop_orphaned(why: str) -> None:
            orphan_why.append(why)
            stop.set()
        lifeline.watch(loop, args.lifeline_fd,
                       lambda: orphaned.wind_down(loop, host.autopilots, args.lifeline_grace, stop_orphaned))
    eventloop.freeze_heap()
    host.start()

    async def status() -> None:
        while True:
            await asyncio.sleep(10.0)
            armed = sum(ap.armed for ap in host.autopilots)
            refused = ""
            if host.signing is not None and host.signing.verifier.drops:
                refused = "  refused " + " ".join(f"{k}={v}" for k, v in sorted(host.signing.verifier.drops.items()))
            print(f"vehicle-sim: t={host.sim_time_s:7.1f} s  armed {armed}/{args.count}  "
                  f"late ticks {host.late_ticks}{refused}", flush=True)

    reporter = None if args.quiet else loop.create_task(status())
    failure: list[str] = []
    extra_failure: list[BaseException] = []
    extra_task = None
    if extra is not None:
        def extra_done(task: asyncio.Task) -> None:
            if not task.cancelled() and task.exception() is not None:
                extra_failure.append(task.exception())
                stop.set()
        extra_task = loop.create_task(extra(host))
        extra_task.add_done_callback(extra_done)

    # An exception in a vehicle's callback would otherwise be logged and leave that vehicle dead in
    # the air: stop the host instead, with a clear message.
    eventloop.stop_on_callback_error(loop, stop, failure)
    try:
        await stop.wait()
    finally:
        if extra_task is not None and not extra_task.done():
            extra_task.cancel()
            await asyncio.gather(extra_task, return_exceptions=True)  # its cleanup, before the links close
        host.stop()
        if reporter:
            reporter.cancel()
        for link in links:
            link.close()
    if extra_failure:
        exc = extra_failure[0]
        if isinstance(exc, OSError):
            print(f"vehicle-sim: {exc}", file=sys.stderr, flush=True)
            return 2
        print(f"vehicle-sim: unexpected error beside the vehicles, stopped\n"
              f"{''.join(traceback.format_exception(exc))}", file=sys.stderr, flush=True)
        return 4
    if failure:
        print(f"vehicle-sim: unexpected error, stopped\n{failure[0]}", file=sys.stderr, flush=True)
        return 4
    if orphan_why:
        try:
            print(f"vehicle-sim: the process that started it is gone (lifeline fd {args.lifeline_fd} closed); "
                  f"{orphan_why[0]}", file=sys.stderr, flush=True)
        except OSError:  # stderr was a pipe to that process
            pass
    if not args.quiet:
        print(f"vehicle-sim: stopped after {host.sim_time_s:.1f} s simulated, {host.late_ticks} late ticks",
              flush=True)
    if args.stats_json:
        write_host_stats(args.stats_json, host)
    return 0


def write_host_stats(path: str, host: VehicleHost) -> None:
    """What a benchmark needs from this process: tick timing, physics kept, CPU used."""
    stats = {"count": host.config.count, "first_index": host.config.first_index, "sim_time_s": host.sim_time_s,
             "physics_rate_hz": host.config.physics_rate_hz, "physics_steps": host.physics_steps,
             "ticks": host.tick_stats.as_dict(with_times=True), "clock": "monotonic", "cpu_s": time.process_time()}
    with open(path, "w") as f:
        json.dump(stats, f, indent=2)


def check_args(args) -> str | None:
    """What is wrong with parsed arguments (one line), or None."""
    if not 1 <= args.count <= layout.MAX_VEHICLES:
        return f"--count must be 1..{layout.MAX_VEHICLES}"
    if args.lifeline_grace < 0:
        return "--lifeline-grace must be >= 0 s"
    if args.onboard_port is not None and not args.onboard_links:
        return "--onboard-port needs --onboard-links"
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = check_args(args)
    if problem:
        print(f"vehicle-sim: {problem}", file=sys.stderr)
        return 2
    try:
        return eventloop.run(run(args), args.event_loop)
    except ValueError as exc:  # configuration errors: say what is wrong, no traceback
        print(f"vehicle-sim: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
