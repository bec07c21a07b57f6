"""`formation`: the main command.

    formation run [SCENARIO]    simulated vehicles in their own process + the ground station here,
                                real UDP on loopback, live dashboard; Ctrl-C, SIGTERM or a closed
                                terminal lands (twice: stop now); refuses ports already in use
                                (--vehicle-port/--gcs-port move them); its vehicles stop with it
    formation batch [SCENARIO]  the same components in one process on the virtual clock, as fast
                                as the machine allows, progress bar; same run directory
    formation plot RUN_DIR      the paper's figures for a run
    formation bench             every benchmark against its baseline (--help for options)
    formation keygen PATH       a new MAVLink 2 signing key file (32 random bytes, mode 600)
    formation fuzz              hostile MAVLink against a flying vehicle or the ground station
    formation mesh-relay        the inter-vehicle radio mesh (distributed mode) on UDP 26000: range,
                                loss and delay between the companions' mesh radios
    formation companion         one formation companion as its own process (--autopilot CONN --mesh CONN
                                --sysid N [--tlog FILE]), as on a vehicle's companion computer
    formation soak              20 vehicles, an hour of simulated flight under faults: memory growth,
                                rate drift, errors, table sizes (JSON report)

SCENARIO: a scenario file, or the name of a shipped one (paper_6_triangle, faults/outage_6s; an
unknown name lists them); default the paper's 4-UAV circle (paper_4_circle). Common options: --out DIR (run directory, default runs/<scenario>-<UTC time>), --duration SECONDS
(formation phase, overrides the scenario), --seed N, --signing-key FILE (sign everything, vehicles
and ground station; overrides the scenario's [signing] key_file). Exit status (gcs/outcome.py): 0 only
when the formation was flown, 1 when it was not (aborted, or not held: one line says why), 2 on bad
input or a refused pre-flight check (nothing armed), 3 a log error, 4 an unexpected error, 128 + n
after signal n.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import json
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path

from protocol import eventloop, layout
from protocol.atomicfile import write_json
from protocol.connstr import parse_connection
from protocol.fastcodec import CODECS
from protocol.lifeline import Lifeline
from protocol.portcheck import describe_holder, udp_port_free
from gcs.outcome import EXIT_ERROR, exit_status, outcome_line
from gcs.progress import ProgressPrinter, print_summary
from gcs.realtime import RealtimeRun, default_connections
from gcs.rundir import RunDirError, make_run_dir
from gcs.scenario import ARCHITECTURES, Scenario, ScenarioError, load, locate


def _scenario(args) -> Scenario:
    scenario = load(locate(args.scenario))
    changes = {}
    if args.duration is not None:
        if args.duration <= 0:
            raise ScenarioError("--duration: must be > 0")
        changes["duration_s"] = args.duration
    if args.seed is not None:
        changes["seed"] = args.seed
    if changes:
        scenario = scenario.with_overrides(**changes)
    if args.signing_key:
        scenario = scenario.with_signing_key(args.signing_key)
    if getattr(args, "architecture", None):
        scenario = scenario.with_architecture(args.architecture)
    return scenario


def _plots(run_dir: Path, enabled: bool) -> None:
    if not enabled:
        return
    try:
        from tools.plots import PlotError, plot_run
    except ImportError as exc:  # matplotlib missing: the run itself is complete
        print(f"formation: no plots ({exc})", file=sys.stderr)
        return
    try:
        written = plot_run(run_dir)
    except PlotError as exc:  # e.g. an aborted run never flew the formation: an outcome, not a crash
        print(f"formation: nothing to plot: {exc}")
        return
    print(f"formation: {len(written)} plots in {run_dir / 'plots'}")


def _vehicle_command(scenario: Scenario, onboard: list[str] | None = None) -> list[str]:
    """The vehicle host's command; `onboard`: tools.onboard_host's own arguments (distributed mode:
    the host with a companion on each vehicle) instead of plain vehicle_sim."""
    spawn = ";".join(f"{v.spawn_ne_m[0]:g},{v.spawn_ne_m[1]:g}" for v in scenario.vehicles)
    module = ["tools.onboard_host", *onboard] if onboard is not None else ["vehicle_sim"]
    cmd = [sys.executable, "-m", *module, "--count", str(scenario.n), "--autopilot", scenario.mission.autopilot,
           f"--spawn={spawn}", "--quiet",
           "--origin", f"{scenario.geo_origin.lat_deg},{scenario.geo_origin.lon_deg},{scenario.geo_origin.alt_amsl_m}"]
    for name, value in scenario.vehicle_params.items():
        cmd += ["--param", f"{name}={value}"]
    if scenario.mission.components:
        cmd += ["--components", ",".join(scenario.mission.components)]
    if scenario.mission.clock_spread_s or scenario.mission.clock_drift_ppm:
        cmd += ["--clock-spread", repr(scenario.mission.clock_spread_s), "--clock-drift",
                repr(scenario.mission.clock_drift_ppm), "--clock-seed", str(scenario.seed)]
    if scenario.signing.enabled:
        cmd += ["--signing-key", scenario.signing.key_file]
        for name in scenario.signing.allow_unsigned:
            cmd += ["--allow-unsigned", name]
    return cmd


class OnboardPorts:
    """Distributed mode's ports: protocol/layout.py's, or with `formation run --mesh-port BASE` one
    block: the mesh relay on BASE, our mesh radio on BASE+1, companion i's autopilot link on BASE+2+i,
    its mesh radio on BASE+2+n+i and vehicle i's onboard link (where that companion sends) on BASE+2+2n+i."""

    def __init__(self, n: int, base: int | None = None) -> None:
        self.base = base
        if base is None:
            self.relay, self.gcs_mesh = layout.MESH_RELAY_PORT, layout.GCS_MESH_PORT
            self.companions = [layout.companion_port(i) for i in range(n)]
            self.meshes = [layout.mesh_port(i) for i in range(n)]
            self.onboard = [layout.onboard_port(i) for i in range(n)]
        else:
            self.relay, self.gcs_mesh = base, base + 1
            self.companions = [base + 2 + i for i in range(n)]
            self.meshes = [base + 2 + n + i for i in range(n)]
            self.onboard = [base + 2 + 2 * n + i for i in range(n)]

    def wanted(self) -> list[tuple[int, str]]:
        out = [(self.relay, "mesh relay"), (self.gcs_mesh, "ground station's mesh radio")]
        for i, (c, m, v) in enumerate(zip(self.companions, self.meshes, self.onboard)):
            out += [(c, f"companion {i + 1}'s autopilot link"), (m, f"companion {i + 1}'s mesh radio"),
                    (v, f"vehicle {i + 1}'s onboard link")]
        return out

    def gcs_connection(self) -> str:
        return f"udpout:127.0.0.1:{self.relay}?bind=127.0.0.1:{self.gcs_mesh}"

    def host_args(self) -> list[str]:
        if self.base is None:
            return []
        return ["--mesh-relay", f"127.0.0.1:{self.relay}", "--companion-port", str(self.companions[0]),
                "--mesh-port", str(self.meshes[0]), "--onboard-port", str(self.onboard[0])]


