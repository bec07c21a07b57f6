"""The mesh radio medium (protocol/mesh.py): who hears which datagram, when, with which faults."""
import json

import numpy as np
import pytest

from protocol import fastcodec
from protocol.clock import VirtualScheduler
from protocol.codec import mavlink, new_mav
from protocol.endpoint import Endpoint, EndpointConfig
from protocol.faults import build_model
from protocol.geo import GeoOrigin
from protocol.mesh import (
    MeshConfigError,
    MeshRelay,
    MeshSpec,
    attach_virtual,
    relay_paths_ideal,
)
from protocol.netsim import VirtualNetwork

GEO = GeoOrigin()
RELAY = ("127.0.0.1", 26000)
GROUND = 255


def addr(sysid):
    return ("127.0.0.1", 26001 if sysid == GROUND else 25000 + sysid - 1)


class Node:
    """One mesh radio's codec (its own sequence numbers), packing real MAVLink 2 frames."""

    def __init__(self, sysid, compid=191):
        self.sysid = sysid
        self.mav = new_mav(sysid, compid)

    def pack(self, msg):
        frame = fastcodec.pack(msg, self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def position(self, north_m, east_m, down_m):
        lat, lon, alt = GEO.to_geodetic(north_m, east_m, down_m)
        return self.pack(mavlink.MAVLink_global_position_int_message(
            0, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), 0, 0, 0, 0, 0))

    def heartbeat(self):
        return self.pack(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                           mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def command(self, target_system):
        return self.pack(mavlink.MAVLink_command_long_message(target_system, 1, mavlink.MAV_CMD_DO_SET_MODE,
                                                              0, 1, 0, 0, 0, 0, 0, 0))


def relay(seed=1, **spec):
    spec.setdefault("comm_range_m", 5.0)
    return MeshRelay(MeshSpec(**spec), GEO, seed)


def place(r, positions, now=0.0):
    """Each sysid reports its position (NED metres); returns the Nodes."""
    nodes = {}
    for sysid, ned in positions.items():
        nodes[sysid] = Node(sysid)
        if ned is None:
            r.receive(nodes[sysid].heartbeat(), addr(sysid), now)
        else:
            r.receive(nodes[sysid].position(*ned), addr(sysid), now)
    return nodes


def hearers(outputs):
    return sorted(a[1] - 25000 + 1 if a[1] != 26001 else GROUND for _, a, _ in outputs)


def test_range_rule_in_out_and_exactly_at_range():
    r = relay(comm_range_m=5.0)
    # 2 is exactly 5 m above 1 (altitudes are whole millimetres: exact), 3 is 4.9 m north, 4 is 5.1 m east.
    nodes = place(r, {1: (0.0, 0.0, 0.0), 2: (0.0, 0.0, -5.0), 3: (4.9, 0.0, 0.0), 4: (0.0, 5.1, 0.0)})
    assert r.position_ned_m(2).tolist() == [0.0, 0.0, -5.0]
    out = r.receive(nodes[1].heartbeat(), addr(1), 1.0)
    assert hearers(out) == [2, 3]
    assert all(at == 1.0 for at, _, _ in out) and all(d == out[0][2] for _, _, d in out)  # bytes unchanged
    stats = r.pair_stats()
    assert stats[(1, 4)].out_of_range >= 1 and stats[(1, 4)].sent == 0
    assert stats[(1, 2)].sent == stats[(1, 2)].delivered >= 1
    # 4 hears nobody and nobody hears it: 3 and 4 are 7.0 m apart, 2 and 4 7.1 m
    assert r.receive(nodes[4].heartbeat(), addr(4), 1.0) == []


def test_positions_move_nodes_in_and_out_of_range():
    r = relay(comm_range_m=5.0)
    nodes = place(r, {1: (0, 0, 0), 2: (10, 0, 0)})
    assert r.receive(nodes[1].heartbeat(), addr(1), 1.0) == []
    out = r.receive(nodes[2].position(4, 0, 0), addr(2), 2.0)  # the datagram that moves it is heard
    assert hearers(out) == [1]
    assert hearers(r.receive(nodes[1].heartbeat(), addr(1), 2.1)) == [2]


def test_unplaced_nodes_reach_and_hear_only_ground_nodes():
    r = relay()
    nodes = place(r, {1: (0, 0, 0), 2: None, GROUND: None})  # 2 never reported a position
    assert r.position_ned_m(2) is None
    assert hearers(r.receive(nodes[2].heartbeat(), addr(2), 1.0)) == [GROUND]
    assert hearers(r.receive(nodes[1].heartbeat(), addr(1), 1.0)) == [GROUND]
    assert r.unplaced >= 2
    assert hearers(r.receive(nodes[GROUND].heartbeat(), addr(GROUND), 1.0)) == [1, 2]


def test_ground_nodes_have_no_range_limit():
    r = relay(comm_range_m=5.0)
    nodes = place(r, {1: (0, 0, 0), 2: (3000.0, -4000.0, -100.0), GROUND: None})
    assert hearers(r.receive(nodes[2].heartbeat(), addr(2), 1.0)) == [GROUND]
    assert hearers(r.receive(nodes[GROUND].heartbeat(), addr(GROUND), 1.0)) == [1, 2]
    # Another sysid may be declared a ground node (a second ground station).
    r = relay(ground_sysids=frozenset({200, GROUND}))
    nodes = place(r, {1: (0, 0, 0), 200: (1e4, 0, 0), GROUND: None})
    assert hearers(r.receive(nodes[1].heartbeat(), addr(1), 1.0)) == [200, GROUND]


def test_targeted_frames_go_only_to_their_target():
    r = relay(comm_range_m=5.0)
    nodes = place(r, {1: (0, 0, 0), 2: (1, 0, 0), 3: (2, 0, 0), 4: (50, 0, 0), GROUND: None})
    assert hearers(r.receive(nodes[GROUND].command(2), addr(GROUND), 1.0)) == [2]
    assert hearers(r.receive(nodes[GROUND].command(4), addr(GROUND), 1.0)) == [4]  # ground: no range
    assert hearers(r.receive(nodes[1].command(3), addr(1), 1.0)) == [3]
    assert hearers(r.receive(nodes[1].command(GROUND), addr(1), 1.0)) == [GROUND]
    assert r.receive(nodes[1].command(4), addr(1), 1.0) == []  # still the range rule
    assert r.pair_stats()[(1, 4)].out_of_range >= 1
    assert r.receive(nodes[1].command(9), addr(1), 1.0) == [] and r.no_destination == 1  # no such node
    # Two frames in one datagram: the union of their audiences; an untargeted one makes it a broadcast.
    assert hearers(r.receive(nodes[1].command(2) + nodes[1].command(3), addr(1), 1.0)) == [2, 3]
    assert hearers(r.receive(nodes[1].command(2) + nodes[1].heartbeat(), addr(1), 1.0)) == [2, 3, GROUND]


def test_each_direction_has_its_own_model():
    r = relay(comm_range_m=10.0, links={"default": {"delay_ms": 20}, "pair": {"1-2": {"loss": 1.0}}})
    nodes = place(r, {1: (0, 0, 0), 2: (1, 0, 0), 3: (0, 1, 0)})
    for k in range(50):
        r.receive(nodes[1].heartbeat(), addr(1), 1.0 + k)
        r.receive(nodes[2].heartbeat(), addr(2), 1.0 + k)
    stats = r.pair_stats()
    assert stats[(1, 2)].delivered == 0 and stats[(1, 2)].lost == stats[(1, 2)].sent >= 50  # what 2 hears of 1
    assert stats[(2, 1)].lost == 0 and stats[(2, 1)].delivered >= 50                        # the other direction
    assert stats[(1, 3)].lost == 0 and stats[(1, 3)].delivered >= 50
    # The pair's keys override the default's, the others stay: 2 -> 1 has the default 20 ms.
    assert stats[(2, 1)].mean_delay_s == pytest.approx(0.020)
    assert MeshSpec(comm_range_m=5, links={"default": {"delay_ms": 20}, "pair": {"1-2": {"loss": 1.0}}}
                    ).vehicle_link_config(1, 2) == {"delay_ms": 20, "loss": 1.0}


def test_ground_links_have_a_model_per_direction():
    r = relay(ground={"delay_ms": 10, "uplink": {"delay_ms": 30}})
    nodes = place(r, {1: (0, 0, 0), GROUND: None})
    (at_down, _, _), = r.receive(nodes[1].heartbeat(), addr(1), 1.0)
    (at_up, _, _), = r.receive(nodes[GROUND].heartbeat(), addr(GROUND), 1.0)
    assert (at_down, at_up) == (pytest.approx(1.010), pytest.approx(1.030))


def loss_share(distance_m, spec, n=2000, seed=3):
    r = MeshRelay(spec, GEO, seed)
    nodes = place(r, {1: (0, 0, 0), 2: (0, 0, -distance_m)})  # vertical: exact distances
    for k in range(n):
        r.receive(nodes[1].heartbeat(), addr(1), 1.0 + k * 0.1)
    st = r.pair_stats()[(1, 2)]
    return st.lost / st.sent


def test_distance_loss_rises_with_distance():
    spec = MeshSpec(comm_range_m=10.0, distance_loss={"from_m": 4.0, "at_range": 0.6})
    p = spec.distance_loss_p(np.linspace(0, 10, 101))
    assert np.all(np.diff(p) >= 0) and p[0] == 0 and p[40] == 0 and p[-1] == pytest.approx(0.6)
    assert spec.distance_loss_p(np.array([7.0]))[0] == pytest.approx(0.3)
    shares = [loss_share(d, spec) for d in (2.0, 4.0, 6.0, 8.0, 10.0)]
    assert shares[:2] == [0.0, 0.0]
    assert shares == sorted(shares)
    assert shares[2] == pytest.approx(0.2, abs=0.04) and shares[-1] == pytest.approx(0.6, abs=0.04)
    r = MeshRelay(spec, GEO, 1)
    nodes = place(r, {1: (0, 0, 0), 2: (0, 0, -10.5)})
    assert r.receive(nodes[1].heartbeat(), addr(1), 1.0) == [] and r.pair_stats()[(1, 2)].sent == 0


def traffic(seed):
    spec = MeshSpec(comm_range_m=8.0, links={"default": {"loss": 0.3, "jitter_ms": 50, "duplicate": 0.1}},
                    distance_loss={"from_m": 2.0, "at_range": 0.5}, ground={"loss": 0.2, "delay_ms": 5})
    r = MeshRelay(spec, GEO, seed)
    rng = np.random.default_rng(0)
    nodes = {s: Node(s) for s in (1, 2, 3, 4, GROUND)}
    out = []
    for k in range(300):
        s = (1, 2, 3, 4, GROUND)[k % 5]
        data = nodes[s].position(*rng.uniform(-5, 5, 3)) if s != GROUND else nodes[s].heartbeat()
        out.append(r.receive(data, addr(s), 0.1 * k))
    return out, r.as_dict()


def test_same_seed_same_output():
    a, stats_a = traffic(7)
    b, stats_b = traffic(7)
    assert a == b and stats_a == stats_b
    c, _ = traffic(8)
    assert a != c
    assert sum(len(o) for o in a) > 100


def test_malformed_datagrams_are_counted_and_dropped():
    r = relay()
    nodes = place(r, {1: (0, 0, 0), 2: (1, 0, 0)})
    good = nodes[1].heartbeat()
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    for junk in (b"", b"\x00" * 40, b"\xfd", good[:-3], bad_crc, bytes(range(256)) * 4):
        assert r.receive(junk, addr(1), 1.0) == []
    assert r.receive(b"hello", ("10.0.0.9", 1234), 1.0) == []  # an unknown source too
    assert r.malformed == 7 and sum(r.drops.values()) >= 7
    # A datagram with a valid frame among garbage is carried, bytes unchanged.
    mixed = b"junk" + nodes[1].heartbeat()
    (_, dst, data), = r.receive(mixed, addr(1), 1.0)
    assert dst == addr(2) and data == mixed
    # sysid 0 cannot be a node
    assert r.receive(Node(0).heartbeat(), addr(3), 1.0) == [] and r.malformed == 8


def test_address_learned_from_source_and_moved():
    r = relay()
    nodes = place(r, {1: (0, 0, 0), 2: (1, 0, 0)})
    r.receive(nodes[2].heartbeat(), ("127.0.0.1", 40000), 1.0)  # 2 restarted on another port
    (_, dst, _), = r.receive(nodes[1].heartbeat(), addr(1), 1.0)
    assert dst == ("127.0.0.1", 40000) and r.nodes()[2] == ("127.0.0.1", 40000)


def test_spec_round_trips_and_is_json_safe():
    config = {"comm_range_m": 12, "rate_hz": 5, "distance_loss": {"from_m": 3, "at_range": 0.25},
              "links": {"default": {"delay_ms": 10, "jitter_ms": 5}, "pair": {"1-2": {"loss": 0.5},
                                                                              "2-1": {"chain": [{"model": "delay", "delay_ms": 1}]}}},
              "ground": {"loss": 0.1, "downlink": {"delay_ms": 40}}}
    spec = MeshSpec.from_config(config, 3.0, {1, 2, 3})
    assert spec.comm_range_m == 12.0 and spec.rate_hz == 5.0 and spec.ground_sysids == frozenset({255})
    assert spec.vehicle_link_config(2, 1) == {"chain": [{"model": "delay", "delay_ms": 1}]}  # a chain replaces
    text = json.dumps(spec.as_dict())
    assert MeshSpec.from_config(json.loads(text), 3.0, {1, 2, 3}) == spec
    assert MeshSpec.from_config(None, 4.5, {1}).comm_range_m == 4.5  # every key optional
    assert MeshSpec.from_config({}, 4.5, {1}, ground_sysids=[200]).ground_sysids == frozenset({200})
    config["links"]["default"]["delay_ms"] = 999  # the spec keeps its own copy
    assert spec.links["default"]["delay_ms"] == 10


@pytest.mark.parametrize("config, message", [
    ({"range": 3}, "mesh.range: unknown key"),
    ({"comm_range_m": 0}, "mesh.comm_range_m: must be a positive number"),
    ({"comm_range_m": "far"}, "mesh.comm_range_m: must be a positive number"),
    ({"rate_hz": -1}, "mesh.rate_hz: must be a positive number"),
    ({"links": {"default": {"loss": 2}}}, "mesh.links.default.loss: must be a number in [0, 1]"),
    ({"links": {"defaults": {}}}, "mesh.links.defaults: unknown key"),
    ({"links": {"pair": {"1-9": {"loss": 0.1}}}}, "mesh.links.pair.1-9: no vehicle with sysid 9"),
    ({"links": {"pair": {"1to2": {}}}}, "mesh.links.pair.1to2: a pair key must be \"A-B\""),
    ({"links": {"pair": {"2-2": {}}}}, "mesh.links.pair.2-2: a pair needs two different sysids"),
    ({"links": {"pair": {"1-2": {"delay": 5}}}}, "mesh.links.pair.1-2.delay: unknown key"),
    ({"links": {"pair": {"1-2": 5}}}, "mesh.links.pair.1-2: must be a table"),
    ({"distance_loss": {"from_m": 1}}, "mesh.distance_loss: needs at_range"),
    ({"distance_loss": {"from_m": 3, "at_range": 0.5}}, "mesh.distance_loss.from_m: must be below comm_range_m"),
    ({"distance_loss": {"at_range": 1.5}}, "mesh.distance_loss.at_range: must be a probability"),
    ({"distance_loss": {"at_range": 0.5, "slope": 1}}, "mesh.distance_loss.slope: unknown key"),
    ({"ground": {"uplink": {"loss": -1}}}, "mesh.ground.uplink.loss: must be a number in [0, 1]"),
    ({"ground": "mast"}, "mesh.ground: must be a table"),
    ({"ground_sysids": [2]}, "mesh.ground_sysids: 2 is also a vehicle's sysid"),
    ({"ground_sysids": [256]}, "mesh.ground_sysids: must be a list of sysids 1..255"),
    ("on", "mesh: must be a table"),
])
def test_config_errors_name_the_field(config, message):
    with pytest.raises(ValueError) as info:
        MeshSpec.from_config(config, 3.0, {1, 2, 3})
    assert str(info.value).startswith(message), str(info.value)
    assert isinstance(info.value, ValueError)


def test_config_error_path_follows_where():
    with pytest.raises(MeshConfigError, match=r"^scenario\.mesh\.links\.pair\.1-9: no vehicle with sysid 9"):
        MeshSpec.from_config({"links": {"pair": {"1-9": {}}}}, 3.0, {1, 2}, where="scenario.mesh")
    with pytest.raises(ValueError, match=r"^mesh\.comm_range_m"):
        MeshSpec(comm_range_m=-1.0)


class Recorder:
    def __init__(self):
        self.records = []

    def write(self, t_unix_s, src, dst, datagram, dropped=False):
        self.records.append((src, dst, dropped))


def test_virtual_attachment_delivers_on_the_virtual_clock_with_the_pairs_delay():
    sched = VirtualScheduler()
    pcap = Recorder()
    net = VirtualNetwork(sched, seed=1, pcap=pcap,
                         model_factory=relay_paths_ideal(lambda s, d: build_model({"loss": 1.0}), RELAY))  # the relay's stay ideal
    spec = MeshSpec(comm_range_m=5.0, links={"default": {"delay_ms": 10}, "pair": {"1-2": {"delay_ms": 75}}})
    attach_virtual(net, MeshRelay(spec, GEO, 1), RELAY)
    got = {s: [] for s in (1, 2)}
    send = {s: net.attach_raw(addr(s), lambda data, src, s=s: got[s].append((sched.time(), src, data)))
            for s in (1, 2)}
    nodes = {s: Node(s) for s in (1, 2)}
    sched.call_at(1.0, lambda: send[1](nodes[1].position(0, 0, 0), RELAY))
    sched.call_at(1.0, lambda: send[2](nodes[2].position(2, 0, 0), RELAY))  # 2 hears 1 from now on
    hb = nodes[1].heartbeat()
    sched.call_at(2.0, lambda: send[1](hb, RELAY))
    hb2 = nodes[2].heartbeat()
    sched.call_at(2.0, lambda: send[2](hb2, RELAY))
    sched.run_until(3.0)
    assert got[2] == [(pytest.approx(2.075), RELAY, hb)]  # the pair's 75 ms, from the relay's address
    # 1 hears 2's position (placed after 1) at 1.010 and its heartbeat at 2.010
    assert [(round(t, 6), src) for t, src, _ in got[1]] == [(1.01, RELAY), (2.01, RELAY)]
    hops = {(src, dst) for src, dst, dropped in pcap.records if not dropped}
    assert {(addr(1), RELAY), (RELAY, addr(2)), (addr(2), RELAY), (RELAY, addr(1))} <= hops
    assert not any(dropped for *_, dropped in pcap.records)
    with pytest.raises(ValueError, match="already in use"):
        net.attach_raw(RELAY, lambda data, src: None)


def test_virtual_attachment_with_endpoints():
    """Real endpoints as the nodes: a ground station's HEARTBEATs reach an unplaced companion."""
    sched = VirtualScheduler()
    net = VirtualNetwork(sched, seed=1)
    attach_virtual(net, MeshRelay(MeshSpec(comm_range_m=5.0), GEO, 1), RELAY)
    companion = Endpoint(EndpointConfig(1, 191, remotes=(RELAY,), mav_type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER))
    ground = Endpoint(EndpointConfig(GROUND, 190, remotes=(RELAY,)))
    heard = []
    net.attach(companion, addr(1), lambda msgs, src: heard.extend((m.get_srcSystem(), src) for m in msgs))
    net.attach(ground, addr(GROUND))
    sched.run_until(3.5)
    assert heard and set(heard) == {(GROUND, RELAY)}
    assert ground.peers[(1, 191)].address == RELAY  # the ground station hears the companion via the relay
