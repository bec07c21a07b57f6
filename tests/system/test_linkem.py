"""`formation linkem` (tools/linkem.py): the UDP link emulator on real loopback sockets.

The proxy runs in-process as part of the test's event loop (so both ends of a measurement read the
same `loop.time()`), plus one test of the real command in a subprocess. Every test body is bounded
by `asyncio.wait_for`, and waits for *events* (datagrams arriving, counters reaching a value) with a
timeout; the only timed waits pace the senders. Datagrams are sent in batches that wait for the
proxy to have read the previous batch, so the kernel never drops any on loopback and the seeded
fault models decide alone what is lost.

Layout: the test's "ground station" and "vehicle" are plain UDP sockets on 127.0.0.1 (port 0); the
proxy listens with `udpin:127.0.0.1:0` and sends to the vehicle with `udpout:127.0.0.1:<its port>`.
"""
from __future__ import annotations

import asyncio
import math
import random
import re
import signal
import socket
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.faults import FaultConfigError, build_model, link_rng
from protocol.runner import LinkPath
from tests.helpers import realtime_test, Sender, heartbeat_msg
from tests.tshark import fields as tshark_fields
from tools import linkem
from tools.linkem import DOWNLINK, LINK_NAME, UPLINK, Direction, LinkEmulator, fault_spec, summary_text

pytestmark = pytest.mark.realtime

ROOT = Path(__file__).resolve().parents[2]
SEED = 20_250_101
WAIT_S = 3.0            # bound for one awaited condition
BATCH = 25              # datagrams sent before waiting for the proxy to have read them


# --------------------------------------------------------------------------------------------- helpers