def _busy_port(vehicle_ports: list[int], connections: list[str], onboard: OnboardPorts | None = None) -> str | None:
    """The first port of the run that it cannot bind, as one line for the user; None when all are free.

    Vehicles of another run still on these ports would answer our ground station and be armed by it
    (our own vehicle-sim could not bind): so check before anything is started. Distributed (`onboard`):
    also the companions' two ports per vehicle, the vehicles' onboard links, the mesh relay's and our
    mesh radio's."""
    wanted = [("127.0.0.1", port, f"vehicle {i + 1}", "another run's vehicles? stop them first")
              for i, port in enumerate(vehicle_ports)]  # vehicle-sim's default --bind-host
    if onboard is not None:
        wanted += [("127.0.0.1", port, what, "another distributed run? stop it first (or choose --mesh-port)")
                   for port, what in onboard.wanted()]
    for i, conn in enumerate(connections):
        spec = parse_connection(conn)
        local = spec.address if spec.kind == "udpin" else spec.bind  # tcp, plain udpout: nothing to bind
        if local is not None:
            wanted.append((*local, f"ground station, vehicle {i + 1}", "another ground station? stop it first"))
    seen: dict[int, str] = {}
    for host, port, what, hint in wanted:
        if not 0 < port <= 65535:
            return f"port {port} ({what}) is outside 1..65535: choose a lower --vehicle-port/--gcs-port"
        if port in seen:
            return (f"port {port} would serve both {seen[port]} and {what}: choose --vehicle-port and --gcs-port "
                    f"ranges that do not overlap")
        seen[port] = what
        if not udp_port_free(host, port):
            return f"port {port} ({what}) is in use{describe_holder(port)}: {hint}"
    return None


