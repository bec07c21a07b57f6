"""The real-time driver (protocol/udp.py) on real loopback sockets, a real asyncio loop and the wall clock.

Every test is bounded by `asyncio.wait_for` (a few seconds) and waits for *events* (messages handed to
`on_messages`, bytes reaching a socket) rather than sleeping. Ports: the listening side binds port 0 and
the other side is pointed at `link.local_address`, so tests never collide with a running SITL or GCS.

Layout (PX4 SITL style): the ground station (sysid 255, compid 190) listens with `udpin:`, a vehicle
(sysid 1, compid 1) sends to it with `udpout:...?bind=127.0.0.1:0`; the GCS replies to the source
address it learned from the vehicle's packets.
"""
from __future__ import annotations

import asyncio
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable

import pytest

from tests.helpers import realtime_test
from tests.tshark import fields as tshark_fields

from protocol import udp
from protocol.codec import mavlink, new_mav
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import build_model, link_rng
from protocol.recording import PcapWriter, TlogWriter
from protocol.udp import open_link

pytestmark = pytest.mark.realtime

SEED = 20_240_613
HB_S = 0.05  # heartbeat period in these tests (20 Hz) so that discovery takes milliseconds
TEST_TIMEOUT_S = 6.0  # hard bound per test (asyncio.wait_for around the whole test body)
WAIT_S = 2.0  # bound for one awaited condition

GCS_ID = (255, 190)
VEHICLE_ID = (1, 1)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
ATTITUDE_ID = mavlink.MAVLINK_MSG_ID_ATTITUDE


# --------------------------------------------------------------------------------------------- helpers


def gcs_config(**kw: Any) -> EndpointConfig:
    kw.setdefault("heartbeat_interval_s", HB_S)
    return EndpointConfig(*GCS_ID, **kw)  # mav_type GCS, autopilot INVALID are the defaults


def vehicle_config(**kw: Any) -> EndpointConfig:
    kw.setdefault("heartbeat_interval_s", HB_S)
    return EndpointConfig(*VEHICLE_ID, mav_type=mavlink.MAV_TYPE_QUADROTOR, autopilot=mavlink.MAV_AUTOPILOT_PX4, **kw)


@dataclass
class Arrival:
    msg: Any
    source: Any
    t: float  # loop.time() when the driver handed it to the application

    @property
    def type(self) -> str:
        return self.msg.get_type()

    @property
    def seq(self) -> int:
        return self.msg.get_seq()

    @property
    def src(self) -> tuple[int, int]:
        return (self.msg.get_srcSystem(), self.msg.get_srcComponent())


class Inbox:
    """An `on_messages` handler that records arrivals and lets a test await a condition on them."""

    def __init__(self, then: Callable[[list, Any], None] | None = None) -> None:
        self.arrivals: list[Arrival] = []
        self._changed = asyncio.Event()
        self._then = then

    def __call__(self, msgs: list, source: Any) -> None:
        t = asyncio.get_running_loop().time()
        self.arrivals.extend(Arrival(m, source, t) for m in msgs)
        self._changed.set()
        if self._then is not None:
            self._then(msgs, source)

    def of(self, msg_type: str, src: tuple[int, int] | None = None) -> list[Arrival]:
        return [a for a in self.arrivals if a.type == msg_type and (src is None or a.src == src)]

    async def wait_until(self, predicate: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
        async def poll_on_arrivals() -> None:
            while not predicate():
                self._changed.clear()
                await self._changed.wait()
        try:
            await asyncio.wait_for(poll_on_arrivals(), timeout_s)
        except TimeoutError:
            got = [(a.type, a.src, a.seq) for a in self.arrivals[-10:]]
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}; last arrivals: {got}")

    async def wait_count(self, msg_type: str, n: int, src: tuple[int, int] | None = None,
                         timeout_s: float = WAIT_S) -> list[Arrival]:
        await self.wait_until(lambda: len(self.of(msg_type, src)) >= n, f"{n} x {msg_type} from {src}", timeout_s)
        return self.of(msg_type, src)


def command_acker(endpoint: Endpoint, result_for: Callable[[Any], int | None] = lambda cmd: ACCEPTED):
    """Vehicle application: ACK every COMMAND_LONG with result_for(cmd) (None: stay silent)."""

    def on_messages(msgs: list, source: Any) -> None:
        for m in msgs:
            if m.get_type() == "COMMAND_LONG":
                result = result_for(m)
                if result is not None:
                    endpoint.ack(m, result)  # the runner flushes after on_messages returns

    return on_messages


class Links:
    """Opens links and closes all of them at the end of the test, whatever happened."""

    def __init__(self) -> None:
        self.links: list[udp.MavlinkLink] = []

    async def open(self, conn: str, endpoint: Endpoint, on_messages=None, **options: Any) -> udp.MavlinkLink:
        link = await open_link(conn, endpoint, on_messages, **options)
        self.links.append(link)
        return link

    async def __aenter__(self) -> "Links":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        for link in self.links:
            link.close()  # the sockets close on the loop's next iterations (asyncio.run's shutdown)


async def gcs_and_vehicle(links: Links, gcs_ep: Endpoint, vehicle_ep: Endpoint, gcs_inbox: Inbox,
                          vehicle_inbox: Inbox, gcs_opts: dict | None = None, vehicle_opts: dict | None = None):
    gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, gcs_inbox, **(gcs_opts or {}))
    port = gcs.local_address[1]
    vehicle = await links.open(f"udpout:127.0.0.1:{port}?bind=127.0.0.1:0", vehicle_ep, vehicle_inbox,
                               **(vehicle_opts or {}))
    return gcs, vehicle


