"""Two endpoints over the in-memory network on the virtual clock (full MAVLink bytes in between)."""
import hashlib

import pytest

from protocol.clock import VirtualScheduler
from protocol.codec import mavlink
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import build_model
from protocol.netsim import VirtualNetwork
from protocol.recording import PcapWriter, TlogWriter, read_tlog

GCS_ADDR = ("127.0.0.1", 14540)
VEH_ADDR = ("127.0.0.1", 14580)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM


class Pair:
    """A GCS (udpin-like: learns the vehicle) and a PX4-style vehicle sending to the GCS port."""

    def __init__(self, seed=1, model_factory=None, pcap=None, gcs_tlog=None, answer=mavlink.MAV_RESULT_ACCEPTED,
                 timeout_s=0.5, retries=3):
        self.sched = VirtualScheduler()
        self.net = VirtualNetwork(self.sched, seed=seed, pcap=pcap, model_factory=model_factory)
        self.gcs = Endpoint(EndpointConfig(255, 190, command_timeout_s=timeout_s, command_retries=retries))
        self.veh = Endpoint(EndpointConfig(1, 1, remotes=(GCS_ADDR,), mav_type=mavlink.MAV_TYPE_QUADROTOR,
                                           autopilot=mavlink.MAV_AUTOPILOT_PX4))
        self.answer = answer
        self.gcs_got, self.veh_got = [], []
        self.gcs_run = self.net.attach(self.gcs, GCS_ADDR, lambda msgs, src: self.gcs_got.extend(msgs), gcs_tlog)
        self.veh_run = self.net.attach(self.veh, VEH_ADDR, self._vehicle_app)

    def _vehicle_app(self, msgs, src):
        self.veh_got.extend(msgs)
        for m in msgs:
            if m.get_type() == "COMMAND_LONG" and self.answer is not None:
                self.veh.ack(m, self.answer)


def test_heartbeats_both_ways_discover_peers():
    p = Pair()
    p.sched.run_until(10.0)
    hb_at_gcs = [m for m in p.gcs_got if m.get_type() == "HEARTBEAT"]
    hb_at_veh = [m for m in p.veh_got if m.get_type() == "HEARTBEAT"]
    assert len(hb_at_gcs) == 11  # t = 0, 1, ..., 10
    assert (hb_at_gcs[0].type, hb_at_gcs[0].autopilot) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4)
    # The GCS only learns where the vehicle is from its first heartbeat (udpin semantics).
    assert len(hb_at_veh) == 10
    assert p.gcs.peers[(1, 1)].address == VEH_ADDR and p.gcs.peers[(1, 1)].lost == 0
    assert p.veh.peers[(255, 190)].address == GCS_ADDR


def test_command_with_ack():
    p = Pair()
    p.sched.run_until(1.5)
    pending = p.gcs_run.command_long(1, 1, ARM, [1])
    p.sched.run_until(2.0)
    assert pending.result.outcome == "accepted" and pending.result.attempts == 1
    cmds = [m for m in p.veh_got if m.get_type() == "COMMAND_LONG"]
    assert len(cmds) == 1 and cmds[0].param1 == 1.0


def test_command_denied_and_unanswered():
    p = Pair(answer=mavlink.MAV_RESULT_DENIED)
    p.sched.run_until(1.5)
    denied = p.gcs_run.command_long(1, 1, ARM, [1])
    p.sched.run_until(2.0)
    assert denied.result.outcome == "denied"
    p.answer = None
    silent = p.gcs_run.command_long(1, 1, ARM, [1])
    p.sched.run_until(10.0)
    assert silent.result.outcome == "timed_out" and silent.result.attempts == 4
    assert silent.result.elapsed_s == pytest.approx(2.0)  # (retries + 1) * timeout


def test_delay_shows_in_round_trip_and_link_statistics():
    def factory(src, dst):
        return build_model({"delay_ms": 120})

    p = Pair(model_factory=factory)
    p.sched.run_until(1.5)
    pending = p.gcs_run.command_long(1, 1, ARM, [1])
    p.sched.run_until(3.5)  # nothing in flight: the 3.0 s heartbeat arrived at 3.12 s
    assert pending.result.elapsed_s == pytest.approx(0.240)
    up = p.net.paths[(GCS_ADDR, VEH_ADDR)].stats
    assert up.mean_latency_s == pytest.approx(0.120)
    assert up.delivered == up.sent and up.lost == 0


def test_commands_survive_heavy_loss_with_retries():
    def factory(src, dst):
        return build_model({"loss": 0.4})

    p = Pair(seed=3, model_factory=factory, timeout_s=0.2, retries=10)
    p.sched.run_until(5.0)  # let discovery happen through the loss
    results = []
    for _ in range(30):
        pending = p.gcs_run.command_long(1, 1, ARM, [1])
        p.sched.run_for(3.0)
        results.append(pending.result)
    # P(one command fails) = P(11 round trips all fail) = (1 - 0.6**2)**11 ~ 7e-3, seeded: deterministic.
    assert all(r.outcome == "accepted" for r in results)
    assert max(r.attempts for r in results) > 1
    up = p.net.paths[(GCS_ADDR, VEH_ADDR)].stats
    assert 0.3 < up.lost / up.sent < 0.5
    # The vehicle's sequence-gap estimate of GCS->vehicle loss agrees with what the link dropped.
    peer = p.veh.peers[(255, 190)]
    assert abs(peer.lost - up.lost) <= 2


def run_recorded(tmp_path, seed, tag):
    tlog_path, pcap_path = tmp_path / f"{tag}.tlog", tmp_path / f"{tag}.pcap"

    def factory(src, dst):
        return build_model({"loss": 0.2, "delay_ms": 30, "jitter_ms": 20, "duplicate": 0.05})

    with TlogWriter(tlog_path) as tlog, PcapWriter(pcap_path) as pcap:
        p = Pair(seed=seed, model_factory=factory, pcap=pcap, gcs_tlog=tlog, timeout_s=0.3)
        for k in range(20):
            p.sched.run_until(1.0 + k)
            p.gcs_run.command_long(1, 1, ARM, [k % 2])
        p.sched.run_until(25.0)
    return tlog_path.read_bytes(), pcap_path.read_bytes()


def test_same_seed_gives_byte_identical_recordings(tmp_path):
    a = run_recorded(tmp_path, 11, "a")
    b = run_recorded(tmp_path, 11, "b")
    c = run_recorded(tmp_path, 12, "c")
    assert hashlib.sha256(a[0]).digest() == hashlib.sha256(b[0]).digest()
    assert a[1] == b[1]
    assert a[0] != c[0] and a[1] != c[1]  # and the seed matters
    packets = read_tlog(tmp_path / "a.tlog")
    assert len(packets) > 40


def test_injected_garbage_is_counted_and_the_link_keeps_working():
    p = Pair()
    p.sched.run_until(1.5)
    for junk in (b"\x00" * 10, b"\xfd\x09\x00\x00", bytes(range(256))):
        p.net.inject(junk, ("127.0.0.1", 9999), GCS_ADDR)
    assert p.gcs.addresses[("127.0.0.1", 9999)].malformed == 3
    pending = p.gcs_run.command_long(1, 1, ARM, [1])
    p.sched.run_until(2.0)
    assert pending.result.accepted


def test_datagrams_to_nowhere_are_counted():
    sched = VirtualScheduler()
    net = VirtualNetwork(sched)
    lonely = Endpoint(EndpointConfig(1, 1, remotes=(("127.0.0.1", 1),)))
    net.attach(lonely, VEH_ADDR)
    sched.run_until(2.0)
    assert net.drops["no_such_address"] == 3