def cmd_run(args) -> int:
    scenario = _scenario(args)
    distributed = scenario.architecture.distributed
    vehicle_ports = [args.vehicle_port + i if args.vehicle_port else layout.vehicle_port(i) for i in range(scenario.n)]
    connections = ([f"udpin:127.0.0.1:{args.gcs_port + i}" for i in range(scenario.n)] if args.gcs_port
                   else default_connections(scenario, "127.0.0.1"))
    ports = OnboardPorts(scenario.n, args.mesh_port) if distributed else None
    busy = _busy_port(vehicle_ports, connections, ports)
    if busy:
        print(f"formation: {busy}", file=sys.stderr)
        return 2
    run_dir = make_run_dir(args.out, scenario.name)
    for warning in scenario.warnings:
        print(f"formation: warning: {warning}", file=sys.stderr)
    loop_args = ["--event-loop", args.event_loop]
    sim_args = ["--vehicle-port", str(args.vehicle_port)] if args.vehicle_port else []
    sim_args += ["--gcs-port", str(args.gcs_port)] if args.gcs_port else []
    line = Lifeline()  # vehicle-sim (and the mesh relay) stop when we are gone, kill -9 included
    sim_args += ["--lifeline-fd", str(line.child_fd)]
    children: list[tuple[str, subprocess.Popen]] = []
    summary: dict = {}
    try:
        onboard = None
        if distributed:
            scenario_file = str(locate(args.scenario))
            relay = _start_mesh_relay(scenario_file, scenario.seed, run_dir, line, loop_args + ["--port", str(ports.relay)])
            children.append(("mesh-relay", relay))
            onboard = ["--scenario", scenario_file, "--seed", str(scenario.seed),
                       "--companion-logs", str(run_dir / "companions"), *ports.host_args()]
        vehicles = subprocess.Popen(_vehicle_command(scenario, onboard) + loop_args + sim_args,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, pass_fds=[line.child_fd],
                                    text=True, start_new_session=True)  # our Ctrl-C must not reach it directly
        children.insert(0, ("vehicle host" if distributed else "vehicle-sim", vehicles))
        line.started()
        with_companions = " with a formation companion each, mesh relay" if distributed else ""
        print(f"formation: {scenario.n} simulated {scenario.mission.autopilot} vehicles{with_companions} started "
              f"(pid {vehicles.pid}); run directory {run_dir}", flush=True)
        run = RealtimeRun(scenario, connections, run_dir, pcap=args.pcap,
                          mesh=ports.gcs_connection() if distributed else None)

        def watch_vehicles(station, now):
            for name, child in children:
                if child.poll() is not None and not station.mission.finished:
                    station.mission.abort(now, f"{name} exited (status {child.returncode})")
        run.on_cycle.append(watch_vehicles)
        dashboard = None
        from gcs.dashboard import Dashboard, use_dashboard  # rich; imported only for the live view
        if not args.no_dashboard and use_dashboard(sys.stdout):
            dashboard = Dashboard()
        else:
            run.on_cycle.append(ProgressPrinter(prefix="formation"))
        if dashboard is not None:
            with dashboard:
                run.on_cycle.append(dashboard)
                summary = eventloop.run(run.run(), args.event_loop)
        else:
            summary = eventloop.run(run.run(), args.event_loop)
    finally:
        for name, child in children:  # the vehicle host first: its companions stop before the mesh does
            _stop_child(name, child)
        line.cut()
    if distributed and summary:
        _add_onboard_reports(summary, run_dir)
    return _finish(summary, run_dir, not args.no_plots)


RELAY_READY_TIMEOUT_S = 20.0


def _start_mesh_relay(scenario_file: str, seed: int, run_dir: Path, line: Lifeline, loop_args: list[str]):
    """The mesh relay process (tools/mesh_relay.py), started with our lifeline; returns once it
    listens (its first line), so the companions' first frames find it."""
    cmd = [sys.executable, "-m", "tools.mesh_relay", "--scenario", scenario_file, "--seed", str(seed),
           "--stats", str(run_dir / "mesh_relay.json"), "--lifeline-fd", str(line.child_fd), *loop_args]
    relay = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, pass_fds=[line.child_fd], text=True,
                             start_new_session=True)
    ready: list[str] = []
    reader = threading.Thread(target=lambda: ready.append(relay.stdout.readline()), daemon=True)
    reader.start()
    reader.join(RELAY_READY_TIMEOUT_S)
    if not ready or not ready[0].startswith("mesh relay listening"):
        relay.kill()
        _, err = relay.communicate()
        raise OSError(f"the mesh relay did not start: {(err or '').strip() or 'no word in '}"
                      f"{'' if err else f'{RELAY_READY_TIMEOUT_S:g} s'}")
    return relay