def heartbeat(mav_type: int = mavlink.MAV_TYPE_QUADROTOR, autopilot: int = mavlink.MAV_AUTOPILOT_PX4):
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, 0, 0, mavlink.MAV_STATE_STANDBY, 3)


def assert_consecutive(seqs: list[int], who: str) -> None:
    steps = [(b - a) & 0xFF for a, b in zip(seqs, seqs[1:])]
    assert steps and all(step == 1 for step in steps), f"{who}: sequence numbers {seqs} do not advance by one"


# --------------------------------------------------------------------------------------------- 1. discovery

@realtime_test()
async def test_discovery_by_heartbeat_both_ways_with_sequence_numbers_wrapping():
    loop = asyncio.get_running_loop()
    gcs_ep, vehicle_ep = Endpoint(gcs_config(), loop.time()), Endpoint(vehicle_config(), loop.time())
    vehicle_ep.mav.seq = 250  # start near the top so that both directions cross 255 -> 0

    def gcs_first_hears_vehicle(msgs, source):
        # The GCS has had nobody to send to until now: its first packet to the vehicle will carry seq 250.
        if len(gcs_in.arrivals) == len(msgs):
            gcs_ep.mav.seq = 250

    gcs_in, vehicle_in = Inbox(gcs_first_hears_vehicle), Inbox()
    async with Links() as links:
        gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, gcs_in)
        assert gcs.local_address[0] == "127.0.0.1" and gcs.local_address[1] != 0
        assert gcs_ep.destinations() == ()  # udpin: nobody to talk to until someone is heard
        vehicle = await links.open(f"udpout:127.0.0.1:{gcs.local_address[1]}?bind=127.0.0.1:0", vehicle_ep,
                                   vehicle_in)
        vehicle_addr, gcs_addr = vehicle.local_address, gcs.local_address
        assert vehicle_addr[0] == "127.0.0.1" and vehicle_addr[1] not in (0, gcs_addr[1])

        from_vehicle = await gcs_in.wait_count("HEARTBEAT", 12, VEHICLE_ID)
        from_gcs = await vehicle_in.wait_count("HEARTBEAT", 12, GCS_ID)

        # The GCS learned the vehicle (ids, reply address) from its heartbeats ...
        assert set(gcs_ep.peers) == {VEHICLE_ID}
        peer = gcs_ep.peers[VEHICLE_ID]
        assert peer.address == vehicle_addr and all(a.source == vehicle_addr for a in gcs_in.arrivals)
        assert gcs_ep.address_of(1) == vehicle_addr
        assert gcs_ep.destinations() == (vehicle_addr,)
        # ... and its own heartbeats went back to that address.
        assert set(vehicle_ep.peers) == {GCS_ID}
        assert vehicle_ep.peers[GCS_ID].address == gcs_addr
        assert all(a.source == gcs_addr for a in vehicle_in.arrivals)

        hb = from_vehicle[0].msg
        assert (hb.type, hb.autopilot, hb.mavlink_version) == (mavlink.MAV_TYPE_QUADROTOR,
                                                               mavlink.MAV_AUTOPILOT_PX4, 3)
        hb = from_gcs[0].msg
        assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID)

        # Sequence numbers: +1 per packet, modulo 256 (we crossed the wrap), no loss on loopback.
        for inbox, src, ep, who in ((gcs_in, VEHICLE_ID, gcs_ep, "vehicle"), (vehicle_in, GCS_ID, vehicle_ep, "gcs")):
            seqs = [a.seq for a in inbox.of("HEARTBEAT", src)]
            assert_consecutive(seqs, who)
            assert 255 in seqs and 0 in seqs, f"{who}: the wrap 255 -> 0 was not exercised: {seqs}"
            stats = ep.peers[src]
            assert (stats.lost, stats.duplicates, stats.reordered) == (0, 0, 0)
            assert stats.received == len(seqs) == stats.by_type[mavlink.MAVLINK_MSG_ID_HEARTBEAT]
            assert stats.last_seq == seqs[-1]
            assert stats.loss_ratio == 0.0
        assert gcs_ep.malformed == {} and vehicle_ep.malformed == {}
        assert gcs.socket_errors == 0 and vehicle.socket_errors == 0


