"""Benchmark: the simulated fleet and the ground station as separate processes over real UDP, in
real time, at the full rates; the largest fleet that keeps them.

    python -m tools.bench.fleet [--sizes 25 50 100 150 200 250] [--shards 1] [--formation-s 15] [--json out.json]
    python -m tools.bench.fleet --architecture distributed [--sizes 25 100]

For each fleet size N: `vehicle-sim` process(es) (`--shards K` splits the fleet into K contiguous
blocks, one process each) with 500 Hz physics and a 100 Hz autopilot tick, and one `gcs` process
flying a grid formation (tools/bench/fleet_scenario.py) with SET_POSITION_TARGET_LOCAL_NED at 20 Hz to
every vehicle, having asked every vehicle for LOCAL_POSITION_NED at 50 Hz and ATTITUDE at 10 Hz
(HEARTBEAT is 1 Hz). After the formation phase the fleet lands and everything stops.

What is measured, and where from:
  * rates: from the ground station's flight.tlog (every packet it sent and received, timestamped
    on arrival), over the formation phase (first to last formation setpoint): per vehicle, the
    LOCAL_POSITION_NED, ATTITUDE and HEARTBEAT rates received and the setpoint rate sent; the
    worst vehicle's ratio to the requested rate is reported;
  * late: host ticks (vehicle-sim --stats-json) and GCS cycles (summary.json cycle_timing) that
    started after the next one was due; a physics step belongs to its tick, so a late tick is a
    late physics step. Over the whole run (start-up and landing included: the pass rule) and, in
    brackets, over the formation phase alone (the window the rates are measured over);
  * the GCS cycle: from the telemetry snapshot to the last setpoint handed to the sockets, p95;
  * CPU: each process's user+system time over the formation phase (/proc), as a share of one core;
  * baseline: an empty 100 Hz asyncio timer in this process, first: the share of slots the machine
    itself misses (no fleet can do better on it).

Distributed (`--architecture distributed`, issue 17): the hosts are `tools.onboard_host` (the vehicles
with their formation companions on one loop), beside the mesh relay process (tools/mesh_relay.py),
and the ground station supervises. The setpoint rate is then every companion's, from its own tlog (what
it sent its autopilot, first to last formation setpoint); the mesh rate is each companion's
GLOBAL_POSITION_INT broadcasts as the ground station's radio heard them (its tlog), against
[mesh] rate_hz; the relay's CPU share is reported beside the others'.

A size passes when every rate is within 5 % of the requested one for every vehicle, under 1 % of
ticks and cycles are late, and the GCS cycle p95 is at most 10 ms. The baseline in the same run is
the smallest size. The machine is shared: compare ratios, and re-run a size that fails narrowly.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

from protocol.codec import mavlink
from protocol.lifeline import Lifeline
from protocol.recording import read_tlog
from tools.bench.fleet_scenario import grid_scenario, to_toml

ROOT = Path(__file__).resolve().parents[2]
VEHICLE_PORT_BASE = 33000
GCS_PORT_BASE = 23000
REQUESTED_HZ = {"LOCAL_POSITION_NED": 50.0, "ATTITUDE": 10.0, "HEARTBEAT": 1.0}
SETPOINT_HZ = 20.0
HOST_TICK_HZ = 100.0  # vehicle-sim --control-rate default: the host tick whose lateness is counted
RATE_TOLERANCE = 0.05
LATE_LIMIT = 0.01
CYCLE_P95_LIMIT_MS = 10.0
_IDS = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT"}
_SETPOINT_ID = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_FORMATION_MASK = 0x0DC0  # position + velocity feed-forward: sent only in the formation phase


def cpu_seconds(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _PhaseWatcher(threading.Thread):
    """Reads the GCS's progress lines; samples every process's CPU when the formation starts/ends."""

    def __init__(self, gcs: subprocess.Popen, pids: list[int]) -> None:
        super().__init__(daemon=True)
        self.gcs, self.pids = gcs, pids
        self.marks: dict[str, tuple[float, list[float]]] = {}
        self.lines: list[str] = []

    def run(self) -> None:
        for line in self.gcs.stdout:
            self.lines.append(line.rstrip())
            for phase in ("formation", "landing"):
                if f"phase {phase}" in line and phase not in self.marks:
                    self.marks[phase] = (time.monotonic(), [cpu_seconds(p) for p in self.pids])


def _tlog_rates(path: Path, n: int, window: tuple[float, float] | None = None) -> dict:
    """Per-vehicle rates over the formation phase, from the GCS's own recording. window: (t0, t1)
    UNIX s, when the ground station sent no formation setpoints to find it by (distributed)."""
    records = read_tlog(path)
    sp_times = []
    for t, pkt in records:
        if pkt[0] == 0xFD and int.from_bytes(pkt[7:10], "little") == _SETPOINT_ID:
            payload = pkt[10:10 + pkt[1]] + bytes(51)
            if int.from_bytes(payload[48:50], "little") == _FORMATION_MASK:
                sp_times.append(t)
    if window is not None:
        sp_times = list(window)
    if len(sp_times) < 2:
        return {"window_s": 0.0}
    t0, t1 = sp_times[0], sp_times[-1]
    # Per stream: (count - 1) / (last - first) inside the window, so a 1 Hz stream is not ±7 %
    # off just because a 15 s window holds 14 or 15 of its messages.
    first: dict = {}
    last: dict = {}
    counts: Counter = Counter()
    for t, pkt in records:
        if not (t0 <= t <= t1) or pkt[0] != 0xFD:
            continue
        msg_id, sysid = int.from_bytes(pkt[7:10], "little"), pkt[5]
        if sysid == 255:
            if msg_id != _SETPOINT_ID:
                continue
            key = (pkt[10 + 50] if pkt[1] > 50 else 0, "SET_POSITION_TARGET_LOCAL_NED")  # target_system
        elif msg_id in _IDS and pkt[6] == mavlink.MAV_COMP_ID_AUTOPILOT1:  # the vehicle's, not its companion's
            key = (sysid, _IDS[msg_id])
        else:
            continue
        counts[key] += 1
        first.setdefault(key, t)
        last[key] = t

    def rate(key) -> float:
        span = last.get(key, 0.0) - first.get(key, 0.0)
        return (counts[key] - 1) / span if counts[key] > 1 and span > 0 else 0.0

    out = {"window_s": round(t1 - t0, 2)}
    for name, hz in [*REQUESTED_HZ.items(), ("SET_POSITION_TARGET_LOCAL_NED", SETPOINT_HZ)]:
        per = [rate((s, name)) for s in range(1, n + 1)]
        out[name] = {"requested_hz": hz, "min_hz": round(min(per), 2), "mean_hz": round(sum(per) / n, 2)}
    return out


def timer_floor(duration_s: float = 10.0, period_s: float = 0.01) -> dict:
    """The machine's own floor: an empty asyncio timer at the host's tick rate, scheduled the way
    the host schedules its ticks (call_at on a fixed grid), does nothing but record how late it
    wakes. No fleet can miss fewer slots than this on the same machine."""
    import asyncio

    from protocol.ticktiming import TickStats

    async def measure() -> dict:
        loop = asyncio.get_running_loop()
        stats, done = TickStats(period_s), asyncio.Event()
        start, count = loop.time(), int(duration_s / period_s)

        def tick(k: int) -> None:
            now = loop.time()
            stats.record(start + k * period_s, now, now)
            if k < count:
                loop.call_at(start + (k + 1) * period_s, tick, k + 1)
            else:
                done.set()
        loop.call_at(start + period_s, tick, 1)
        await done.wait()
        return stats.as_dict()

    return asyncio.run(measure())


def run_size(n: int, shards: int = 1, formation_s: float = 15.0, keep: Path | None = None,
             event_loop: str = "asyncio", links: str = "per-vehicle", architecture: str = "centralized") -> dict:
    """One fleet size, end to end; returns the measured figures and whether they pass.

    links: "per-vehicle" (the PX4 SITL layout: a socket and a ground-station port per vehicle) or
    "shared" (QGroundControl style: every vehicle of a host on one socket, one ground-station port)."""
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-fleet-{n}-", dir=keep))
    shared = links == "shared"
    connect = None if shared else [f"udpin:127.0.0.1:{GCS_PORT_BASE + i}" for i in range(n)]
    table = grid_scenario(n, duration_s=formation_s, connect=connect)
    distributed = architecture == "distributed"
    if distributed:
        table["architecture"] = {"mode": "distributed"}
    scenario_path = tmp / "scenario.toml"
    scenario_path.write_text(to_toml(table))
    bounds = [round(k * n / shards) for k in range(shards + 1)]
    sims, lines = [], []
    relay = _start_relay(scenario_path, tmp, lines) if distributed else None
    host_module = ["tools.onboard_host", "--scenario", str(scenario_path), "--companion-logs", str(tmp / "companions")] \
        if distributed else ["vehicle_sim"]
    for k in range(shards):
        first, count = bounds[k], bounds[k + 1] - bounds[k]
        spawn = ";".join(f"{v['spawn_ne_m'][0]:g},{v['spawn_ne_m'][1]:g}" for v in table["vehicles"][first:first + count])
        ports = (["--shared", f"udpout:127.0.0.1:{GCS_PORT_BASE}"] if shared else
                 ["--vehicle-port", str(VEHICLE_PORT_BASE + first), "--gcs-port", str(GCS_PORT_BASE + first)])
        lines.append(Lifeline())  # the vehicles stop when the benchmark does, kill -9 included
        sims.append(subprocess.Popen(
            [sys.executable, "-m", *host_module, "--count", str(count), "--first-index", str(first), *ports,
             f"--spawn={spawn}", "--rate", "LOCAL_POSITION_NED=50", "--rate", "ATTITUDE=10", "--quiet",
             "--duration", str(formation_s + 150), "--stats-json", str(tmp / f"host{k}.json"),
             "--event-loop", event_loop, "--lifeline-fd", str(lines[-1].child_fd)],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, pass_fds=[lines[-1].child_fd]))
        lines[-1].started()
    run_dir = tmp / "run"
    gcs_links = ["--connect", f"udpin:127.0.0.1:{GCS_PORT_BASE}"] if shared else []
    gcs = subprocess.Popen([sys.executable, "-m", "gcs", str(scenario_path), "--out", str(run_dir), "--no-dashboard",
                            "--event-loop", event_loop, *gcs_links],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    watcher = _PhaseWatcher(gcs, [gcs.pid] + [p.pid for p in sims] + ([relay.pid] if relay else []))
    watcher.start()
    try:
        gcs.wait(timeout=formation_s + 240)
    except subprocess.TimeoutExpired:
        gcs.kill()
        gcs.wait()
    gcs_err = gcs.stderr.read()
    for p in sims:
        p.send_signal(subprocess.signal.SIGTERM)  # a background job ignores SIGINT
    host_stats, sim_errors = [], []
    for k, p in enumerate(sims):
        try:
            _, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        lines[k].cut()
        if p.returncode not in (0, -subprocess.signal.SIGTERM) and err.strip():
            sim_errors.append(err.strip()[-400:])
        path = tmp / f"host{k}.json"
        host_stats.append(json.loads(path.read_text()) if path.exists() else {})
    if relay is not None:
        relay.send_signal(subprocess.signal.SIGTERM)
        relay.communicate(timeout=30)
        lines[-1].cut()
    watcher.join(timeout=5)
    result: dict = {"n": n, "shards": shards, "links": links, "event_loop": event_loop, "dir": str(tmp),
                    "architecture": architecture}
    if sim_errors:
        result["vehicle_sim_errors"] = sim_errors
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        result.update(ok=False, error=f"gcs wrote no summary (exit {gcs.returncode}): {gcs_err.strip()[-400:]}")
        return result
    summary = json.loads(summary_path.read_text())
    result["mission"] = summary["mission"]["phase"]
    result["formation_rms_error_m"] = summary.get("formation_rms_error_m")
    cycle = summary.get("cycle_timing", {})
    result["gcs_cycle"] = cycle
    ticks = [h.get("ticks", {}) for h in host_stats]
    late_ticks = sum(t.get("late", 0) for t in ticks)
    runs = sum(t.get("runs", 0) for t in ticks)
    result["host_ticks"] = {"runs": runs, "late": late_ticks, "late_fraction": late_ticks / runs if runs else None,
                            "lateness_p95_ms": max((t.get("lateness_ms", {}).get("p95", 0) for t in ticks), default=None),
                            "duration_p95_ms": max((t.get("duration_ms", {}).get("p95", 0) for t in ticks), default=None)}
    if distributed:
        onboard, window = _onboard_rates(tmp / "companions", run_dir / "flight.tlog", n,
                                         float(table.get("mesh", {}).get("rate_hz", 10.0)))
        result["rates"] = _tlog_rates(run_dir / "flight.tlog", n, window)
        result["rates"].update(onboard)
    else:
        result["rates"] = _tlog_rates(run_dir / "flight.tlog", n)
    if "formation" in watcher.marks and "landing" in watcher.marks:
        (ta, ca), (tb, cb) = watcher.marks["formation"], watcher.marks["landing"]
        # The hosts' clock is the event loop's, time.monotonic(), as the watcher's marks.
        in_window = sum(1 for t in ticks for due in t.get("late_due_s", ()) if ta <= due <= tb)
        # A host keeps the times of its first MAX_LATE_KEPT late ticks: past that the window's count is unknown.
        complete = all(len(t.get("late_due_s", ())) == t.get("late", 0) for t in ticks)
        result["host_ticks"]["formation_window"] = {
            "s": round(tb - ta, 2), "late": in_window if complete else None,
            "late_fraction": in_window / max(1.0, (tb - ta) * HOST_TICK_HZ * shards) if complete else None}
        shares = [(b - a) / (tb - ta) for a, b in zip(ca, cb)]
        result["cpu_share_of_one_core"] = {"gcs": round(shares[0], 3),
                                           "vehicle_sim": [round(s, 3) for s in shares[1:1 + shards]]}
        if relay is not None:
            result["cpu_share_of_one_core"]["mesh_relay"] = round(shares[-1], 3)
    result["ok"] = _passes(result)
    return result


def _start_relay(scenario_path: Path, tmp: Path, lines: list) -> subprocess.Popen:
    """The mesh relay for a distributed run, once it says it listens."""
    line = Lifeline()
    relay = subprocess.Popen([sys.executable, "-m", "tools.mesh_relay", "--scenario", str(scenario_path),
                              "--stats", str(tmp / "mesh_relay.json"), "--lifeline-fd", str(line.child_fd)],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             pass_fds=[line.child_fd])
    line.started()
    ready = relay.stdout.readline()
    if "listening" not in ready:
        raise RuntimeError(f"the mesh relay did not start: {ready.strip()} {relay.stderr.read()[-400:]}")
    lines.append(line)
    return relay


def _onboard_rates(log_dir: Path, gcs_tlog: Path, n: int, mesh_hz: float) -> tuple[dict, tuple | None]:
    """Distributed: each companion's setpoint rate (its tlog, first to last formation setpoint) and
    each companion's GLOBAL_POSITION_INT broadcasts as the ground station heard them in that window;
    and the window every companion flew (for the ground station's telemetry rates)."""
    windows, sp_rates = {}, []
    for sysid in range(1, n + 1):
        path = log_dir / f"{sysid}.tlog"
        times = [t for t, pkt in (read_tlog(path) if path.exists() else [])
                 if pkt[0] == 0xFD and pkt[5] == sysid and pkt[6] == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
                 and int.from_bytes(pkt[7:10], "little") == _SETPOINT_ID]
        windows[sysid] = (times[0], times[-1]) if len(times) > 1 else None
        sp_rates.append((len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0)
    heard: dict = {}
    for t, pkt in read_tlog(gcs_tlog):
        if (pkt[0] == 0xFD and pkt[6] == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
                and int.from_bytes(pkt[7:10], "little") == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            window = windows.get(pkt[5])
            if window and window[0] <= t <= window[1]:
                heard.setdefault(pkt[5], []).append(t)
    mesh_rates = [(len(ts) - 1) / (ts[-1] - ts[0]) if len(ts := heard.get(s, [])) > 1 else 0.0
                  for s in range(1, n + 1)]
    flown = [w for w in windows.values() if w is not None]
    common = (max(w[0] for w in flown), min(w[1] for w in flown)) if len(flown) == n else None
    return ({"SET_POSITION_TARGET_LOCAL_NED": {"requested_hz": SETPOINT_HZ, "min_hz": round(min(sp_rates), 2),
                                               "mean_hz": round(sum(sp_rates) / n, 2), "from": "companions"},
             "MESH_GLOBAL_POSITION_INT": {"requested_hz": mesh_hz, "min_hz": round(min(mesh_rates), 2),
                                          "mean_hz": round(sum(mesh_rates) / n, 2)}}, common)


def _passes(r: dict) -> bool:
    if r.get("mission") != "done":
        return False
    rates = r.get("rates", {})
    if r.get("architecture") == "distributed":
        mesh = rates.get("MESH_GLOBAL_POSITION_INT")
        if mesh is None or mesh["min_hz"] < mesh["requested_hz"] * (1 - RATE_TOLERANCE):
            return False
    for name, hz in [*REQUESTED_HZ.items(), ("SET_POSITION_TARGET_LOCAL_NED", SETPOINT_HZ)]:
        got = rates.get(name)
        if got is None or got["min_hz"] < hz * (1 - RATE_TOLERANCE):
            return False
    cycle = r.get("gcs_cycle", {})
    host = r.get("host_ticks", {})
    host_late = host.get("late_fraction")  # None: the hosts reported no ticks (0.0 is a perfect run)
    return (cycle.get("late_fraction", 1.0) < LATE_LIMIT and host_late is not None and host_late < LATE_LIMIT
            and cycle.get("duration_ms", {}).get("p95", 1e9) <= CYCLE_P95_LIMIT_MS)


def format_row(r: dict) -> str:
    if "error" in r:
        return f"{r['n']:>5} {r['shards']:>3}  error: {r['error']}"
    rates = r.get("rates", {})

    def worst(name):
        got = rates.get(name)
        return f"{got['min_hz']:6.1f}" if got else "     -"
    cpu = r.get("cpu_share_of_one_core", {})
    sims = "+".join(f"{s:.2f}" for s in cpu.get("vehicle_sim", [])) or "-"
    if "mesh_relay" in cpu:
        sims += f" relay {cpu['mesh_relay']:.2f}"
    cycle = r["gcs_cycle"]
    return (f"{r['n']:>5} {r['shards']:>3}  {worst('LOCAL_POSITION_NED')} {worst('ATTITUDE')} {worst('HEARTBEAT')} "
            f"{worst('SET_POSITION_TARGET_LOCAL_NED')}  {100 * (r['host_ticks']['late_fraction'] or 0):6.2f}% "
            f"({_window_late(r)}) "
            f"{100 * cycle.get('late_fraction', 0):6.2f}%  {cycle.get('duration_ms', {}).get('p95', float('nan')):6.2f}  "
            f"{cpu.get('gcs', float('nan')):5.2f} {sims:>11}  {'PASS' if r['ok'] else 'fail'}"
            + (f"  mesh {worst('MESH_GLOBAL_POSITION_INT')} Hz" if r.get("architecture") == "distributed" else ""))


HEADER = ("    N  sh  LPOS Hz  ATT Hz   HB Hz   SP Hz  late ticks (in formation) late cycles  p95 ms  gcs cpu  sim cpu\n"
          "                 (worst vehicle; requested 50 / 10 / 1 / 20)")


def _window_late(r: dict) -> str:
    window = r.get("host_ticks", {}).get("formation_window")
    return f"{100 * window['late_fraction']:5.2f}%" if window and window["late_fraction"] is not None else "    -"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[25, 100, 175, 250])
    ap.add_argument("--shards", type=int, default=1, help="vehicle-sim processes per fleet")
    ap.add_argument("--formation-s", type=float, default=15.0)
    ap.add_argument("--event-loop", choices=("asyncio", "uvloop"), default="asyncio")
    ap.add_argument("--links", choices=("per-vehicle", "shared"), default="per-vehicle",
                    help="per-vehicle: PX4 SITL layout, a port per vehicle; shared: one link per host (QGC style)")
    ap.add_argument("--architecture", choices=("centralized", "distributed"), default="centralized",
                    help="distributed: companions on board (tools.onboard_host) and the mesh relay")
    ap.add_argument("--keep", type=Path, help="keep the run directories under this directory")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    results = []
    floor = timer_floor()
    print(f"baseline: an empty 100 Hz timer on this machine misses {100 * floor['late_fraction']:.2f} % of its "
          f"slots (lateness p99 {floor['lateness_ms']['p99']} ms, max {floor['lateness_ms']['max']} ms)", flush=True)
    print(f"links: {args.links}, event loop: {args.event_loop}, architecture: {args.architecture}", flush=True)
    print(HEADER, flush=True)
    for n in args.sizes:
        r = run_size(n, args.shards, args.formation_s, args.keep, args.event_loop, args.links, args.architecture)
        results.append(r)
        print(format_row(r), flush=True)
    passing = [r["n"] for r in results if r["ok"]]
    print(f"largest fleet held in real time: {max(passing) if passing else 'none'}")
    if args.json:
        args.json.write_text(json.dumps({"empty_timer_baseline": floor, "sizes": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