async def wait_until(condition: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    """Wait for `condition` (checked every millisecond or so); fail naming `what` after `timeout_s`."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not condition():
        if loop.time() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.001)


@dataclass
class Arrival:
    data: bytes
    source: tuple[str, int]
    t: float  # loop time


class Peer(asyncio.DatagramProtocol):
    """A test socket on 127.0.0.1: records what arrives (bytes, source, loop time); can echo it back."""

    def __init__(self, echo: bool = False) -> None:
        self.echo = echo
        self.arrivals: list[Arrival] = []
        self.transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open(cls, echo: bool = False) -> "Peer":
        peer = cls(echo)
        peer.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.sock.bind(("127.0.0.1", 0))
        peer.sock.setblocking(False)
        await asyncio.get_running_loop().create_datagram_endpoint(lambda: peer, sock=peer.sock)
        return peer

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.arrivals.append(Arrival(data, addr[:2], asyncio.get_running_loop().time()))
        if self.echo:
            self.send(data, addr[:2])

    @property
    def address(self) -> tuple[str, int]:
        return self.transport.get_extra_info("sockname")[:2]

    @property
    def data(self) -> list[bytes]:
        return [a.data for a in self.arrivals]

    def send(self, data: bytes, addr: tuple[str, int]) -> None:
        if data:
            self.transport.sendto(data, addr)
        else:
            self.sock.sendto(data, addr)  # asyncio's sendto skips empty datagrams

    def close(self) -> None:
        self.transport.close()


def loopback(address: tuple[str, int]) -> tuple[str, int]:
    return ("127.0.0.1", address[1])


async def proxy_for(vehicle: Peer, **options: Any) -> LinkEmulator:
    return await LinkEmulator("udpin:127.0.0.1:0", f"udpout:127.0.0.1:{vehicle.address[1]}", **options).start()


async def send_batched(peer: Peer, datagrams: list[bytes], dst: tuple[str, int], received: Callable[[], int]) -> None:
    """Send in batches, each once the proxy has read everything sent before (`received()` counts it)."""
    base = received()
    for start in range(0, len(datagrams), BATCH):
        for data in datagrams[start:start + BATCH]:
            peer.send(data, dst)
        target = base + min(start + BATCH, len(datagrams))
        await wait_until(lambda: received() >= target, f"the proxy to read {target - base} datagrams")


async def settled(em: LinkEmulator, *expected: tuple[Peer, Callable[[], int]]) -> None:
    """Wait until nothing is queued in the proxy and each peer has received what the proxy forwarded."""
    await wait_until(lambda: em.uplink.queued == 0 and em.downlink.queued == 0
                     and all(len(peer.arrivals) >= count() for peer, count in expected),
                     "the proxy's queues to drain and the forwarded datagrams to arrive")
    for peer, count in expected:
        assert len(peer.arrivals) == count()


def ping(sender: Sender, i: int) -> bytes:
    """A MAVLink PING with the index in its 32-bit seq field: every packet is unique."""
    return sender.pack(mavlink.MAVLink_ping_message(i, i, 0, 0))


def parse_stats_line(line: str) -> dict[str, str]:
    return dict(re.findall(r"(\w+)=(\S+)", line))


# --------------------------------------------------------------------------------------------- 1. forwarding

@realtime_test()
async def test_forwards_both_ways_byte_identically():
    vehicle, client = await Peer.open(), await Peer.open()
    gcs, px4 = Sender(255, 190), Sender(1, 1)
    rng = random.Random(1)
    hb = gcs.heartbeat()
    uplink = [
        hb,
        gcs.pack(heartbeat_msg(), mavlink1=True),
        gcs.heartbeat() + gcs.heartbeat(),               # two packets in one datagram
        b"\x00garbage, not MAVLink\xff",
        b"",                                             # an empty datagram is forwarded too
        hb[:7],                                          # a truncated packet
        hb[:-1] + bytes([hb[-1] ^ 0xFF]),                # bad CRC
        bytes(rng.getrandbits(8) for _ in range(1400)),
        b"\xfd" * 5000,                                  # longer than the parser looks at
    ]
    downlink = [px4.heartbeat(), b"\xfe\x09 not really", px4.heartbeat() + b"trailing junk", b""]
    em = await proxy_for(vehicle)
    try:
        for data in uplink:
            client.send(data, loopback(em.listen_address))
        await wait_until(lambda: len(vehicle.arrivals) == len(uplink), "the uplink datagrams at the vehicle")
        assert vehicle.data == uplink
        proxy_port = vehicle.arrivals[0].source[1]
        assert proxy_port == em.vehicle_side_address[1] and {a.source for a in vehicle.arrivals} == {("127.0.0.1", proxy_port)}
        assert em.client == client.address

        for data in downlink:
            vehicle.send(data, ("127.0.0.1", proxy_port))
        await wait_until(lambda: len(client.arrivals) == len(downlink), "the downlink datagrams at the client")
        assert client.data == downlink
        assert {a.source for a in client.arrivals} == {loopback(em.listen_address)}
    finally:
        summary = em.close()
        vehicle.close()
        client.close()

    up, down = summary[UPLINK], summary[DOWNLINK]
    assert (up["received"], up["forwarded"], up["dropped"], up["queued"]) == (len(uplink), len(uplink), 0, 0)
    assert up["mavlink_packets"] == 4  # v2, v1, and the two in one datagram
    assert up["non_mavlink"] == 5 and up["unparsed"] == 1 and up["stats_errors"] == 0
    assert up["malformed"]["bad_crc"] >= 1 and up["by_message"] == {"HEARTBEAT": 4}
    assert (down["received"], down["forwarded"], down["mavlink_packets"], down["non_mavlink"]) == (4, 4, 2, 2)
    assert up["components"] == {"255/190": {"received": 4, "lost": 0, "duplicates": 0, "reordered": 0,
                                            "loss_ratio": 0.0}}


# --------------------------------------------------------------------------------------------- 2. statistics

N_STAT = 2000
INTERVAL_S = 0.002


@realtime_test(timeout_s=20.0)
async def test_loss_and_delay_over_loopback_match_the_settings():
    """2000 datagrams each way at 2 ms intervals, both directions at once: uplink loss 0.2 + 50 ms,
    downlink 20 ms and no loss. The downlink loses nothing (uplink loss does not leak into it)."""
    loop = asyncio.get_running_loop()
    vehicle, client = await Peer.open(), await Peer.open()
    em = await proxy_for(vehicle, uplink="delay_ms=50,loss=0.2", downlink="delay_ms=20", seed=SEED)
    try:
        client.send(b"hello", loopback(em.listen_address))  # the proxy learns where replies go
        await wait_until(lambda: em.client is not None, "the proxy to learn the client")
        gcs, px4 = Sender(255, 190), Sender(1, 1)
        up = [ping(gcs, i) for i in range(N_STAT)]
        down = [ping(px4, i) for i in range(N_STAT)]
        sent_at_up: dict[bytes, float] = {}
        sent_at_down: dict[bytes, float] = {}
        to_proxy_ground, to_proxy_vehicle = loopback(em.listen_address), loopback(em.vehicle_side_address)

        def send(i: int) -> None:
            sent_at_up[up[i]] = loop.time()
            client.send(up[i], to_proxy_ground)
            sent_at_down[down[i]] = loop.time()
            vehicle.send(down[i], to_proxy_vehicle)

        t0 = loop.time() + 0.01
        for i in range(N_STAT):
            loop.call_at(t0 + i * INTERVAL_S, send, i)
        await wait_until(lambda: em.uplink.received == N_STAT + 1 and em.downlink.received == N_STAT,
                         "every datagram at the proxy", timeout_s=N_STAT * INTERVAL_S + WAIT_S)
        await settled(em, (vehicle, lambda: em.uplink.forwarded), (client, lambda: em.downlink.forwarded))
    finally:
        summary = em.close()
        vehicle.close()
        client.close()

    up_arrivals = [a for a in vehicle.arrivals if a.data in sent_at_up]
    share = len(up_arrivals) / N_STAT
    sigma = math.sqrt(0.8 * 0.2 / N_STAT)
    up_delays_ms = [(a.t - sent_at_up[a.data]) * 1e3 for a in up_arrivals]
    down_delays_ms = [(a.t - sent_at_down[a.data]) * 1e3 for a in client.arrivals]
    print(f"uplink forwarded share {share:.4f} (0.8 +- 5 sigma = {5 * sigma:.4f}); "
          f"delay mean {statistics.mean(up_delays_ms):.2f} ms min {min(up_delays_ms):.2f} max {max(up_delays_ms):.2f}; "
          f"downlink {len(client.arrivals)}/{N_STAT}, delay mean {statistics.mean(down_delays_ms):.2f} ms")

    assert abs(share - 0.8) <= 5 * sigma
    assert 40.0 <= statistics.mean(up_delays_ms) <= 60.0
    assert min(up_delays_ms) >= 49.9  # a fixed delay: never early
    assert summary[UPLINK]["dropped"] + summary[UPLINK]["forwarded"] == N_STAT + 1
    assert summary[UPLINK]["mean_latency_ms"] == pytest.approx(50.0, abs=1e-6)  # what the model planned

    assert sorted(a.data for a in client.arrivals) == sorted(down)  # downlink: no loss at all
    assert summary[DOWNLINK]["dropped"] == 0 and summary[DOWNLINK]["forwarded"] == N_STAT
    assert 10.0 <= statistics.mean(down_delays_ms) <= 30.0 and min(down_delays_ms) >= 19.9
    # The MAVLink view: every PING parsed, no gaps before the proxy.
    assert summary[UPLINK]["by_message"] == {"PING": N_STAT} and summary[UPLINK]["non_mavlink"] == 1
    assert summary[DOWNLINK]["by_message"] == {"PING": N_STAT} and summary[DOWNLINK]["seq_loss"]["lost"] == 0


async def _downlink_pattern(uplink: str, n: int = 300) -> tuple[list[int], dict]:
    """Indices of the downlink datagrams that reached the client, with `uplink` faults on the other way."""
    vehicle, client = await Peer.open(), await Peer.open()
    em = await proxy_for(vehicle, uplink=uplink, downlink="loss=0.3", seed=SEED)
    try:
        client.send(b"hello", loopback(em.listen_address))
        await wait_until(lambda: em.client is not None, "the proxy to learn the client")
        up = [b"U%d" % i for i in range(n)]
        down = [b"D%d" % i for i in range(n)]
        for start in range(0, n, BATCH):  # interleaved: both directions busy at once
            for i in range(start, min(start + BATCH, n)):
                client.send(up[i], loopback(em.listen_address))
                vehicle.send(down[i], loopback(em.vehicle_side_address))
            target = min(start + BATCH, n)
            await wait_until(lambda: em.uplink.received >= target + 1 and em.downlink.received >= target,
                             "the proxy to read the batch")
        await settled(em, (vehicle, lambda: em.uplink.forwarded), (client, lambda: em.downlink.forwarded))
    finally:
        summary = em.close()
        vehicle.close()
        client.close()
    return [int(a.data[1:]) for a in client.arrivals], summary


@realtime_test()
async def test_directions_draw_from_independent_streams():
    """Same seed, same downlink model: whatever the uplink does (nothing, or loss, delay, duplicates),
    the downlink drops exactly the same datagrams, the ones its own stream picks."""
    quiet, _ = await _downlink_pattern(uplink="")
    busy, summary = await _downlink_pattern(uplink="loss=0.5,duplicate=0.3,delay_ms=3")
    assert busy == quiet
    assert summary[UPLINK]["dropped"] > 100 and summary[UPLINK]["duplicated"] > 20  # the uplink was busy

    model, rng = build_model({"loss": 0.3}), link_rng(SEED, LINK_NAME, DOWNLINK)
    expected = [i for i in range(300) if model.transmit(b"x", 0.0, rng)]
    assert quiet == expected
    assert summary[DOWNLINK]["dropped"] == 300 - len(expected) and 60 < 300 - len(expected) < 120


# --------------------------------------------------------------------------------------------- 3. reporting

@realtime_test(timeout_s=10.0)
async def test_statistics_lines_and_final_summary():
    vehicle = await Peer.open(echo=True)
    client = await Peer.open()
    lines: list[str] = []
    stop = asyncio.Event()
    args = linkem.build_parser().parse_args([
        "--listen", "udpin:127.0.0.1:0", "--to", f"udpout:127.0.0.1:{vehicle.address[1]}",
        "--uplink", "loss=0.25", "--downlink", "delay_ms=5", "--seed", str(SEED), "--stats-every", "0.05"])
    task = asyncio.create_task(linkem.run_proxy(args, lines.append, stop))
    try:
        await wait_until(lambda: any(line.startswith("linkem: ground side") for line in lines), "the startup line")
        port = int(re.search(r" on [\d.]+:(\d+);", lines[0])[1])
        gcs = Sender(255, 190)
        packets = []
        for i in range(110):
            packet = gcs.heartbeat()
            if i % 11 != 5:  # 10 packets are never sent: gaps in the sequence before the proxy
                packets.append(packet)
        datagrams = packets + [b"junk %d" % i for i in range(5)]
        sent = 0
        for start in range(0, len(datagrams), BATCH):
            batch = datagrams[start:start + BATCH]
            for data in batch:
                client.send(data, ("127.0.0.1", port))
            sent += len(batch)
            n = sent
            await wait_until(lambda: any(f"received={n} " in line for line in lines if " uplink " in line),
                             f"a stats line counting {n} uplink datagrams")

        def settled_lines() -> tuple[dict, dict] | None:
            if len(lines) < 2 or " uplink " not in lines[-2] or " downlink " not in lines[-1]:
                return None
            up, down = parse_stats_line(lines[-2]), parse_stats_line(lines[-1])
            if up["queued"] != "0" or down["queued"] != "0" or int(down["received"]) != len(vehicle.arrivals) \
                    or int(down["forwarded"]) != len(client.arrivals):
                return None
            return up, down
        await wait_until(lambda: settled_lines() is not None, "a stats line with everything delivered")
        up_line, down_line = settled_lines()
        stop.set()
        summary = await task
    finally:
        stop.set()
        if not task.done():
            task.cancel()
        vehicle.close()
        client.close()

    n = len(datagrams)
    # The live lines: plain key=value, consistent with what the test sent and received.
    assert up_line["received"] == str(n) and int(up_line["forwarded"]) == len(vehicle.arrivals)
    assert int(up_line["forwarded"]) + int(up_line["dropped"]) == n
    assert up_line["mavlink"] == "100" and up_line["non_mavlink"] == "5" and up_line["seq_loss"] == "9.1%"
    assert down_line["received"] == down_line["forwarded"] == str(len(client.arrivals))
    assert down_line["dropped"] == "0" and down_line["latency_ms"] == "5.0"
    assert sorted(client.data) == sorted(vehicle.data)  # the echo came back whole
    # The summary: the same counts, in the returned dict and in the printed text.
    up, down = summary[UPLINK], summary[DOWNLINK]
    assert (up["received"], up["forwarded"], up["dropped"]) == (n, len(vehicle.arrivals), n - len(vehicle.arrivals))
    assert 15 <= up["dropped"] <= 45  # loss=0.25 of 105
    assert up["by_message"] == {"HEARTBEAT": 100} and up["malformed"] == {"bad_prefix": 5}
    assert up["seq_loss"] == {"lost": 10, "expected": 110, "ratio": pytest.approx(10 / 110, abs=1e-6)}
    assert (down["received"], down["forwarded"], down["queued"]) == (len(vehicle.arrivals),) * 2 + (0,)
    assert summary["ground_side"]["sources"] == {f"127.0.0.1:{client.address[1]}": n}
    text = lines[-1]
    assert text == summary_text(summary) and text.startswith("linkem: summary after")
    assert f"received={n} forwarded={up['forwarded']} dropped={up['dropped']}" in text
    assert "by message: HEARTBEAT=100" in text and "255/190: 9.1% (10 lost of 110)" in text


@realtime_test()
async def test_replies_go_to_the_most_recent_client_and_others_are_counted():
    vehicle, a, b = await Peer.open(), await Peer.open(), await Peer.open()
    em = await proxy_for(vehicle)
    listen, to_proxy = loopback(em.listen_address), loopback(em.vehicle_side_address)
    try:
        vehicle.send(b"before anyone", to_proxy)  # no client yet: counted, not sent anywhere
        await wait_until(lambda: em.downlink.received == 1, "the first downlink datagram")
        assert em.downlink.no_peer == 1 and em.client is None

        for sender, reply, expect in ((a, b"r1", a), (b, b"r2", b), (a, b"r3", a)):
            sender.send(b"from " + repr(sender.address).encode(), listen)
            await wait_until(lambda: em.client == sender.address, "the client switch")
            vehicle.send(reply, to_proxy)
            await wait_until(lambda: expect.data[-1:] == [reply], f"{reply!r} at the most recent client")
        assert a.data == [b"r1", b"r3"] and b.data == [b"r2"]
        assert len(vehicle.arrivals) == 3  # every client's datagrams go uplink

        # The vehicle sending to the listen port (PX4 before it has heard anyone): downlink, not a client.
        vehicle.send(b"px4 to 14540", listen)
        await wait_until(lambda: a.data[-1:] == [b"px4 to 14540"], "the vehicle's datagram at the client")
        assert em.client == a.address and em.vehicle_on_listen == 1 and len(vehicle.arrivals) == 3
    finally:
        summary = em.close()
        for peer in (vehicle, a, b):
            peer.close()
    ground = summary["ground_side"]
    assert ground["sources"] == {f"127.0.0.1:{a.address[1]}": 2, f"127.0.0.1:{b.address[1]}": 1}
    assert ground["peer_switches"] == 2 and ground["peer"] == f"127.0.0.1:{a.address[1]}"
    text = summary_text(summary)
    assert "peer switches 2" in text and "1 datagrams from the vehicle arrived on the --listen socket" in text


# --------------------------------------------------------------------------------------------- 4. garbage

def _garbage(rng: random.Random, valid: bytes) -> bytes:
    kind = rng.randrange(5)
    if kind == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 600)))
    if kind == 1:  # MAVLink-looking: a magic byte, then random header and payload
        return bytes([rng.choice((0xFD, 0xFE))]) + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 300)))
    if kind == 2:  # a valid packet with bytes flipped
        data = bytearray(valid)
        for _ in range(rng.randrange(1, 4)):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
        return bytes(data)
    if kind == 3:  # truncated / extended valid packets
        return valid[:rng.randrange(len(valid))] + bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 20)))
    return bytes([0xFD]) * rng.randrange(1, 400)


@realtime_test()
async def test_garbage_never_crashes_it():
    """400 hostile datagrams each way through a lossy, duplicating link; then a valid packet still passes."""
    rng = random.Random(7)
    valid = Sender(1, 1).heartbeat()
    up = [_garbage(rng, valid) for _ in range(400)]
    down = [_garbage(rng, valid) for _ in range(400)]
    vehicle, client = await Peer.open(), await Peer.open()
    em = await proxy_for(vehicle, downlink="loss=0.1,duplicate=0.1", seed=SEED)
    try:
        await send_batched(client, up, loopback(em.listen_address), lambda: em.uplink.received)
        await settled(em, (vehicle, lambda: em.uplink.forwarded))
        assert vehicle.data == up  # ideal uplink: every datagram, byte for byte, in order
        await send_batched(vehicle, down, loopback(em.vehicle_side_address), lambda: em.downlink.received)
        await settled(em, (client, lambda: em.downlink.forwarded))
        assert set(client.data) <= set(down)
        gcs = Sender(255, 190)
        fine = gcs.heartbeat()
        client.send(fine, loopback(em.listen_address))
        await wait_until(lambda: vehicle.data[-1:] == [fine], "a valid packet after the garbage")
    finally:
        summary = em.close()
        vehicle.close()
        client.close()
    up_s, down_s = summary[UPLINK], summary[DOWNLINK]
    assert up_s["received"] == up_s["forwarded"] == 401 and up_s["stats_errors"] == down_s["stats_errors"] == 0
    assert down_s["received"] == 400 and down_s["dropped"] > 0 and down_s["duplicated"] > 0
    assert down_s["forwarded"] == 400 - down_s["dropped"] + down_s["duplicated"]
    assert up_s["non_mavlink"] > 250 and up_s["by_message"].get("HEARTBEAT", 0) >= 1


class _FakeSide:
    peer = ("127.0.0.1", 9)

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def local_for(self, peer):
        return ("127.0.0.1", 8)

    def sendto(self, data: bytes, dst) -> bool:
        self.sent.append(data)
        return True


_mavlinkish = st.one_of(
    st.binary(max_size=400),
    st.builds(lambda magic, rest: bytes([magic]) + rest, st.sampled_from([0xFD, 0xFE]), st.binary(max_size=300)),
    st.builds(lambda cut, junk: Sender(3, 1).heartbeat()[:cut] + junk, st.integers(0, 30), st.binary(max_size=30)),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_mavlinkish, max_size=20), st.sampled_from([("127.0.0.1", 1), ("127.0.0.1", 2)]))
def test_statistics_never_raise_and_forward_untouched(datagrams, source):
    side = _FakeSide()
    direction = Direction(UPLINK, side, lambda sink: LinkPath(VirtualScheduler(), sink))
    for i, data in enumerate(datagrams):
        direction.push(data, source, float(i))
    assert side.sent == datagrams
    assert direction.stats_errors == 0 and direction.received == len(datagrams)
    assert direction.non_mavlink <= len(datagrams) and direction.mavlink_packets >= 0
    direction.snapshot()
    direction.line()


# --------------------------------------------------------------------------------------------- 5. pcap

PCAP_FIELDS = ["ip.src", "ip.dst", "udp.srcport", "udp.dstport", "ip.ttl", "ip.checksum.status",
               "udp.checksum.status", "udp.payload"]


@realtime_test()
async def test_pcap_records_both_directions_with_ttl_0_for_dropped(tmp_path):
    pcap_path = tmp_path / "linkem.pcap"
    vehicle, client = await Peer.open(echo=True), await Peer.open()
    em = await proxy_for(vehicle, uplink="loss=0.4", downlink="loss=0.2,delay_ms=2", seed=SEED, pcap=pcap_path)
    try:
        up = [b"up %d" % i for i in range(200)]
        await send_batched(client, up, loopback(em.listen_address), lambda: em.uplink.received)
        await settled(em, (vehicle, lambda: em.uplink.forwarded), (client, lambda: em.downlink.forwarded))
        ports = em.listen_address[1], em.vehicle_side_address[1]
    finally:
        summary = em.close()
        vehicle.close()
        client.close()
    assert em.pcap.closed

    records = tshark_fields(pcap_path, PCAP_FIELDS, checksums=True)
    assert len(records) == summary["pcap"]["records"]
    listen_port, vehicle_side_port = (str(p) for p in ports)
    to_vehicle = [r for r in records if (r["udp.srcport"], r["udp.dstport"]) == (vehicle_side_port, str(vehicle.address[1]))]
    to_client = [r for r in records if (r["udp.srcport"], r["udp.dstport"]) == (listen_port, str(client.address[1]))]
    assert len(to_vehicle) + len(to_client) == len(records)
    assert all(r["ip.src"] == r["ip.dst"] == "127.0.0.1" and r["ip.checksum.status"] == r["udp.checksum.status"] == "1"
               for r in records)

    def split(recs):
        return ([bytes.fromhex(r["udp.payload"]) for r in recs if r["ip.ttl"] == "64"],
                [bytes.fromhex(r["udp.payload"]) for r in recs if r["ip.ttl"] == "0"])
    up_sent, up_dropped = split(to_vehicle)
    assert up_sent == vehicle.data and len(up_dropped) == summary[UPLINK]["dropped"] > 50
    assert sorted(up_sent + up_dropped) == sorted(up)
    down_sent, down_dropped = split(to_client)
    assert down_sent == client.data and len(down_dropped) == summary[DOWNLINK]["dropped"] > 5
    assert sorted(down_sent + down_dropped) == sorted(vehicle.data)


# --------------------------------------------------------------------------------------------- 6. command line

def test_fault_specs_from_shorthand_and_toml(tmp_path):
    spec = fault_spec("loss=0.2, delay_ms=100", UPLINK)
    assert spec.text == "loss=0.2,delay_ms=100" and "BernoulliLoss(p=0.2)" in spec.describe()
    assert fault_spec("", UPLINK).model is None and fault_spec(None, DOWNLINK).model is None
    faults = tmp_path / "faults.toml"
    faults.write_text("[links.default]\ndelay_ms = 10\n[links.default.uplink]\nloss = 1.0\n"
                      "[plain]\nchain = [{model = \"delay\", delay_ms = 7}]\n[bad]\nloss = 2\n")
    rng = link_rng(0, LINK_NAME, UPLINK)
    uplink = fault_spec(f"@{faults}#links.default", UPLINK).model
    downlink = fault_spec(f"@{faults}#links.default", DOWNLINK).model
    assert uplink.transmit(b"x", 0.0, rng) == [] and downlink.transmit(b"x", 0.0, rng) == [(0.01, b"x")]
    assert fault_spec(f"@{faults}#plain", UPLINK).model.transmit(b"x", 1.0, rng) == [(1.007, b"x")]
    with pytest.raises(FaultConfigError, match=r"faults.toml: bad.loss: must be a number in \[0, 1\], got 2"):
        fault_spec(f"@{faults}#bad", UPLINK)
    with pytest.raises(FaultConfigError, match=r"no table \[links.vehicle\]"):
        fault_spec(f"@{faults}#links.vehicle.3", UPLINK)
    with pytest.raises(FaultConfigError, match="cannot read"):
        fault_spec(f"@{tmp_path}/missing.toml", UPLINK)


def test_help_and_bad_arguments_exit_2_naming_the_problem(capsys):
    from tools.formation_cli import main
    with pytest.raises(SystemExit) as exit_info:
        main(["linkem", "--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and "usage: formation linkem" in out
    assert all(word in out for word in ("--listen", "--to", "--uplink", "--downlink", "--pcap", "delay_ms=100"))
    base = ["linkem", "--listen", "udpin:127.0.0.1:0", "--to", "udpout:127.0.0.1:14580"]
    for extra, message in ((["--uplink", "delay_ms=100,loss=1.5"], "argument --uplink: loss: must be a number in [0, 1], got 1.5"),
                           (["--downlink", "lag=3"], "argument --downlink: lag: unknown key; valid keys:"),
                           (["--uplink", "delay_ms"], "argument --uplink: expected key=value, got 'delay_ms'"),
                           (["--uplink", "@/nonexistent/f.toml"], "/nonexistent/f.toml: cannot read"),
                           (["--seed", "-1"], "argument --seed: expected a non-negative integer")):
        with pytest.raises(SystemExit) as exit_info:
            main(base + extra)
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and message in err, (extra, err)
    with pytest.raises(SystemExit) as exit_info:
        main(["linkem", "--listen", "tcp:127.0.0.1:5760", "--to", "udpout:127.0.0.1:14580"])
    assert exit_info.value.code == 2 and "linkem forwards UDP datagrams" in capsys.readouterr().err


@realtime_test()
async def test_duration_stops_it():
    vehicle = await Peer.open()
    lines: list[str] = []
    args = linkem.build_parser().parse_args(["--listen", "udpin:127.0.0.1:0", "--to", f"udpout:127.0.0.1:{vehicle.address[1]}",
                                             "--duration", "0.3", "--stats-every", "0.1"])
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    summary = await linkem.run_proxy(args, lines.append)
    vehicle.close()
    assert 0.3 <= loop.time() - t0 < 1.5 and summary["elapsed_s"] == pytest.approx(0.3, abs=0.1)
    assert 2 <= sum(line.startswith("linkem t=") and " uplink " in line for line in lines) <= 3 and lines[-1].startswith("linkem: summary after")


@realtime_test(timeout_s=25.0)
async def test_cli_subprocess_forwards_reports_and_stops_on_sigterm(tmp_path):
    pcap_path = tmp_path / "cli.pcap"
    vehicle, client = await Peer.open(echo=True), await Peer.open()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tools", "linkem", "--listen", "udpin:127.0.0.1:0",
        "--to", f"udpout:127.0.0.1:{vehicle.address[1]}", "--uplink", "loss=0.5", "--downlink", "delay_ms=10",
        "--seed", "7", "--stats-every", "0.1", "--pcap", str(pcap_path),
        cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    lines: list[str] = []

    async def read_lines() -> None:
        while line := await proc.stdout.readline():
            lines.append(line.decode().rstrip("\n"))
    reader = asyncio.create_task(read_lines())
    try:
        await wait_until(lambda: bool(lines) or proc.returncode is not None, "the startup line", timeout_s=15.0)
        assert lines and lines[0].startswith("linkem: ground side"), (lines, await proc.stderr.read())
        port = int(re.search(r" on [\d.]+:(\d+);", lines[0])[1])
        gcs = Sender(255, 190)
        datagrams = [gcs.heartbeat() for _ in range(60)]
        for start in range(0, 60, 20):
            for data in datagrams[start:start + 20]:
                client.send(data, ("127.0.0.1", port))
            n = start + 20
            await wait_until(lambda: any(f" uplink   received={n} " in line for line in lines),
                             f"a stats line counting {n} uplink datagrams")
        await wait_until(lambda: len(client.arrivals) == len(vehicle.arrivals)
                         and any(f"downlink received={len(vehicle.arrivals)} forwarded={len(client.arrivals)} "
                                 in line for line in lines), "the echoes back at the client")
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), 10.0)
        await reader
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        vehicle.close()
        client.close()
    stderr = (await proc.stderr.read()).decode()
    assert rc == 0, stderr
    text = "\n".join(lines)
    assert "linkem: uplink loss=0.5 -> Chain([BernoulliLoss(p=0.5)])" in text
    summary_at = text.index("linkem: summary after")
    forwarded = len(vehicle.arrivals)
    assert 10 <= forwarded <= 50
    assert f"received=60 forwarded={forwarded} dropped={60 - forwarded} " in text[summary_at:]
    assert f"received={forwarded} forwarded={forwarded} dropped=0 " in text[summary_at:]
    assert "by message: HEARTBEAT=60" in text[summary_at:]
    records = re.search(r"pcap: .*cli.pcap \((\d+) records\)", text)[1]
    # closed and complete: header + records, every record whole (parsed by hand, no tshark needed here)
    blob = pcap_path.read_bytes()
    offset, count, ttl0 = 24, 0, 0
    while offset < len(blob):
        incl_len = int.from_bytes(blob[offset + 8:offset + 12], "little")
        frame = blob[offset + 16:offset + 16 + incl_len]
        assert len(frame) == incl_len
        ttl0 += frame[14 + 8] == 0  # Ethernet header 14 bytes, TTL at IPv4 offset 8
        offset += 16 + incl_len
        count += 1
    assert count == int(records) == 60 + forwarded and ttl0 == 60 - forwarded