@realtime_test()
async def test_two_vehicles_on_one_gcs_port_get_broadcasts_and_only_their_own_commands():
    loop = asyncio.get_running_loop()
    gcs_ep, gcs_in = Endpoint(gcs_config(), loop.time()), Inbox()
    v1_ep = Endpoint(vehicle_config(), loop.time())
    v2_ep = Endpoint(EndpointConfig(2, 1, heartbeat_interval_s=HB_S, mav_type=mavlink.MAV_TYPE_QUADROTOR,
                                    autopilot=mavlink.MAV_AUTOPILOT_PX4), loop.time())
    v1_in, v2_in = Inbox(command_acker(v1_ep)), Inbox(command_acker(v2_ep))
    async with Links() as links:
        gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, gcs_in)
        conn = f"udpout:127.0.0.1:{gcs.local_address[1]}?bind=127.0.0.1:0"
        v1 = await links.open(conn, v1_ep, v1_in)
        v2 = await links.open(conn, v2_ep, v2_in)
        await gcs_in.wait_until(lambda: {(1, 1), (2, 1)} <= set(gcs_ep.peers), "both vehicles heard")
        assert gcs_ep.address_of(1) == v1.local_address and gcs_ep.address_of(2) == v2.local_address
        assert set(gcs_ep.destinations()) == {v1.local_address, v2.local_address}
        await v1_in.wait_count("HEARTBEAT", 2, GCS_ID)  # broadcasts (heartbeats) reach both
        await v2_in.wait_count("HEARTBEAT", 2, GCS_ID)

        result = await gcs.command_long(2, 1, ARM, [1])
        assert (result.outcome, result.attempts) == ("accepted", 1)
        # The command went to vehicle 2's address only. Proof without sleeping: a GCS heartbeat sent after
        # the command reaches vehicle 1 (same socket pair, in order), and vehicle 1 saw no command at all.
        later = gcs_ep.mav.seq
        await v1_in.wait_until(lambda: any(a.seq == later for a in v1_in.of("HEARTBEAT", GCS_ID)),
                               f"GCS heartbeat seq {later} at vehicle 1")
        assert v1_in.of("COMMAND_LONG") == [] and v1_ep.drops["not_for_us"] == 0
        assert [c.msg.target_system for c in v2_in.of("COMMAND_LONG", GCS_ID)] == [2]
        assert [a.src for a in gcs_in.of("COMMAND_ACK")] == [(2, 1)]


@realtime_test()
async def test_udpout_to_a_host_name_sends_each_packet_once():
    """`udpout:localhost:PORT` (MAVProxy's classic spelling): once the GCS answers, the vehicle must
    not send everything twice, to ("localhost", PORT) and again to ("127.0.0.1", PORT)."""
    loop = asyncio.get_running_loop()
    gcs_ep, vehicle_ep = Endpoint(gcs_config(), loop.time()), Endpoint(vehicle_config(), loop.time())
    gcs_in, vehicle_in = Inbox(), Inbox()
    async with Links() as links:
        gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, gcs_in)
        vehicle = await links.open(f"udpout:localhost:{gcs.local_address[1]}", vehicle_ep, vehicle_in)
        await vehicle_in.wait_count("HEARTBEAT", 2, GCS_ID)  # the vehicle now has a route to sysid 255
        n = len(gcs_in.of("HEARTBEAT", VEHICLE_ID))
        hbs = await gcs_in.wait_count("HEARTBEAT", n + 6, VEHICLE_ID)
        peer = gcs_ep.peers[VEHICLE_ID]
        assert peer.duplicates == 0, (
            f"the GCS received {peer.duplicates} duplicate packets; the vehicle sends to "
            f"{vehicle_ep.destinations()} (one peer under two names)")
        assert_consecutive([a.seq for a in hbs], "vehicle via localhost")
        assert len(vehicle_ep.destinations()) == 1


@pytest.mark.parametrize("kind", ["udpout", "tcp"])
@realtime_test()
async def test_first_packet_sent_right_after_open_is_not_lost(kind):
    """The first heartbeat is due as soon as the link exists; it must reach the peer like every later one
    (loopback: no loss). The driver's out_path.stats (and pcap/tlog) record it as delivered either way."""
    loop = asyncio.get_running_loop()
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    vehicle_ep.mav.seq = 100
    first_seq = vehicle_ep.mav.seq
    received: list[int] = []
    got_three = asyncio.Event()
    server = None

    def record(msgs):
        received.extend(m.get_seq() for m in msgs if m.get_type() == "HEARTBEAT")
        if len(received) >= 3:
            got_three.set()

    async with Links() as links:
        if kind == "udpout":
            gcs_ep = Endpoint(gcs_config(heartbeat_interval_s=None), loop.time())
            gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, lambda msgs, src: record(msgs))
            conn = f"udpout:127.0.0.1:{gcs.local_address[1]}?bind=127.0.0.1:0"
        else:
            gcs_ep = Endpoint(gcs_config(heartbeat_interval_s=None), loop.time())

            async def serve(reader, writer):
                while data := await reader.read(4096):
                    record(gcs_ep.receive_bytes(data, "vehicle", loop.time()))
                writer.close()

            server = await asyncio.start_server(serve, "127.0.0.1", 0)
            conn = f"tcp:127.0.0.1:{server.sockets[0].getsockname()[1]}"
        try:
            vehicle = await links.open(conn, vehicle_ep)
            await asyncio.wait_for(got_three.wait(), WAIT_S)
            assert received[0] == first_seq, (
                f"{kind}: the first heartbeat (seq {first_seq}) never arrived; first received was seq "
                f"{received[0]}, yet out_path.stats says {vehicle.out_path.stats}")
            assert_consecutive(received, kind)
        finally:
            if server is not None:
                server.close()


# --------------------------------------------------------------------------------------------- 2. command + ACK

