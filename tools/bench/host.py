"""Benchmark: one vehicle-sim host process serving N vehicles over real UDP in real time.

    python -m tools.bench.host [--count 100] [--duration 20] [--json out.json]

Starts `python -m vehicle_sim` with LOCAL_POSITION_NED at 50 Hz and ATTITUDE at 10 Hz on every
vehicle (plus the default telemetry), listens on every vehicle's ground-station port, and reports:
the host's CPU use (share of one core, from /proc), its late control ticks, and the message rates
received per vehicle against the requested ones. Real time on under one core is the target.
"""
from __future__ import annotations

import argparse
import json
import os
import selectors
import socket
import subprocess
import sys
import time
from collections import Counter

from protocol.lifeline import Lifeline

MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_HEARTBEAT = 32, 30, 0


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = int(fields[11]) + int(fields[12])  # utime + stime
    return ticks / os.sysconf("SC_CLK_TCK")


def count_message_ids(datagram: bytes, counts: Counter) -> None:
    """Message ids in a datagram of MAVLink 2 frames, by framing alone (no decoding: cheap)."""
    i = 0
    while i + 12 <= len(datagram) and datagram[i] == 0xFD:
        length, flags = datagram[i + 1], datagram[i + 2]
        counts[int.from_bytes(datagram[i + 7:i + 10], "little")] += 1
        i += 12 + length + (13 if flags & 1 else 0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=100)
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds (after a 3 s warm-up)")
    ap.add_argument("--gcs-port", type=int, default=21000, help="ground-station port of vehicle 0")
    ap.add_argument("--vehicle-port", type=int, default=31000, help="port of vehicle 0")
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    sel = selectors.DefaultSelector()
    socks = []
    for k in range(args.count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(("127.0.0.1", args.gcs_port + k))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
        socks.append(s)
    warmup_s = 3.0
    line = Lifeline()  # the vehicles stop when the benchmark does, kill -9 included
    host = subprocess.Popen(
        [sys.executable, "-m", "vehicle_sim", "--count", str(args.count), "--gcs-port", str(args.gcs_port),
         "--vehicle-port", str(args.vehicle_port), "--rate", "LOCAL_POSITION_NED=50", "--rate", "ATTITUDE=10",
         "--duration", str(args.duration + warmup_s + 2.0), "--lifeline-fd", str(line.child_fd)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, pass_fds=[line.child_fd])
    line.started()
    counts: Counter = Counter()
    t_start = time.monotonic()
    measuring = False
    cpu0 = t0 = 0.0
    while time.monotonic() - t_start < warmup_s + args.duration:
        if not measuring and time.monotonic() - t_start >= warmup_s:
            measuring, t0, cpu0 = True, time.monotonic(), cpu_seconds(host.pid)
            counts.clear()
        for key, _ in sel.select(timeout=0.05):
            try:
                while True:
                    count_message_ids(key.fileobj.recv(65535), counts)
            except BlockingIOError:
                pass
    wall = time.monotonic() - t0
    cpu = cpu_seconds(host.pid) - cpu0
    out, err = host.communicate(timeout=30)
    line.cut()
    late = next((line for line in out.splitlines() if "late ticks" in line and "stopped" in line), "")
    result = {
        "count": args.count, "duration_s": wall,
        "host_cpu_share_of_one_core": cpu / wall,
        "local_position_ned_hz_per_vehicle": counts[MSG_LOCAL_POSITION_NED] / wall / args.count,
        "attitude_hz_per_vehicle": counts[MSG_ATTITUDE] / wall / args.count,
        "heartbeat_hz_per_vehicle": counts[MSG_HEARTBEAT] / wall / args.count,
        "datagrams_per_s": sum(counts.values()) / wall,
        "host_summary": late.strip(),
    }
    print(f"vehicle-sim host, {args.count} vehicles, {wall:.1f} s measured")
    print(f"  CPU: {result['host_cpu_share_of_one_core']:.2f} of one core (target < 1.0)")
    print(f"  LOCAL_POSITION_NED {result['local_position_ned_hz_per_vehicle']:.1f} Hz/vehicle (requested 50), "
          f"ATTITUDE {result['attitude_hz_per_vehicle']:.1f} Hz (10), HEARTBEAT {result['heartbeat_hz_per_vehicle']:.2f} Hz (1)")
    print(f"  {result['datagrams_per_s']:,.0f} datagrams/s received; host: {late.strip()}")
    if err.strip():
        print(err, file=sys.stderr)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    for s in socks:
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
