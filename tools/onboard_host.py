"""`python -m tools.onboard_host`: the vehicle host with a formation companion on board each vehicle,
all on one asyncio loop (distributed mode in real time; what `formation run` starts then).

    python -m tools.onboard_host --count 4 --scenario paper_4_circle --companion-logs runs/x/companions
    python -m tools.onboard_host --scenario paper_4_circle --count 4 --spawn '0,2;-2,0;0,-2;2,0' ...

The arguments are `python -m vehicle_sim`'s (vehicle_sim/cli.py: ports, spawn points, parameters,
--lifeline-fd, ...) plus:
  --scenario FILE        the scenario flown (its architecture.local_link: the fault models of each
                         companion's link to its autopilot, uplink = companion -> autopilot; its seed).
                         The formation itself reaches the companions over the mesh from the ground
                         station, as it would on real vehicles.
  --companion-logs DIR   each companion's tlog (both links: what it heard and what it sent) as
                         DIR/<sysid>.tlog, flushed every second; DIR/companions.json at exit
  --mesh-relay HOST:PORT where the mesh relay listens (default 127.0.0.1:26000, tools/mesh_relay.py)
  --companion-port BASE, --mesh-port BASE   the companions' own ports, vehicle k of this host's at
                         BASE+k (default protocol/layout.py's 24000+i and 25000+i by fleet index i)

Companion i is bound on 127.0.0.1:24000+i (its autopilot link, sending to vehicle i's onboard link
on 14280+i, which --onboard-links opens and this host always does; --onboard-port BASE moves it) and
on 127.0.0.1:25000+i (its mesh radio, sending to the relay): protocol/layout.py. The onboard link is
the vehicle's own MAVLink instance for its companion, with its own streams (what the companion asks
for), so the ground station's link carries none of the companion's traffic and the companion none
of the ground station's streams. Only UDP vehicle links (not --shared / --tcp) carry companions.
Stops as vehicle_sim does; the companions stop with it.
"""
from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from gcs.scenario import ScenarioError, load, locate
from protocol import eventloop
from protocol.atomicfile import write_json
from vehicle_sim import cli as vehicle_cli

from .onboard import OnboardFleet

FLUSH_EVERY_S = 1.0  # a crash or kill -9 loses at most this much of the companions' tlogs


def _address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"--mesh-relay {text!r}: use HOST:PORT, e.g. 127.0.0.1:26000")
    return host or "127.0.0.1", int(port)


def build_parser() -> argparse.ArgumentParser:
    ap = vehicle_cli.build_parser()
    ap.prog = "onboard-host"
    ap.description = __doc__
    ap.add_argument("--scenario", required=True, metavar="FILE",
                    help="scenario file or shipped name (its architecture.local_link and seed)")
    ap.add_argument("--seed", type=int, help="the run's seed (default the scenario's): the local links' draws")
    ap.add_argument("--companion-logs", metavar="DIR", help="write each companion's tlog as DIR/<sysid>.tlog")
    ap.add_argument("--mesh-relay", type=_address, default=("127.0.0.1", 26000), metavar="HOST:PORT",
                    help="the mesh relay's address (default 127.0.0.1:26000)")
    ap.add_argument("--companion-port", type=int, metavar="BASE",
                    help="port of this host's first companion's autopilot link, +1 per vehicle (default 24000+i)")
    ap.add_argument("--mesh-port", type=int, metavar="BASE",
                    help="port of this host's first companion's mesh radio, +1 per vehicle (default 25000+i)")
    return ap


def companions_extra(args, scenario):
    """vehicle_sim.cli.run's `extra`: the companions beside the host's vehicles, until cancelled."""
    log_dir = Path(args.companion_logs) if args.companion_logs else None

    async def onboard(host) -> None:
        count = host.config.count
        indices = [host.index_of(k) for k in range(count)]
        fleet = await OnboardFleet.realtime(
            indices, log_dir, vehicle_ports=[vehicle_cli.onboard_port(args, i) for i in indices],
            companion_ports=[args.companion_port + k for k in range(count)] if args.companion_port else None,
            mesh_ports=[args.mesh_port + k for k in range(count)] if args.mesh_port else None, host=args.bind_host,
            relay=args.mesh_relay, local_link=scenario.architecture.local_link,
            seed=scenario.seed if args.seed is None else args.seed)
        if not args.quiet:
            print(f"onboard-host: {len(indices)} formation companions (compid 191), mesh relay "
                  f"{args.mesh_relay[0]}:{args.mesh_relay[1]}", flush=True)
        try:
            while True:
                await asyncio.sleep(FLUSH_EVERY_S)
                fleet.flush()
        finally:
            fleet.close()
            if log_dir is not None:
                write_json(log_dir / "companions.json", {"companions_onboard": [c.as_dict() for c in fleet.companions]})
    return onboard


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.onboard_links = True  # the companions' own links (vehicle_sim --onboard-links)
    problem = vehicle_cli.check_args(args)
    if problem is None and (args.shared or args.tcp):
        problem = "--shared and --tcp are not for companions: each companion talks to its vehicle's own UDP port"
    if problem:
        print(f"onboard-host: {problem}", file=sys.stderr)
        return 2
    try:
        scenario = load(locate(args.scenario))
    except ScenarioError as exc:
        print(f"onboard-host: {exc}", file=sys.stderr)
        return 2
    try:
        return eventloop.run(vehicle_cli.run(args, companions_extra(args, scenario)), args.event_loop)
    except ValueError as exc:
        print(f"onboard-host: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