@realtime_test()
async def test_command_long_is_acked_accepted_or_denied():
    loop = asyncio.get_running_loop()
    gcs_ep, vehicle_ep = Endpoint(gcs_config(), loop.time()), Endpoint(vehicle_config(), loop.time())
    # The vehicle arms (param1 = 1) but refuses to disarm (param1 = 0).
    vehicle_in = Inbox(command_acker(vehicle_ep, lambda cmd: ACCEPTED if cmd.param1 == 1 else DENIED))
    gcs_in = Inbox()
    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(links, gcs_ep, vehicle_ep, gcs_in, vehicle_in)
        await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)  # the GCS has a route to sysid 1

        result = await gcs.command_long(1, 1, ARM, [1])
        assert (result.outcome, result.mav_result, result.attempts) == ("accepted", ACCEPTED, 1)
        assert result.accepted
        assert (result.command, result.target_system, result.target_component) == (ARM, 1, 1)
        assert 0 < result.elapsed_s < gcs_ep.config.command_timeout_s

        result = await gcs.command_long(1, 1, ARM, [0])
        assert (result.outcome, result.mav_result, result.attempts) == ("denied", DENIED, 1)
        assert not result.accepted

        cmds = vehicle_in.of("COMMAND_LONG", GCS_ID)
        assert [(c.msg.param1, c.msg.confirmation, c.msg.target_system, c.msg.target_component, c.msg.command)
                for c in cmds] == [(1.0, 0, 1, 1, ARM), (0.0, 0, 1, 1, ARM)]
        acks = gcs_in.of("COMMAND_ACK", VEHICLE_ID)
        assert [(a.msg.command, a.msg.result, a.msg.target_system, a.msg.target_component) for a in acks] == [
            (ARM, ACCEPTED, *GCS_ID), (ARM, DENIED, *GCS_ID)]
        assert len(gcs_ep.commands) == 0  # nothing left in flight


# --------------------------------------------------------------------------------------------- 3. loss, retries, timeout

@realtime_test(timeout_s=10.0)
async def test_commands_survive_loss_with_retries():
    # Uplink (GCS faults_out) loses 50 %, the vehicle's reply path (its faults_out) 20 %: one attempt
    # succeeds with p = 0.5 * 0.8 = 0.4 (late ACKs of earlier attempts only help). With retries=30 a
    # command has 31 attempts, so P(one command times out) = 0.6**31 = 1.3e-7 and P(any of the 20 times
    # out) <= 20 * 0.6**31 = 2.7e-6. (The suggested retries=8 with 50 % uplink loss alone would fail a
    # run with 1 - (1 - 0.5**9)**20 = 3.8 %: flaky, hence more retries with a shorter timeout.)
    # P(all 20 succeed at the first attempt) = 0.4**20 = 1.1e-8, so "some needed a retry" is safe too.
    # Expected attempts per command 2.5 -> ~1.5 * 0.05 s = 75 ms per command, ~1.5 s for the test.
    loop = asyncio.get_running_loop()
    retries = 30
    gcs_ep = Endpoint(gcs_config(command_timeout_s=0.05, command_retries=retries), loop.time())
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    vehicle_in, gcs_in = Inbox(command_acker(vehicle_ep)), Inbox()
    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(
            links, gcs_ep, vehicle_ep, gcs_in, vehicle_in,
            gcs_opts=dict(faults_out=build_model({"loss": 0.5}), rng=link_rng(SEED, "gcs-vehicle1", "uplink")),
            vehicle_opts=dict(faults_out=build_model({"loss": 0.2}), rng=link_rng(SEED, "gcs-vehicle1", "downlink")))
        await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)

        results = []
        for i in range(20):
            results.append(await gcs.command_long(1, 1, ARM, [1, i]))
        outcomes = [r.outcome for r in results]
        attempts = [r.attempts for r in results]
        assert outcomes == ["accepted"] * 20, list(zip(outcomes, attempts))
        assert all(1 <= a <= retries + 1 for a in attempts)
        assert max(attempts) > 1, f"no command needed a retry: {attempts}"
        # The loss happened in the driver's out path, and the retries were real resends.
        assert gcs.out_path.stats.lost > 0 and vehicle.out_path.stats.lost > 0
        got = vehicle_in.of("COMMAND_LONG", GCS_ID)
        assert {c.msg.param2 for c in got} == set(range(20))  # every command reached the vehicle
        assert len(got) <= sum(attempts)
        for i, r in enumerate(results):
            confirmations = [c.msg.confirmation for c in got if c.msg.param2 == i]
            # each resend carries confirmation = attempt index; none beyond what the GCS sent
            assert confirmations == sorted(confirmations) and max(confirmations) < r.attempts, (i, confirmations)


@realtime_test()
async def test_command_to_silent_vehicle_times_out_after_all_retries():
    loop = asyncio.get_running_loop()
    timeout_s, retries = 0.05, 3
    gcs_ep = Endpoint(gcs_config(command_timeout_s=timeout_s, command_retries=retries), loop.time())
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    gcs_in, vehicle_in = Inbox(), Inbox()  # the vehicle never answers
    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(links, gcs_ep, vehicle_ep, gcs_in, vehicle_in)
        await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)

        result = await gcs.command_long(1, 1, ARM, [1])
        assert (result.outcome, result.mav_result, result.attempts) == ("timed_out", None, retries + 1)
        assert not result.accepted
        # first send + `retries` resends, each after timeout_s; given up timeout_s after the last one
        expected_s = (retries + 1) * timeout_s
        assert expected_s - 0.005 <= result.elapsed_s < expected_s + 0.5

        cmds = await vehicle_in.wait_count("COMMAND_LONG", retries + 1, GCS_ID)
        assert [c.msg.confirmation for c in cmds] == list(range(retries + 1))
        assert len(gcs_ep.commands) == 0