def _stop_child(name: str, child: subprocess.Popen) -> None:
    child.send_signal(signal.SIGTERM)  # not SIGINT: a background job starts with it ignored
    try:
        _, err = child.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        child.kill()
        _, err = child.communicate()
    if child.returncode not in (0, -signal.SIGTERM) and err:
        print(f"formation: {name}: {err.strip()}", file=sys.stderr)


def _add_onboard_reports(summary: dict, run_dir: Path) -> None:
    """The onboard side's own accounts, written by its processes as they stopped, into summary.json's
    `distributed` (companions_onboard, mesh_relay), as a batch run has them."""
    distributed = summary.setdefault("distributed", {})
    for key, path in (("companions_onboard", run_dir / "companions" / "companions.json"),
                      ("mesh_relay", run_dir / "mesh_relay.json")):
        try:
            report = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            distributed[key] = {"missing": f"{path.name}: {exc}"}
            continue
        distributed[key] = report.get(key, report) if key == "companions_onboard" else report
    if (run_dir / "summary.json").exists():
        write_json(run_dir / "summary.json", summary)


def cmd_batch(args) -> int:
    scenario = _scenario(args)
    run_dir = make_run_dir(args.out, scenario.name)
    for warning in scenario.warnings:
        print(f"formation: warning: {warning}", file=sys.stderr)
    if sys.stdout.isatty():
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[phase]:>10}"),
                      TextColumn("{task.completed:6.0f}/{task.total:.0f} s"), TimeElapsedColumn(),
                      TimeRemainingColumn()) as bar:
            task = bar.add_task(scenario.name, total=1.0, phase="")

            def progress(t, limit, phase):
                bar.update(task, completed=t, total=limit, phase=phase)
            result = _run_batch(scenario, run_dir, args, progress)
    else:
        state = {"last": -1.0}

        def progress(t, limit, phase):
            if t - state["last"] >= 20.0:
                state["last"] = t
                print(f"formation: batch t={t:6.0f} s  phase {phase}", flush=True)
        result = _run_batch(scenario, run_dir, args, progress)
    if result is None:
        return EXIT_ERROR
    return _finish(result.summary, run_dir, not args.no_plots)


def _run_batch(scenario: Scenario, run_dir: Path, args, progress):
    """run_batch's result, or None after an unexpected error (said here, as `gcs` says it)."""
    from tools.batch import run_batch
    try:
        return run_batch(scenario, run_dir, pcap=args.pcap, progress=progress, codec=args.codec)
    except (ScenarioError, RunDirError, OSError):
        raise  # bad input, or a run directory that cannot take the logs (main says so: exit 2)
    except Exception:  # the logs are closed and summary.json says "error" (gcs/session.py)
        print(f"formation: unexpected error; logs closed in {run_dir}\n{traceback.format_exc()}", file=sys.stderr)
        return None


def _finish(summary: dict, run_dir: Path, plots: bool) -> int:
    """The summary, the figures, and one line saying why a run did not succeed; the exit status."""
    print_summary(summary, run_dir)
    _plots(run_dir, plots)
    line = outcome_line(summary)
    if line:
        print(f"formation: {line}", file=sys.stderr)
    return exit_status(summary)


def cmd_plot(args) -> int:
    from tools.plots import main as plots_main
    return plots_main([args.run_dir])


def cmd_keygen(args) -> int:
    from protocol.signing import KeyFileError, create_key_file
    try:
        create_key_file(args.path)
    except KeyFileError as exc:
        print(f"formation: {exc}", file=sys.stderr)
        return 2
    print(f"formation: signing key written to {args.path} (mode 600); give it to the vehicles over a "
          f"secure channel and fly with --signing-key {args.path}")
    return 0


# Verbs whose modules load only when they are the verb given: `formation run` does not import the sweep
# machinery, the fuzzer or the benchmarks. name -> (module, one-line help).
LAZY_VERBS = {
    "sweep": ("tools.sweep.run", "fly a grid of parameter values x seeds on the virtual clock, in parallel"),
    "linkem": ("tools.linkem", "UDP link emulator: lag, loss, bursts, outages between a ground station and a vehicle"),
    "dissector": ("tools.wireshark", "write the Wireshark MAVLink dissector and print capture/decode commands for the fleet's ports"),
    "soak": ("tools.soak", "fly many vehicles for a long simulated time under faults: memory, rates, errors"),
    "fuzz": ("tools.fuzz.run", "fire mutated MAVLink at a flying simulated vehicle or the ground station"),
    "mesh-relay": ("tools.mesh_relay", "the inter-vehicle radio mesh of the distributed mode: range, loss, delay"),
    "companion": ("tools.companion", "one formation companion (the law on board a vehicle) pointed at any autopilot"),
}
# Verbs with a parser of their own (every option and --help belongs to the module's main).
OWN_PARSER_VERBS = {
    "bench": ("tools.bench.suite", "run every benchmark against its baseline (see formation bench --help)"),
}


