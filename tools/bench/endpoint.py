"""Benchmark: our MAVLink endpoint against raw pymavlink, and the in-memory network's throughput.

    python -m tools.bench.endpoint [--messages 20000] [--repeats 5] [--json out.json]

Every figure is measured in the same run as its baseline and reported as a ratio (the machine is
shared and noisy; absolute rates move, ratios much less). Each measurement is the best of
`--repeats` runs.

  encode:  raw = msg.pack(mav) + seq bump;  ours = Endpoint.send() + datagrams_to_send()
  decode:  raw = parse_buffer(datagram) on one pymavlink parser;  ours = Endpoint.receive_datagram()
           (validation, per-peer statistics, target filtering, command-ACK matching included)
  network: datagrams per second through VirtualNetwork links with a 10 ms delay (scheduler heap in
           the loop), with and without MAVLink decoding at the receiving endpoint.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from protocol.clock import VirtualScheduler
from protocol.codec import mavlink, new_mav
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import FixedDelay
from protocol.netsim import VirtualNetwork
from protocol.runner import LinkPath
from protocol.faults import link_rng

TARGET = ("127.0.0.1", 14580)


def telemetry_message(i: int) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_local_position_ned_message(i, 1.0 + i * 1e-3, -2.0, -5.0, 0.1, 0.2, 0.0)


def best_of(repeats: int, fn) -> float:
    """Best wall time of `repeats` calls (the least disturbed by other load)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_encode(n: int, repeats: int) -> tuple[float, float]:
    msgs = [telemetry_message(i) for i in range(n)]
    mav = new_mav(1, 1)

    def raw():
        for m in msgs:
            m.pack(mav)
            mav.seq = (mav.seq + 1) & 0xFF

    ep = Endpoint(EndpointConfig(1, 1, remotes=(TARGET,), heartbeat_interval_s=None))

    def ours():
        send = ep.send
        for k, m in enumerate(msgs):
            send(m)
            if k & 63 == 63:
                ep.datagrams_to_send()
        ep.datagrams_to_send()

    return n / best_of(repeats, raw), n / best_of(repeats, ours)


def encoded_stream(n: int) -> list[bytes]:
    mav = new_mav(1, 1)
    out = []
    for i in range(n):
        out.append(telemetry_message(i).pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


def bench_decode(n: int, repeats: int) -> tuple[float, float]:
    datagrams = encoded_stream(n)

    def raw():
        mav = new_mav(255, 190)
        parse = mav.parse_buffer
        for d in datagrams:
            parse(d)

    def ours():
        ep = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
        receive = ep.receive_datagram
        for d in datagrams:
            receive(d, TARGET, 0.0)
        assert ep.peers[(1, 1)].received == n and ep.peers[(1, 1)].lost == 0

    return n / best_of(repeats, raw), n / best_of(repeats, ours)


def bench_network(n: int, repeats: int) -> tuple[float, float]:
    datagrams = encoded_stream(n)

    def bare():
        sched = VirtualScheduler()
        got = [0]

        def sink(data, src, dst):
            got[0] += 1

        path = LinkPath(sched, sink, FixedDelay(0.010), link_rng(0, "bench", "up"))
        push = path.push
        for k, d in enumerate(datagrams):
            sched.run_until(k * 1e-4)
            push(d, TARGET, TARGET)
        sched.run_until(n * 1e-4 + 1.0)
        assert got[0] == n

    def with_endpoints():
        sched = VirtualScheduler()
        net = VirtualNetwork(sched, seed=0, model_factory=lambda s, d: FixedDelay(0.010))
        sender = Endpoint(EndpointConfig(1, 1, remotes=(("127.0.0.1", 14540),), heartbeat_interval_s=None))
        receiver = Endpoint(EndpointConfig(255, 190, heartbeat_interval_s=None))
        runner = net.attach(sender, TARGET)
        net.attach(receiver, ("127.0.0.1", 14540))
        msgs = [telemetry_message(i) for i in range(n)]
        for k, m in enumerate(msgs):
            sched.run_until(k * 1e-4)
            runner.send(m)
        sched.run_until(n * 1e-4 + 1.0)
        assert receiver.peers[(1, 1)].received == n

    return n / best_of(repeats, bare), n / best_of(repeats, with_endpoints)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--messages", type=int, default=20000, help="messages per measurement (default 20000)")
    ap.add_argument("--repeats", type=int, default=5, help="take the best of this many runs (default 5)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    n, r = args.messages, args.repeats

    enc_raw, enc_ours = bench_encode(n, r)
    dec_raw, dec_ours = bench_decode(n, r)
    rt_raw = 1.0 / (1.0 / enc_raw + 1.0 / dec_raw)
    rt_ours = 1.0 / (1.0 / enc_ours + 1.0 / dec_ours)
    net_bare, net_decoded = bench_network(n, r)

    rows = [
        ("encode + send", enc_raw, enc_ours),
        ("receive + decode", dec_raw, dec_ours),
        ("round trip (encode then decode)", rt_raw, rt_ours),
    ]
    print(f"MAVLink endpoint vs raw pymavlink ({n} LOCAL_POSITION_NED messages, best of {r})")
    print(f"{'':34}{'raw msg/s':>12}{'ours msg/s':>12}{'ratio':>8}")
    for name, raw, ours in rows:
        print(f"{name:34}{raw:12,.0f}{ours:12,.0f}{ours / raw:8.2f}")
    print(f"in-memory network, 10 ms delay links: {net_bare:,.0f} datagrams/s bare, "
          f"{net_decoded:,.0f} datagrams/s with encode + decode at the endpoints")
    result = {
        "messages": n, "repeats": r,
        "encode": {"raw_msgs_per_s": enc_raw, "ours_msgs_per_s": enc_ours, "ratio": enc_ours / enc_raw},
        "decode": {"raw_msgs_per_s": dec_raw, "ours_msgs_per_s": dec_ours, "ratio": dec_ours / dec_raw},
        "round_trip": {"raw_msgs_per_s": rt_raw, "ours_msgs_per_s": rt_ours, "ratio": rt_ours / rt_raw},
        "network": {"bare_datagrams_per_s": net_bare, "with_endpoints_datagrams_per_s": net_decoded},
        "targets": {"round_trip_ratio_min": 0.65, "network_datagrams_per_s_min": 50000},
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    ok = rt_ours / rt_raw >= 0.65 and net_bare >= 50000
    print("targets met" if ok else "TARGETS MISSED (round-trip ratio >= 0.65, network >= 50,000 datagrams/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