@realtime_test()
async def test_per_command_timeout_applies_to_every_attempt():
    """`command_long(..., timeout_s=...)` overrides the configured timeout for that command.

    The override must pace the resends too, not only the wait for the first ACK: with timeout_s=0.05 and
    2 retries the command gives up after ~0.15 s (configured 0.5 s would make it 1.05 s)."""
    loop = asyncio.get_running_loop()
    gcs_ep = Endpoint(gcs_config(command_timeout_s=0.5, command_retries=2), loop.time())
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    gcs_in, vehicle_in = Inbox(), Inbox()
    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(links, gcs_ep, vehicle_ep, gcs_in, vehicle_in)
        await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)

        result = await gcs.command_long(1, 1, ARM, [1], timeout_s=0.05)
        assert (result.outcome, result.attempts) == ("timed_out", 3)
        cmds = vehicle_in.of("COMMAND_LONG", GCS_ID)
        gaps = [round(b.t - a.t, 3) for a, b in zip(cmds, cmds[1:])]
        assert result.elapsed_s < 0.3, (
            f"timed out after {result.elapsed_s:.3f} s; gaps between attempts {gaps} s: the resends used "
            "the configured command_timeout_s (0.5) instead of the per-command timeout_s (0.05)")


# --------------------------------------------------------------------------------------------- 4. delay model

@realtime_test()
async def test_delay_model_on_the_real_driver_delays_delivery():
    loop = asyncio.get_running_loop()
    delay_s = 0.150
    # GCS without heartbeats: its out path then carries exactly the one command, so counts are exact.
    gcs_ep = Endpoint(gcs_config(heartbeat_interval_s=None), loop.time())
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    vehicle_in, gcs_in = Inbox(command_acker(vehicle_ep)), Inbox()
    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(
            links, gcs_ep, vehicle_ep, gcs_in, vehicle_in,
            gcs_opts=dict(faults_out=build_model({"delay_ms": delay_s * 1e3}), rng=link_rng(SEED, "gcs", "out")))
        await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)
        stats = gcs.out_path.stats
        assert (stats.sent, stats.delivered) == (0, 0)

        t_sent = loop.time()
        pending = gcs.runner.command_long(1, 1, ARM, [1])
        assert (stats.sent, stats.delivered) == (1, 0)  # held by the model, not yet on the wire
        result = await asyncio.wait_for(gcs.wait(pending), WAIT_S)

        assert (result.outcome, result.attempts) == ("accepted", 1)
        assert delay_s <= result.elapsed_s < 1.0
        (cmd,) = vehicle_in.of("COMMAND_LONG", GCS_ID)
        assert delay_s <= cmd.t - t_sent < 1.0  # it reached the vehicle only after the delay
        assert (stats.sent, stats.delivered, stats.lost, stats.duplicated) == (1, 1, 0, 0)
        assert stats.mean_latency_s == pytest.approx(delay_s, abs=1e-6)  # the model's delay, per datagram
        assert stats.as_dict()["mean_latency_ms"] == pytest.approx(delay_s * 1e3)
        # The vehicle's undelayed path counts too: every heartbeat plus the ACK.
        assert vehicle.out_path.stats.sent == vehicle.out_path.stats.delivered >= 2
        assert gcs.in_path.stats.delivered == len(gcs_in.arrivals)


# --------------------------------------------------------------------------------------------- 5. streams

@realtime_test(timeout_s=8.0)
async def test_set_message_interval_changes_the_stream_rate_over_udp():
    loop = asyncio.get_running_loop()
    gcs_ep = Endpoint(gcs_config(), loop.time())
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    t0 = loop.time()

    def attitude(now: float):
        return mavlink.MAVLink_attitude_message(int((now - t0) * 1e3), 0.25, -0.5, 1.5, 0.0, 0.0, 0.0)

    vehicle_ep.register_stream(ATTITUDE_ID, attitude, 0.05, loop.time())  # 20 Hz by default

    def serve_streams(msgs, source):
        for m in msgs:
            if m.get_type() == "COMMAND_LONG":
                result = vehicle_ep.handle_stream_command(m, loop.time())
                if result is not None:
                    vehicle_ep.ack(m, result)

    vehicle_in, gcs_in = Inbox(serve_streams), Inbox()

    async def rate_hz(after_index: int, intervals: int) -> float:
        """Rate from the arrival times of `intervals + 1` ATTITUDE messages after the first `after_index`."""
        att = await gcs_in.wait_count("ATTITUDE", after_index + intervals + 1, VEHICLE_ID, timeout_s=3.0)
        window = att[after_index:after_index + intervals + 1]
        return intervals / (window[-1].t - window[0].t)

    async with Links() as links:
        gcs, vehicle = await gcs_and_vehicle(links, gcs_ep, vehicle_ep, gcs_in, vehicle_in)
        before = await rate_hz(0, 10)
        assert before == pytest.approx(20.0, rel=0.15)

        result = await gcs.command_long(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [ATTITUDE_ID, 100_000])
        assert result.outcome == "accepted"
        n_before = len(gcs_in.of("ATTITUDE", VEHICLE_ID))  # everything up to the ACK was at the old rate
        after = await rate_hz(n_before, 8)
        assert after == pytest.approx(10.0, rel=0.15)
        assert before / after == pytest.approx(2.0, rel=0.2)

        # The vehicle reports the new interval, and the stream content decodes.
        result = await gcs.command_long(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, [ATTITUDE_ID])
        assert result.outcome == "accepted"
        (reply,) = await gcs_in.wait_count("MESSAGE_INTERVAL", 1, VEHICLE_ID)
        assert (reply.msg.message_id, reply.msg.interval_us) == (ATTITUDE_ID, 100_000)
        att = gcs_in.of("ATTITUDE", VEHICLE_ID)[-1].msg
        assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.25, -0.5, 1.5))
        # A message the vehicle cannot produce is refused.
        result = await gcs.command_long(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                        [mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000])
        assert result.outcome == "unsupported"


