"""The relay's cached broadcast reach (protocol/mesh.py): worked out once per change of the nodes or
their positions, it must say what working it out per datagram says; and the virtual driver delivers
zero-delay datagrams at once, as an ideal network path does."""
import numpy as np

from protocol.clock import VirtualScheduler
from protocol.mesh import MeshRelay, MeshSpec, attach_virtual
from protocol.netsim import VirtualNetwork

from .test_mesh import GEO, RELAY, addr, hearers, place, relay


def test_out_of_range_counts_every_datagram_of_a_cached_reach():
    r = relay(comm_range_m=5.0)
    nodes = place(r, {1: (0, 0, 0), 2: (3, 0, 0), 3: (0, 9, 0)})
    assert (1, 3) not in r.pair_stats()  # 1 reported its position before 3 was a node
    base = 0
    for k in range(5):
        assert hearers(r.receive(nodes[1].heartbeat(), addr(1), 1.0 + k)) == [2]
    assert r.pair_stats()[(1, 3)].out_of_range == base + 5
    # 3 moves into range: the next datagram from 1 reaches it, the count stops rising
    assert hearers(r.receive(nodes[3].position(0, 4, 0), addr(3), 7.0)) == [1, 2]
    assert hearers(r.receive(nodes[1].heartbeat(), addr(1), 7.1)) == [2, 3]
    assert r.pair_stats()[(1, 3)].out_of_range == base + 5
    assert r.as_dict()["pairs"]["1->3"]["out_of_range"] == base + 5


def test_cached_reach_matches_a_fresh_relay_on_a_random_walk():
    """The same datagrams to a relay that caches and to relays that cannot have (a new one per
    datagram, given the positions so far): the same hearers and distance-loss draws, every time."""
    rng = np.random.default_rng(7)
    spec = {"comm_range_m": 5.0, "distance_loss": {"from_m": 2.0, "at_range": 0.5}}
    r = relay(**spec)
    positions = {s: tuple(rng.uniform(-6, 6, 2)) + (0.0,) for s in range(1, 7)}
    nodes = place(r, positions)
    for step in range(300):
        s = int(rng.integers(1, 7))
        if rng.random() < 0.3:
            positions[s] = tuple(np.clip(np.array(positions[s]) + np.append(rng.normal(0, 1.0, 2), 0.0), -8, 8))
            datagram = nodes[s].position(*positions[s])
        else:
            datagram = nodes[s].heartbeat()
        got = hearers(r.receive(datagram, addr(s), float(step)))
        fresh = MeshRelay(MeshSpec(comm_range_m=5.0), GEO, 1)  # no distance loss: the range rule alone
        place(fresh, positions)
        in_range = hearers(fresh.receive(nodes[s].heartbeat(), addr(s), 0.0))
        assert set(got) <= set(in_range), step  # distance loss only removes hearers
        near = [d for d in in_range
                if np.linalg.norm(np.subtract(positions[d], positions[s])) <= 2.0]  # no loss this close
        assert set(near) <= set(got), step


def test_zero_delay_deliveries_happen_at_once():
    sched = VirtualScheduler()
    net = VirtualNetwork(sched, seed=1)
    attach_virtual(net, MeshRelay(MeshSpec(comm_range_m=5.0), GEO, 1), RELAY)
    got = []
    send = {s: net.attach_raw(addr(s), lambda data, src, s=s: got.append((s, sched.time())))
            for s in (1, 2)}
    from .test_mesh import Node
    nodes = {s: Node(s) for s in (1, 2)}

    def both_then_look():
        send[1](nodes[1].position(0, 0, 0), RELAY)
        send[2](nodes[2].position(2, 0, 0), RELAY)
        assert got == [(1, 1.0)]  # 1 heard 2's position inside this very callback
        send[1](nodes[1].heartbeat(), RELAY)
        assert got == [(1, 1.0), (2, 1.0)]

    sched.call_at(1.0, both_then_look)
    sched.run_until(2.0)
    assert got == [(1, 1.0), (2, 1.0)]