def _lazy_verb(sub, name: str) -> None:
    module_name, help_text = LAZY_VERBS[name]
    module = importlib.import_module(module_name)
    if name in ("linkem", "dissector"):  # they name their own subparser
        module.add_subparser(sub)
        return
    p = sub.add_parser(name, help=help_text, description=f"{help_text} ({module_name.replace('.', '/')}.py)")
    module.add_arguments(p)


def build_parser(verb: str | None = None) -> argparse.ArgumentParser:
    """The parser; `verb` (the first argument) is the one lazy verb whose module is imported."""
    ap = argparse.ArgumentParser(prog="formation", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    for name, fn, text in (("run", cmd_run, "fly in real time over UDP with the live dashboard"),
                           ("batch", cmd_batch, "fly on the virtual clock, as fast as possible")):
        p = sub.add_parser(name, help=text, description=text)
        p.add_argument("scenario", nargs="?",
                       help="scenario file or shipped name, e.g. paper_6_triangle, faults/outage_6s "
                            "(default: the paper's 4-UAV circle, paper_4_circle)")
        p.add_argument("--out", help="run directory (default runs/<scenario>-<UTC time>)")
        p.add_argument("--duration", type=float, help="formation phase length, s")
        p.add_argument("--seed", type=int, help="run seed (fault models); default the scenario's")
        p.add_argument("--pcap", action="store_true", help="also write flight.pcap")
        p.add_argument("--architecture", choices=ARCHITECTURES,
                       help="where the formation law runs, overriding the scenario's [architecture] mode: "
                            "centralized (the ground station) or distributed (a companion on each vehicle, "
                            "the mesh relay between them)")
        if name == "run":
            eventloop.add_argument(p)
        else:
            p.add_argument("--codec", choices=CODECS, default="fast",
                           help="who packs and decodes the hot messages: protocol/fastcodec.py (fast) or "
                                "pymavlink for all (the baseline; the same bytes)")
        p.add_argument("--no-plots", action="store_true", help="skip the figures")
        p.add_argument("--signing-key", metavar="FILE",
                       help="MAVLink 2 signing for vehicles and ground station with this key file")
        if name == "run":
            p.add_argument("--no-dashboard", action="store_true", help="plain progress lines instead")
            p.add_argument("--vehicle-port", type=int, metavar="BASE",
                           help="UDP port of vehicle 1, consecutive for the others (default: PX4 layout, 14580+i)")
            p.add_argument("--gcs-port", type=int, metavar="BASE",
                           help="ground-station UDP port of vehicle 1, consecutive for the others "
                                "(default: PX4 layout, 14540+i)")
            p.add_argument("--mesh-port", type=int, metavar="BASE",
                           help="distributed: the onboard ports as one block from BASE (mesh relay BASE, our mesh "
                                "radio BASE+1, companion i's autopilot link BASE+2+i, its mesh radio BASE+2+n+i, "
                                "vehicle i's onboard link BASE+2+2n+i; default protocol/layout.py's 26000, 26001, "
                                "24000+i, 25000+i, 14280+i)")
        p.set_defaults(fn=fn)
    p = sub.add_parser("plot", help="draw the figures of a run directory")
    p.add_argument("run_dir")
    p.set_defaults(fn=cmd_plot)
    p = sub.add_parser("keygen", help="create a MAVLink 2 signing key file (32 random bytes, mode 600)",
                       description="create a MAVLink 2 signing key file: 32 random bytes, readable only by you; "
                                   "refuses to overwrite an existing file")
    p.add_argument("path")
    p.set_defaults(fn=cmd_keygen)
    for name, (_, help_text) in LAZY_VERBS.items():
        if name == verb:
            _lazy_verb(sub, name)
        else:  # listed in --help; its module (and its options) only when it is the verb given
            sub.add_parser(name, help=help_text, add_help=False)
    for name, (_, help_text) in OWN_PARSER_VERBS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in OWN_PARSER_VERBS:
        return importlib.import_module(OWN_PARSER_VERBS[argv[0]][0]).main(argv[1:])
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    try:
        return args.fn(args)
    except (ScenarioError, RunDirError) as exc:
        print(f"formation: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        hint = " (is another run using these ports?)" if exc.errno == errno.EADDRINUSE else ""
        print(f"formation: {exc}{hint}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
