"""Benchmark: the ground station's receive path over real UDP, CPU per datagram.

    python -m tools.bench.udp [--senders 250] [--rate-hz 60] [--seconds 5] [--json out.json]

A sender process plays a fleet: `--senders` sockets, each sending one LOCAL_POSITION_NED frame per
1/rate-hz to the ground station, all in one burst per period (as a host tick does). This process
receives, three ways, and reports its own CPU time (process_time) per datagram received:

  raw:          baseline. One blocking socket, recvfrom + pymavlink's parse_buffer, nothing else.
  shared:       ours, one `udpin` link for every vehicle (QGroundControl style, `gcs --connect`):
                asyncio, the endpoint (validation, peer statistics, routing) and a message handler.
  per-vehicle:  ours, a socket and an endpoint per vehicle (the PX4 SITL port layout, the default).

Losses are reported too (the kernel drops what a full receive buffer cannot take).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import socket
import sys
import time

from protocol import fastcodec
from protocol.codec import mavlink, new_mav
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.udp import RECEIVE_BUFFER_BYTES, open_link

PORT_BASE = 26000
HOST = "127.0.0.1"


def _sender(n: int, rate_hz: float, seconds: float, per_vehicle: bool, port_base: int, ready, done) -> None:
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        socks.append(s)
    frames = [fastcodec.pack(mavlink.MAVLink_local_position_ned_message(1, 1.0, 2.0, -10.0, 0.1, 0.2, 0.0),
                             new_mav(i + 1, 1)) for i in range(n)]
    targets = [(HOST, port_base + (i if per_vehicle else 0)) for i in range(n)]
    ready.wait()
    t0, k, sent = time.monotonic(), 0, 0
    while time.monotonic() - t0 < seconds:
        for s, frame, dst in zip(socks, frames, targets):
            s.sendto(frame, dst)
        sent += n
        k += 1
        pause = t0 + k / rate_hz - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    done.put(sent)


def measure(n: int, rate_hz: float, seconds: float, mode: str, port_base: int = PORT_BASE) -> dict:
    """One receive mode ("raw", "shared", "per-vehicle"): datagrams sent, received, CPU per datagram."""
    ctx = mp.get_context("spawn")
    ready, done = ctx.Event(), ctx.Queue()
    sender = ctx.Process(target=_sender, args=(n, rate_hz, seconds, mode == "per-vehicle", port_base, ready, done))
    sender.start()
    try:
        receive = _receive_raw if mode == "raw" else _receive_ours
        received, cpu_s = receive(n, mode, port_base, sender, ready)
        sent = done.get(timeout=30)
    finally:
        sender.join(timeout=30)
    return {"mode": mode, "sent": sent, "received": received, "lost_fraction": 1 - received / sent if sent else None,
            "cpu_us_per_datagram": 1e6 * cpu_s / received if received else None}


def _receive_raw(n: int, mode: str, port_base: int, sender, ready) -> tuple[int, float]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
    sock.bind((HOST, port_base))
    sock.settimeout(0.5)
    mav = new_mav(255, 190)
    received = 0
    ready.set()
    cpu0 = time.process_time()
    while True:
        try:
            data, _ = sock.recvfrom(65535)
        except socket.timeout:
            if not sender.is_alive():
                break
            continue
        received += len(mav.parse_buffer(data) or ())
    cpu = time.process_time() - cpu0
    sock.close()
    return received, cpu


def _receive_ours(n: int, mode: str, port_base: int, sender, ready) -> tuple[int, float]:
    async def run() -> tuple[int, float]:
        got = [0]

        def handler(msgs, source) -> None:
            got[0] += len(msgs)

        links = []
        for i in range(n if mode == "per-vehicle" else 1):
            links.append(await open_link(f"udpin:{HOST}:{port_base + i}", Endpoint(EndpointConfig(255, 190)), handler))
        ready.set()
        cpu0 = time.process_time()
        while sender.is_alive():
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)  # what is still queued
        cpu = time.process_time() - cpu0
        for link in links:
            link.close()
        return got[0], cpu

    return asyncio.run(run())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--senders", type=int, default=250)
    ap.add_argument("--rate-hz", type=float, default=60.0, help="frames per second per sender")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    rows = [measure(args.senders, args.rate_hz, args.seconds, mode) for mode in ("raw", "shared", "per-vehicle")]
    raw = rows[0]["cpu_us_per_datagram"]
    print(f"ground-station receive over real UDP: {args.senders} senders x {args.rate_hz:g} Hz, {args.seconds:g} s")
    print(f"{'':14}{'received':>10}{'lost':>8}{'CPU us/datagram':>17}{'x raw':>8}")
    for r in rows:
        us = r["cpu_us_per_datagram"]
        print(f"{r['mode']:14}{r['received']:10}{100 * r['lost_fraction']:7.2f}%{us:17.2f}{us / raw:8.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"senders": args.senders, "rate_hz": args.rate_hz, "seconds": args.seconds, "rows": rows}, f,
                      indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
