"""`gcs SCENARIO`: fly a scenario's formation with vehicles that are already running.

    gcs scenarios/paper_4_circle.toml                      # vehicles on the PX4 layout (udpin 14540+i)
    gcs scenarios/paper_4_circle.toml --connect udpin:0.0.0.0:14550       # all on one shared link
    gcs scenarios/paper_4_circle.toml --connect udpin:0.0.0.0:14540 --connect udpin:0.0.0.0:14541 ...
    gcs scenarios/paper_4_circle.toml --connect tcp:127.0.0.1:5760        # ArduPilot SITL
    gcs scenarios/paper_4_circle.toml --signing-key fleet.key   # MAVLink 2 signing (vehicles need the key too)
    gcs paper_4_circle --architecture distributed    # the law on board (tools.onboard_host or `formation
                                                     # companion`), supervised over the mesh relay

Start the vehicles first (e.g. `vehicle-sim --count 4`, PX4 SITL, ArduPilot SITL, real ones).
Ctrl-C, SIGTERM or SIGHUP (its terminal closed) lands the fleet; a second one stops at once. Logs
are closed either way, also on an error; summary.json's "ended" says how the run ended.

Exit status (gcs/outcome.py): 0 the formation was flown, 1 it was not (the mission aborted, or the
formation was not held: one line says why), 2 bad input or a pre-flight check failed (run directory
not writable, too little free space, vehicles already armed or flying: nothing was armed), 3 a log
could not be written during the flight (the fleet was landed), 4 an unexpected error, 130 / 143 / 129
interrupted by SIGINT / SIGTERM / SIGHUP.
"""
from __future__ import annotations

import argparse
import sys
import traceback

from protocol import eventloop

from .dashboard import Dashboard, use_dashboard
from .outcome import EXIT_ERROR, exit_status, outcome_line
from .progress import ProgressPrinter, print_summary
from .realtime import RealtimeRun, default_connections
from .rundir import RunDirError, make_run_dir
from .scenario import ARCHITECTURES, ScenarioError, load, locate


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", nargs="?", help="scenario file (TOML) or shipped name, e.g. paper_6_triangle "
                                                "(default: the paper's 4-UAV circle, paper_4_circle)")
    ap.add_argument("--connect", action="append", metavar="CONN",
                    help="connection string: once for a shared link, or once per vehicle in sysid order "
                         "(default: udpin:0.0.0.0:14540+i per vehicle)")
    ap.add_argument("--out", help="run directory (default runs/<scenario>-<UTC time>)")
    ap.add_argument("--duration", type=float, help="formation phase length, s (overrides the scenario)")
    ap.add_argument("--pcap", action="store_true", help="also write flight.pcap")
    ap.add_argument("--sysid", type=int, help="our MAVLink system id (default: the scenario's [gcs] system_id, "
                                              "255); e.g. 254 when QGroundControl (255) shares the fleet")
    ap.add_argument("--architecture", choices=ARCHITECTURES,
                    help="where the formation law runs (overrides the scenario's [architecture] mode): centralized "
                         "here, or distributed on the vehicles' companions, supervised over the mesh")
    ap.add_argument("--mesh", metavar="CONN",
                    help="distributed: our mesh radio's connection (default udpout:127.0.0.1:26000?bind=127.0.0.1:26001, "
                         "the mesh relay)")
    eventloop.add_argument(ap)
    ap.add_argument("--dashboard", action=argparse.BooleanOptionalAction, default=None,
                    help="live terminal dashboard (default: when stdout is a terminal)")
    ap.add_argument("--signing-key", metavar="FILE",
                    help="sign and verify with this 32-byte key file (overrides the scenario's [signing] key_file)")
    ap.add_argument("--no-spawn-offsets", action="store_true",
                    help="place each vehicle's local frame from its GPS origin/home instead of the scenario's "
                         "spawn points (real vehicles)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = load(locate(args.scenario))
        if args.duration is not None:
            if args.duration <= 0:
                raise ScenarioError("--duration: must be > 0")
            scenario = scenario.with_overrides(duration_s=args.duration)
        if args.signing_key:
            scenario = scenario.with_signing_key(args.signing_key)
        if args.sysid is not None:
            scenario = scenario.with_gcs_system_id(args.sysid)
        if args.architecture:
            scenario = scenario.with_architecture(args.architecture)
        run_dir = make_run_dir(args.out, scenario.name)
    except (ScenarioError, RunDirError) as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 2
    for warning in scenario.warnings:
        print(f"gcs: warning: {warning}", file=sys.stderr)
    run = RealtimeRun(scenario, args.connect or default_connections(scenario), run_dir, pcap=args.pcap,
                      spawn_offsets=not args.no_spawn_offsets, mesh=args.mesh)
    show = args.dashboard if args.dashboard is not None else use_dashboard(sys.stdout)
    try:
        if show:
            with Dashboard() as dash:
                run.on_cycle.append(dash)
                summary = eventloop.run(run.run(), args.event_loop)
        else:
            run.on_cycle.append(ProgressPrinter(prefix="gcs"))
            summary = eventloop.run(run.run(), args.event_loop)
    except (OSError, ValueError) as exc:  # links that cannot open, too little space: before any flight
        print(f"gcs: {exc}", file=sys.stderr)
        return 2
    except Exception:
        print(f"gcs: unexpected error; logs closed in {run_dir}\n{run.error or traceback.format_exc()}",
              file=sys.stderr)
        return EXIT_ERROR
    if run.error:
        print(f"gcs: unexpected error; logs closed in {run_dir}\n{run.error}", file=sys.stderr)
        return EXIT_ERROR
    print_summary(summary, run_dir)
    line = outcome_line(summary)
    if line:
        print(f"gcs: {line}", file=sys.stderr)
    return exit_status(summary)


if __name__ == "__main__":
    sys.exit(main())