# --------------------------------------------------------------------------------------------- 6. malformed input

@realtime_test()
async def test_malformed_datagrams_are_counted_and_later_valid_ones_still_delivered():
    loop = asyncio.get_running_loop()
    gcs_ep = Endpoint(gcs_config(), loop.time())
    gcs_in = Inbox()
    sender = new_mav(1, 1)

    def pack(msg, **kw) -> bytes:
        data = msg.pack(sender, **kw)
        sender.seq = (sender.seq + 1) & 0xFF
        return data

    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        raw.bind(("127.0.0.1", 0))
        raw.setblocking(False)
        raw_addr = raw.getsockname()[:2]
        async with Links() as links:
            gcs = await links.open("udpin:127.0.0.1:0", gcs_ep, gcs_in)
            dest = gcs.local_address
            good = pack(heartbeat())
            bad_crc = bytearray(pack(heartbeat()))
            bad_crc[-1] ^= 0xFF
            hostile = [
                b"definitely not mavlink",  # bad_prefix
                good[:9],  # truncated (a frame cut in the middle)
                bytes(bad_crc),  # bad_crc
                pack(heartbeat(), force_mavlink1=True),  # mavlink1 (not accepted by default)
                b"",  # an empty datagram
            ]
            for data in hostile:
                raw.sendto(data, dest)
            valid = pack(heartbeat())
            raw.sendto(valid, dest)

            # Same socket, same order on loopback: once the valid one is in, all the junk was processed.
            (hb,) = await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID)
            assert hb.source == raw_addr and hb.seq == 3
            assert bytes(hb.msg.get_msgbuf()) == valid
            stats = gcs_ep.addresses[raw_addr]
            assert stats.datagrams == len(hostile) + 1
            assert stats.bytes == sum(map(len, hostile)) + len(valid)
            assert dict(stats.drops) == {"bad_prefix": 1, "truncated": 1, "bad_crc": 1, "mavlink1": 1}
            assert stats.malformed == 4
            assert dict(gcs_ep.malformed) == dict(stats.drops)
            assert len(gcs_in.arrivals) == 1  # none of the junk reached the application

            # The link is alive: the GCS now knows the sender and its heartbeats come back to that socket.
            assert gcs_ep.peers[VEHICLE_ID].address == raw_addr
            reply = await asyncio.wait_for(loop.sock_recv(raw, 4096), WAIT_S)
            parsed = new_mav(0, 0).parse_buffer(reply)
            assert [m.get_type() for m in parsed] == ["HEARTBEAT"]
            assert (parsed[0].get_srcSystem(), parsed[0].get_srcComponent()) == GCS_ID
            assert gcs.socket_errors == 0
    finally:
        raw.close()


# --------------------------------------------------------------------------------------------- 7. TCP client

class TcpVehicle:
    """An ArduPilot-SITL-like vehicle as an asyncio TCP server: its own Endpoint fed with receive_bytes.

    On each connection it writes one HEARTBEAT split into two writes (the second only after the GCS
    has received the first half), then ACKs COMMAND_LONGs and answers GCS heartbeats with its own.
    """

    def __init__(self, split_ack: Callable[[], Any]) -> None:
        self.loop = asyncio.get_running_loop()
        self.endpoint = Endpoint(vehicle_config(heartbeat_interval_s=None), self.loop.time())
        self.inbox = Inbox(command_acker(self.endpoint, lambda cmd: ACCEPTED))
        self.split_ack = split_ack  # awaited between the two halves of the first heartbeat
        self.connections: list[tuple[str, int]] = []
        self.connected = asyncio.Event()
        self.split_packet: bytes | None = None
        self.writers: list[asyncio.StreamWriter] = []
        self.server: asyncio.Server | None = None

    async def start(self, port: int = 0) -> int:
        self.server = await asyncio.start_server(self._serve, "127.0.0.1", port)
        return self.server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        self.server.close()
        for writer in self.writers:
            writer.close()
        await self.server.wait_closed()

    def _flush(self, peer, writer) -> None:
        for data, dst in self.endpoint.datagrams_to_send():
            if dst == peer:  # older connections' addresses linger in the endpoint's broadcast list
                writer.write(data)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")[:2]
        self.writers.append(writer)
        self.connections.append(peer)
        self.connected.set()
        ep = self.endpoint
        ep.add_remote(peer)
        try:
            if self.split_packet is None:
                ep.send(heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA))
                ((data, _),) = ep.datagrams_to_send()
                self.split_packet = data
                cut = len(data) // 2
                writer.write(data[:cut])
                await writer.drain()
                await self.split_ack()
                writer.write(data[cut:])
            while chunk := await reader.read(4096):
                msgs = ep.receive_bytes(chunk, peer, self.loop.time())
                self.inbox(msgs, peer)
                if any(m.get_type() == "HEARTBEAT" for m in msgs):
                    ep.send(heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA))
                self._flush(peer, writer)
        except ConnectionError:
            pass
        finally:
            writer.close()


