"""`formation companion`: one formation companion (gcs/companion.py) as its own process, pointed at
any autopilot, the way it would run on a vehicle's companion computer.

    formation companion --sysid 1                # vehicle 1 of a local `vehicle-sim --onboard-links`:
        # autopilot udpout:127.0.0.1:14280?bind=127.0.0.1:24000 (its onboard link, PX4 SITL's port),
        # mesh udpout:127.0.0.1:26000?bind=127.0.0.1:25000
    formation companion --sysid 3 --autopilot tcp:127.0.0.1:5780 --mesh udpout:10.0.0.1:26000 --tlog c3.tlog

It waits for the ground station's formation upload over the mesh, flies its vehicle's row of the
formation law once started (MAV_CMD_MISSION_START), broadcasts its position on the mesh and
supervises nothing itself. Connection strings: protocol/connstr.py (udpin, udpout[?bind=],
tcp, tcpin). --scenario FILE: only for architecture.local_link's fault models on the autopilot
link (testing); the formation comes from the ground station.

SIGINT, SIGTERM or SIGHUP stop it cleanly: it stops streaming (its autopilot's offboard-loss
failsafe then takes over, as with any lost companion), flushes and closes its tlog, exit 0.
--duration S stops it the same way. Exit 2 on bad input or a port that cannot be opened, 4 on an
unexpected error.
"""
from __future__ import annotations

import argparse
import asyncio
import errno
import signal
import sys

from protocol import eventloop, layout
from protocol.connstr import ConnectionStringError, parse_connection
from protocol.recording import TlogWriter

from .onboard import autopilot_connection, mesh_connection, open_companion

HELP = "one formation companion (the law on board one vehicle) pointed at any autopilot and the mesh"
FLUSH_EVERY_S = 1.0


def _connection(text: str) -> str:
    try:
        parse_connection(text)
    except ConnectionStringError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sysid", type=int, required=True, help="the vehicle's MAVLink system id (we are its compid 191)")
    p.add_argument("--autopilot", type=_connection, metavar="CONN",
                   help="connection to the autopilot (default: the onboard link of vehicle SYSID, "
                        "udpout:127.0.0.1:14280+SYSID-1, bound on 127.0.0.1:24000+SYSID-1)")
    p.add_argument("--mesh", type=_connection, metavar="CONN",
                   help="the mesh radio (default: the mesh relay 127.0.0.1:26000, bound on 127.0.0.1:25000+SYSID-1)")
    p.add_argument("--tlog", metavar="FILE", help="log both links (what it heard and what it sent) here")
    p.add_argument("--scenario", metavar="FILE", help="scenario whose architecture.local_link faults the autopilot "
                   "link (testing; the formation itself comes from the ground station)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until a signal)")
    p.add_argument("--quiet", action="store_true", help="no status lines")
    eventloop.add_argument(p)
    p.set_defaults(fn=run_cli)


async def serve(args, out=print) -> dict:
    """Run one companion until a signal or --duration; returns its account (FormationCompanion.as_dict)."""
    loop = asyncio.get_running_loop()
    index = args.sysid - 1
    autopilot = args.autopilot or autopilot_connection(index)
    mesh = args.mesh or mesh_connection(index)
    local_link, seed = {}, 0
    if args.scenario:
        from gcs.scenario import load, locate
        scenario = load(locate(args.scenario))
        local_link, seed = scenario.architecture.local_link, scenario.seed
    tlog = TlogWriter(args.tlog) if args.tlog else None
    stop = asyncio.Event()
    installed = []
    failure: list[str] = []

    previous = eventloop.stop_on_callback_error(loop, stop, failure)
    links = []
    companion = None
    try:
        companion, links = await open_companion(args.sysid, autopilot, mesh, tlog=tlog, local_link=local_link,
                                                seed=seed)
        for sig in eventloop.stop_signals((signal.SIGINT, signal.SIGTERM, signal.SIGHUP)):
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        if args.duration is not None:
            loop.call_later(args.duration, stop.set)
        if not args.quiet:
            out(f"companion: sysid {args.sysid} compid 191, autopilot {autopilot}, mesh {mesh}")
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), FLUSH_EVERY_S)
            except asyncio.TimeoutError:
                pass
            if tlog is not None:
                tlog.flush()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)
        loop.set_exception_handler(previous)
        if companion is not None:
            companion.close()
        for link in links:
            link.close()
        if tlog is not None:
            tlog.close()
    if failure:
        raise RuntimeError(failure[0])
    return companion.as_dict()


def run_cli(args) -> int:
    if not 1 <= args.sysid <= layout.MAX_VEHICLES:
        print(f"companion: --sysid must be 1..{layout.MAX_VEHICLES}", file=sys.stderr)
        return 2
    try:
        account = eventloop.run(serve(args, lambda line: print(line, flush=True)), args.event_loop)
    except ValueError as exc:  # a scenario or fault-model error: what is wrong, no traceback
        print(f"companion: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        hint = " (is another companion for this vehicle running?)" if exc.errno == errno.EADDRINUSE else ""
        print(f"companion: cannot open its links: {exc}{hint}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"companion: unexpected error, stopped\n{exc}", file=sys.stderr)
        return 4
    if not args.quiet:
        print(f"companion: stopped; {account['cycles']} law cycles, {account['setpoints_sent']} setpoints sent, "
              f"formation {account['formation_crc']}", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m tools.companion ...` (the same as `formation companion ...`)."""
    p = argparse.ArgumentParser(prog="companion", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