@realtime_test()
async def test_tcp_client_split_frame_heartbeats_command_and_reconnect(monkeypatch):
    monkeypatch.setattr(udp, "TCP_RECONNECT_S", 0.05)
    loop = asyncio.get_running_loop()
    gcs_ep = Endpoint(gcs_config(), loop.time())
    gcs_in = Inbox()

    # Record every chunk the GCS endpoint is fed from the stream, to prove the frame really arrived split.
    chunks: list[tuple[bytes, int]] = []
    chunk_arrived = asyncio.Event()
    original_receive_bytes = gcs_ep.receive_bytes

    def receive_bytes(data, source, now):
        msgs = original_receive_bytes(data, source, now)
        chunks.append((bytes(data), len(msgs)))
        chunk_arrived.set()
        return msgs

    gcs_ep.receive_bytes = receive_bytes

    async def first_half_received():
        await asyncio.wait_for(chunk_arrived.wait(), WAIT_S)

    vehicle = TcpVehicle(first_half_received)
    port = await vehicle.start()
    async with Links() as links:
        try:
            gcs = await links.open(f"tcp:127.0.0.1:{port}", gcs_ep, gcs_in)
            server_addr = ("127.0.0.1", port)

            hb = (await gcs_in.wait_count("HEARTBEAT", 1, VEHICLE_ID))[0]
            half = len(vehicle.split_packet) // 2
            assert chunks[0] == (vehicle.split_packet[:half], 0)  # first half alone: nothing decoded yet
            assert chunks[1][0].startswith(vehicle.split_packet[half:]) and chunks[1][1] >= 1
            assert bytes(hb.msg.get_msgbuf()) == vehicle.split_packet
            assert (hb.msg.type, hb.msg.autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
            assert hb.source == server_addr and gcs_ep.peers[VEHICLE_ID].address == server_addr
            assert gcs.local_address[0] == "127.0.0.1" and gcs.local_address == vehicle.connections[0]

            # Heartbeats the other way, then a command and its ACK over the stream.
            gcs_hbs = await vehicle.inbox.wait_count("HEARTBEAT", 3, GCS_ID)
            assert gcs_hbs[0].msg.type == mavlink.MAV_TYPE_GCS
            assert_consecutive([a.seq for a in gcs_hbs], "gcs over tcp")
            result = await gcs.command_long(1, 1, ARM, [1])
            assert (result.outcome, result.attempts) == ("accepted", 1)
            await gcs_in.wait_count("HEARTBEAT", 3, VEHICLE_ID)  # the vehicle's answers keep coming
            assert gcs_ep.malformed == {} and vehicle.endpoint.malformed == {}
            assert gcs_ep.peers[VEHICLE_ID].lost == 0

            # The vehicle goes away. The link notices, fails to reconnect while nobody listens ...
            attempts: list[str] = []
            failed = asyncio.Event()
            original_connect = gcs._connect_tcp

            async def counting_connect():
                try:
                    await original_connect()
                except OSError as exc:
                    attempts.append(type(exc).__name__)
                    failed.set()
                    raise
                attempts.append("connected")

            gcs._connect_tcp = counting_connect
            vehicle.connected.clear()
            await vehicle.stop()
            await asyncio.wait_for(failed.wait(), WAIT_S)
            assert "connected" not in attempts

            # ... and reconnects once the vehicle is back on the same port.
            assert await vehicle.start(port) == port
            await asyncio.wait_for(vehicle.connected.wait(), WAIT_S)
            assert len(vehicle.connections) == 2 and vehicle.connections[1] != vehicle.connections[0]
            n = len(vehicle.inbox.of("HEARTBEAT", GCS_ID))
            await vehicle.inbox.wait_count("HEARTBEAT", n + 2, GCS_ID)  # heartbeats flow on the new connection
            assert vehicle.inbox.arrivals[-1].source == vehicle.connections[1]
            result = await gcs.command_long(1, 1, ARM, [1])
            assert (result.outcome, result.attempts) == ("accepted", 1)
            assert attempts[-1] == "connected" and attempts.count("connected") == 1
        finally:
            gcs_ep.receive_bytes = original_receive_bytes
            await vehicle.stop()


# --------------------------------------------------------------------------------------------- 8. recording

UDP_FIELDS = ["ip.src", "ip.dst", "udp.srcport", "udp.dstport", "ip.ttl", "frame.time_epoch", "udp.payload"]


def test_tlog_and_pcap_recorded_by_the_real_driver(tmp_path, read_with_mavutil):
    tlog_path, pcap_path = tmp_path / "gcs.tlog", tmp_path / "gcs.pcap"
    info: dict[str, Any] = {}

    @realtime_test()
    async def exchange():
        loop = asyncio.get_running_loop()
        gcs_ep, vehicle_ep = Endpoint(gcs_config(), loop.time()), Endpoint(vehicle_config(), loop.time())
        gcs_in, vehicle_in = Inbox(), Inbox()
        tlog, pcap = TlogWriter(tlog_path), PcapWriter(pcap_path)
        info["t_start"] = loop.time() + (gcs_epoch := _epoch_offset(loop))
        try:
            async with Links() as links:
                gcs, vehicle = await gcs_and_vehicle(links, gcs_ep, vehicle_ep, gcs_in, vehicle_in,
                                                     gcs_opts=dict(tlog=tlog, pcap=pcap))
                await gcs_in.wait_count("HEARTBEAT", 4, VEHICLE_ID)
                await vehicle_in.wait_count("HEARTBEAT", 4, GCS_ID)
                gcs.close()  # stop the GCS, then let its last heartbeat land at the vehicle
                last_sent = (gcs_ep.mav.seq - 1) & 0xFF
                await vehicle_in.wait_until(lambda: vehicle_in.arrivals[-1].seq == last_sent,
                                            f"GCS heartbeat seq {last_sent} at the vehicle")
                info.update(gcs_addr=gcs.local_address, vehicle_addr=vehicle.local_address,
                            gcs_received=[bytes(a.msg.get_msgbuf()) for a in gcs_in.arrivals],
                            vehicle_received=[bytes(a.msg.get_msgbuf()) for a in vehicle_in.arrivals],
                            out_stats=gcs.out_path.stats, in_stats=gcs.in_path.stats)
        finally:
            tlog.close()
            pcap.close()
        info["t_end"] = loop.time() + gcs_epoch

    exchange()
    gcs_port, vehicle_port = info["gcs_addr"][1], info["vehicle_addr"][1]
    assert info["gcs_addr"][0] == info["vehicle_addr"][0] == "127.0.0.1"

    # tlog: every heartbeat the GCS sent and every packet it received, in time order.
    msgs = read_with_mavutil(tlog_path)
    assert msgs and {m.get_type() for m in msgs} == {"HEARTBEAT"}
    sent = [bytes(m.get_msgbuf()) for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == GCS_ID]
    received = [bytes(m.get_msgbuf()) for m in msgs if (m.get_srcSystem(), m.get_srcComponent()) == VEHICLE_ID]
    assert len(sent) + len(received) == len(msgs)
    assert received == info["gcs_received"]
    assert sent == info["vehicle_received"]  # what the GCS logged as sent is what the vehicle got
    assert len(sent) == info["out_stats"].sent and len(received) == info["in_stats"].delivered
    assert all(m.type == mavlink.MAV_TYPE_GCS for m in msgs if m.get_srcSystem() == 255)
    assert all(m.type == mavlink.MAV_TYPE_QUADROTOR for m in msgs if m.get_srcSystem() == 1)
    stamps = [m._timestamp for m in msgs]
    assert stamps == sorted(stamps)
    assert info["t_start"] - 0.01 <= stamps[0] and stamps[-1] <= info["t_end"] + 0.01

    # pcap: both directions, right addresses and ports, the same bytes, nothing marked dropped.
    records = tshark_fields(pcap_path, UDP_FIELDS)
    out = [r for r in records if (r["udp.srcport"], r["udp.dstport"]) == (str(gcs_port), str(vehicle_port))]
    inc = [r for r in records if (r["udp.srcport"], r["udp.dstport"]) == (str(vehicle_port), str(gcs_port))]
    assert len(out) + len(inc) == len(records) and out and inc
    assert all(r["ip.src"] == r["ip.dst"] == "127.0.0.1" and r["ip.ttl"] == "64" for r in records)
    assert [bytes.fromhex(r["udp.payload"]) for r in out] == sent
    assert [bytes.fromhex(r["udp.payload"]) for r in inc] == received
    times = [float(r["frame.time_epoch"]) for r in records]
    assert info["t_start"] - 0.01 <= min(times) and max(times) <= info["t_end"] + 0.01


def _epoch_offset(loop: asyncio.AbstractEventLoop) -> float:
    return time.time() - loop.time()  # loop time -> UNIX time, as the driver computes it


# --- the TCP server link (tcpin: ArduPilot SITL's SERIAL0) ------------------------------------

@realtime_test(timeout_s=30.0)
async def test_tcp_server_serves_clients_forgets_those_that_hang_up_and_drops_for_one_that_stops_reading():
    loop = asyncio.get_running_loop()
    vehicle_ep = Endpoint(vehicle_config(), loop.time())
    # A fast stream of a large message: a client that stops reading fills its buffer in seconds.
    vehicle_ep.register_stream(mavlink.MAVLINK_MSG_ID_STATUSTEXT,
                               lambda now: mavlink.MAVLink_statustext_message(6, b"x" * 50), 0.001, loop.time())
    async with Links() as links:
        server = await links.open("tcpin:127.0.0.1:0", vehicle_ep)
        port = server.local_address[1]
        # A reading client hears the vehicle at once, before it says anything (it is a destination).
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        parser_ep = Endpoint(gcs_config(heartbeat_interval_s=None), loop.time())
        data = await asyncio.wait_for(reader.read(4096), WAIT_S)
        assert any(m.get_type() in ("HEARTBEAT", "STATUSTEXT")
                   for m in parser_ep.receive_bytes(data, "vehicle", loop.time()))
        peer = writer.get_extra_info("sockname")[:2]
        # It speaks (the vehicle learns a route to 255 there), then hangs up: routes and broadcasts forget it.
        writer.write(new_mav(255, 190).heartbeat_encode(6, 8, 0, 0, 4).pack(new_mav(255, 190)))
        await writer.drain()
        deadline = loop.time() + WAIT_S
        while vehicle_ep.address_of(255) != peer and loop.time() < deadline:
            await asyncio.sleep(0.01)
        assert vehicle_ep.address_of(255) == peer
        writer.close()
        deadline = loop.time() + WAIT_S
        while peer in vehicle_ep.destinations() and loop.time() < deadline:
            await asyncio.sleep(0.01)
        assert vehicle_ep.address_of(255) is None and peer not in vehicle_ep.destinations()
        # A client that connects and never reads: what it cannot take is dropped, not buffered.
        stuck = socket.create_connection(("127.0.0.1", port))
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            deadline = loop.time() + WAIT_S
            while not server._clients and loop.time() < deadline:
                await asyncio.sleep(0.01)
            (client,) = server._clients.values()
            client.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)  # kernel: no slack
            deadline = loop.time() + 15.0
            while server.client_frames_dropped == 0 and loop.time() < deadline:
                await asyncio.sleep(0.05)
            assert server.client_frames_dropped > 0
            assert client.get_write_buffer_size() <= udp.CLIENT_BUFFER_BYTES + 300
        finally:
            stuck.close()
