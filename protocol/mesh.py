"""The inter-vehicle radio mesh as a sans-I/O medium: which node hears which datagram, when, with which faults.

Every mesh node (a vehicle's formation companion, the ground station's mesh radio) sends all its
datagrams to the relay; `MeshRelay.receive(datagram, source, now)` says who hears each one and when,
and the driver sends it on from the relay's address (real time: tools/mesh_relay.py; virtual time:
`attach_virtual`). Datagrams are forwarded byte for byte, never re-encoded.

Who hears a datagram:

* a node is learned from what it sends: its source address and the MAVLink sysid in the header of
  the datagram's first valid frame. Nodes whose sysid is in `MeshSpec.ground_sysids` are ground nodes
  (the ground station's mast: no range limit), the others vehicle nodes;
* a vehicle node is placed by its own GLOBAL_POSITION_INT frames (lat/lon/alt AMSL -> NED metres
  about the scenario's geo origin); one never heard reporting a position is unplaced;
* a vehicle's datagram reaches every other placed vehicle within `comm_range_m` (3D, inclusive) of
  it, and every ground node; an unplaced vehicle reaches and hears ground nodes only;
* a ground node's datagram reaches every other node;
* a datagram whose frames all name a target_system (nonzero) goes only to those systems (still
  under the range and ground rules); one untargeted frame makes the whole datagram a broadcast.

Each directed (src, dst) node pair is a link of its own: a protocol.faults model instance and a
generator `link_rng(seed, f"mesh {src}->{dst}", "mesh")`; the distance loss is drawn from that
generator before the model. Models see run time, `now - run_start_s`, as protocol.runner.LinkPath's.
"""
from __future__ import annotations

import copy
import math
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Hashable, Iterable, Mapping

import numpy as np

from .codec import FrameParser, mavlink
from .faults import build_link, build_model, link_rng
from .geo import GeoOrigin

__all__ = ["MeshSpec", "MeshConfigError", "MeshRelay", "PairStats", "attach_virtual", "relay_paths_ideal",
           "MESH_KEYS", "LINK_NAME"]

Address = Hashable
Output = tuple[float, Address, bytes]  # (deliver_at_s, destination address, datagram)
LINK_NAME = "mesh"  # the direction name of link_rng(seed, "mesh A->B", LINK_NAME)
MESH_KEYS = ("comm_range_m", "rate_hz", "distance_loss", "links", "ground", "ground_sysids")
_LINKS_KEYS = ("default", "pair")
_DISTANCE_LOSS_KEYS = ("from_m", "at_range")
_PAIR_KEY = re.compile(r"(\d+)-(\d+)")
_ID_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_MAX_SYSID = 255


class MeshConfigError(ValueError):
    """A [mesh] table is wrong; the message starts with the field path."""


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _number(value: object, path: str, positive: bool = False) -> float:
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise MeshConfigError(f"{path}: must be a {'positive' if positive else 'non-negative'} number, got {value!r}")
    return float(value)


def _table(value: object, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise MeshConfigError(f"{path}: must be a table (dict), got {value!r}")
    return value


def _known_keys(table: Mapping, valid: Iterable[str], where: str) -> None:
    valid = tuple(valid)
    for key in table:
        if key not in valid:
            raise MeshConfigError(f"{_join(where, str(key))}: unknown key; valid keys: {', '.join(valid)}")


def _whole_model(config: Mapping) -> bool:
    return "chain" in config or "model" in config


def merge_link(default: Mapping, pair: Mapping | None) -> dict:
    """A pair's fault config: the default's keys with the pair's on top. A chain or an explicit model
    cannot be merged key by key, so if either side is one, a non-empty pair table replaces the default."""
    if not pair:
        return copy.deepcopy(dict(default))
    if _whole_model(default) or _whole_model(pair):
        return copy.deepcopy(dict(pair))
    return copy.deepcopy({**default, **pair})


def parse_pair_key(key: object, path: str) -> tuple[int, int]:
    """"1-2" -> (1, 2): the link on which 2 hears 1."""
    match = _PAIR_KEY.fullmatch(key) if isinstance(key, str) else None
    if match is None:
        raise MeshConfigError(f"{path}: a pair key must be \"A-B\" (B hears A, sysids), got {key!r}")
    src, dst = int(match[1]), int(match[2])
    if src == dst:
        raise MeshConfigError(f"{path}: a pair needs two different sysids, got {key!r}")
    return src, dst


@dataclass(frozen=True)
class MeshSpec:
    """The radio medium of a distributed run (a scenario's [mesh] table)."""

    comm_range_m: float
    """Radio range between two vehicles, 3D distance in metres (inclusive): farther apart, nothing is heard."""
    rate_hz: float = 10.0
    """How often each companion broadcasts its GLOBAL_POSITION_INT (Hz). Carried for the companions; the
    relay does not use it."""
    links: dict = field(default_factory=dict)
    """Fault config per directed vehicle pair: {"default": {...}, "pair": {"1-2": {...}}}, each value in
    protocol.faults.build_model shape (shorthand or chain). "1-2" is what 2 hears from 1; its keys
    override the default's (a chain or explicit model on either side replaces instead: merge_link)."""
    distance_loss: dict | None = None
    """{"from_m": a, "at_range": p}: extra independent loss between vehicles, 0 up to distance a,
    rising linearly to p at comm_range_m (from_m defaults to 0). None: no distance loss."""
    ground: dict = field(default_factory=dict)
    """Fault config between a ground node and any node (build_link shape: common keys plus optional
    uplink = ground -> node and downlink = node -> ground tables); each direction of each pair is its own
    instance. No range limit: the ground radio is on a mast."""
    ground_sysids: frozenset[int] = frozenset({255})
    """Sysids of ground nodes (the ground station's mesh radio)."""

    def __post_init__(self) -> None:
        links = _table(self.links, "mesh.links")
        object.__setattr__(self, "links", {"default": copy.deepcopy(dict(links.get("default") or {})),
                                           "pair": copy.deepcopy({str(k): dict(v) if isinstance(v, Mapping) else v
                                                                  for k, v in (links.get("pair") or {}).items()})})
        object.__setattr__(self, "ground", copy.deepcopy(dict(_table(self.ground, "mesh.ground"))))
        if self.distance_loss is not None:
            loss = _table(self.distance_loss, "mesh.distance_loss")
            object.__setattr__(self, "distance_loss", dict(loss))
        object.__setattr__(self, "ground_sysids", frozenset(self.ground_sysids))
        _check(self, "mesh")

    @classmethod
    def from_config(cls, config: Mapping | None, default_range_m: float, sysids: Iterable[int],
                    where: str = "mesh", ground_sysids: Iterable[int] = (255,)) -> "MeshSpec":
        """From the TOML table shape {comm_range_m, rate_hz, distance_loss, links: {default, pair}, ground,
        ground_sysids} (all optional). `sysids`: the vehicles'; pair keys must name them. `ground_sysids`:
        used when the table does not say (the scenario's ground station). Errors name the field path."""
        config = _table({} if config is None else config, where)
        _known_keys(config, MESH_KEYS, where)
        vehicles = set(sysids)
        links = _table(config.get("links", {}), _join(where, "links"))
        _known_keys(links, _LINKS_KEYS, _join(where, "links"))
        pair = _table(links.get("pair", {}), _join(where, "links.pair"))
        for key in pair:
            path = _join(where, f"links.pair.{key}")
            for sysid in parse_pair_key(key, path):
                if sysid not in vehicles:
                    known = ", ".join(map(str, sorted(vehicles))) or "none"
                    raise MeshConfigError(f"{path}: no vehicle with sysid {sysid} (vehicles: {known})")
        ground_ids = config.get("ground_sysids", list(ground_sysids))
        path = _join(where, "ground_sysids")
        if not isinstance(ground_ids, (list, tuple, set, frozenset)) or not all(
                isinstance(s, numbers.Integral) and not isinstance(s, bool) and 1 <= s <= _MAX_SYSID for s in ground_ids):
            raise MeshConfigError(f"{path}: must be a list of sysids 1..255, got {ground_ids!r}")
        both = sorted(set(ground_ids) & vehicles)
        if both:
            raise MeshConfigError(f"{path}: {both[0]} is also a vehicle's sysid")
        spec = dict(comm_range_m=config.get("comm_range_m", default_range_m), rate_hz=config.get("rate_hz", 10.0),
                    links={"default": links.get("default", {}), "pair": pair}, distance_loss=config.get("distance_loss"),
                    ground=config.get("ground", {}), ground_sysids=frozenset(int(s) for s in ground_ids))
        _check_values(spec, where)  # with the caller's path before the constructor checks again as "mesh"
        return cls(**spec)

    def as_dict(self) -> dict:
        """JSON-safe; from_config(as_dict(), ...) gives an equal spec."""
        return {"comm_range_m": self.comm_range_m, "rate_hz": self.rate_hz, "links": copy.deepcopy(self.links),
                "distance_loss": dict(self.distance_loss) if self.distance_loss is not None else None,
                "ground": copy.deepcopy(self.ground), "ground_sysids": sorted(self.ground_sysids)}

    def is_ground(self, sysid: int) -> bool:
        return sysid in self.ground_sysids

    def vehicle_link_config(self, src_sysid: int, dst_sysid: int) -> dict:
        """The fault config of what dst hears from src (two vehicles)."""
        return merge_link(self.links["default"], self.links["pair"].get(f"{src_sysid}-{dst_sysid}"))

    def distance_loss_p(self, distance_m: np.ndarray) -> np.ndarray:
        """The extra loss probability at these distances (within range); zeros without distance loss."""
        distance_m = np.asarray(distance_m, dtype=float)
        if self.distance_loss is None:
            return np.zeros_like(distance_m)
        start = self.distance_loss["from_m"]
        rise = (distance_m - start) / (self.comm_range_m - start)
        return self.distance_loss["at_range"] * np.clip(rise, 0.0, 1.0)


def _check_values(values: Mapping[str, Any], where: str) -> None:
    """Everything about a spec's values that needs no vehicle list; raises MeshConfigError at `where`."""
    comm_range = _number(values["comm_range_m"], _join(where, "comm_range_m"), positive=True)
    _number(values["rate_hz"], _join(where, "rate_hz"), positive=True)
    links = _table(values["links"], _join(where, "links"))
    default = _table(links.get("default") or {}, _join(where, "links.default"))
    build_model(default, _join(where, "links.default"))
    pair = _table(links.get("pair") or {}, _join(where, "links.pair"))
    for key, table in pair.items():
        path = _join(where, f"links.pair.{key}")
        parse_pair_key(key, path)
        build_model(merge_link(default, _table(table, path)), path)
    loss = values["distance_loss"]
    if loss is not None:
        path = _join(where, "distance_loss")
        loss = _table(loss, path)
        _known_keys(loss, _DISTANCE_LOSS_KEYS, path)
        if "at_range" not in loss:
            raise MeshConfigError(f"{path}: needs at_range (the extra loss probability at comm_range_m)")
        start = _number(loss.get("from_m", 0.0), _join(path, "from_m"))
        if start >= comm_range:
            raise MeshConfigError(f"{_join(path, 'from_m')}: must be below comm_range_m ({comm_range:g} m), got {start:g}")
        p = _number(loss["at_range"], _join(path, "at_range"))
        if p > 1.0:
            raise MeshConfigError(f"{_join(path, 'at_range')}: must be a probability in [0, 1], got {p!r}")
    build_link(_table(values["ground"], _join(where, "ground")), _join(where, "ground"))


def _check(spec: MeshSpec, where: str) -> None:
    values = {name: getattr(spec, name) for name in MESH_KEYS}
    _check_values(values, where)
    # Normalised numbers, so that a spec and its as_dict() round trip compare equal.
    object.__setattr__(spec, "comm_range_m", float(spec.comm_range_m))
    object.__setattr__(spec, "rate_hz", float(spec.rate_hz))
    if spec.distance_loss is not None:
        object.__setattr__(spec, "distance_loss", {"from_m": float(spec.distance_loss.get("from_m", 0.0)),
                                                   "at_range": float(spec.distance_loss["at_range"])})
    bad = sorted(s for s in spec.ground_sysids if not (isinstance(s, numbers.Integral) and 1 <= s <= _MAX_SYSID))
    if bad:
        raise MeshConfigError(f"{_join(where, 'ground_sysids')}: must be sysids 1..255, got {bad[0]!r}")


@dataclass
class PairStats:
    """What one directed (src, dst) link did."""

    sent: int = 0
    """Datagrams offered to the link (both in range, or a ground pair)."""
    delivered: int = 0
    """Deliveries (a duplicated datagram counts twice)."""
    lost: int = 0
    """Offered datagrams with no delivery (distance loss or the fault model)."""
    out_of_range: int = 0
    """Datagrams not offered: both placed, farther apart than comm_range_m."""
    duplicated: int = 0
    delay_sum_s: float = 0.0
    """Sum over deliveries of deliver_at - now."""

    @property
    def mean_delay_s(self) -> float:
        return self.delay_sum_s / self.delivered if self.delivered else 0.0

    def as_dict(self) -> dict:
        return {"sent": self.sent, "delivered": self.delivered, "lost": self.lost, "out_of_range": self.out_of_range,
                "duplicated": self.duplicated, "delay_sum_s": self.delay_sum_s,
                "mean_delay_ms": round(self.mean_delay_s * 1e3, 3)}


class _Link:
    __slots__ = ("model", "rng", "stats")

    def __init__(self, model, rng: np.random.Generator | None) -> None:
        self.model = model
        self.rng = rng
        self.stats = PairStats()


class MeshRelay:
    """The medium: `receive(datagram, source, now)` -> [(deliver_at_s, destination_address, datagram)].

    No I/O and no clock: `now` is the caller's (virtual or loop time); models see `now - run_start_s`."""

    def __init__(self, spec: MeshSpec, geo_origin: GeoOrigin, seed: int, run_start_s: float = 0.0) -> None:
        self.spec = spec
        self.geo_origin = geo_origin
        self.seed = seed
        self.run_start_s = run_start_s
        link_rng(seed, "mesh", LINK_NAME)  # a bad seed fails here, not at the first datagram
        self.datagrams = 0
        self.malformed = 0
        """Datagrams without one valid MAVLink frame (or from sysid 0): dropped."""
        self.unplaced = 0
        """Vehicle-to-vehicle deliveries not attempted: the sender or the receiver has no position yet."""
        self.no_destination = 0
        """Targeted datagrams whose target systems are not (yet) mesh nodes."""
        # Whole datagrams: no parser state carries from one datagram to the next, so one parser serves
        # every source (its drop counts are the relay's: garbage, bad CRC, ...).
        self._parser = FrameParser(datagram_framing=True)
        self.drops = self._parser.drops
        self._address_of: dict[int, Address] = {}
        self._sysid_at: dict[Address, int] = {}
        self._pos_ned_m = np.full((_MAX_SYSID + 1, 3), np.nan)  # by sysid; NaN: unplaced
        self._vehicles = np.empty(0, dtype=np.intp)  # vehicle node sysids, in the order learned
        self._grounds: list[int] = []
        self._links: dict[tuple[int, int], _Link] = {}
        # Out-of-range counts in one array: most pairs of a spread-out fleet are only ever out of range.
        self._out_of_range = np.zeros((_MAX_SYSID + 1, _MAX_SYSID + 1), dtype=np.int64)
        self._range_m = spec.comm_range_m
        # Who a vehicle's broadcast reaches depends only on the nodes and their positions: worked out
        # once per change of either (`_version`), not per datagram (a companion sends its position,
        # its target and its status reports back to back; only the position moves anyone).
        self._version = 0
        self._broadcast_reach: dict[int, list] = {}  # src -> [version, heard, loss_p, out_of_range, unplaced, uses]

    # ---------------------------------------------------------------- nodes
    def nodes(self) -> dict[int, Address]:
        """sysid -> address of every node heard."""
        return dict(self._address_of)

    def position_ned_m(self, sysid: int) -> np.ndarray | None:
        """The node's last reported position (NED metres about the geo origin), None if unplaced."""
        if not 0 <= sysid <= _MAX_SYSID or math.isnan(self._pos_ned_m[sysid, 0]):
            return None
        return self._pos_ned_m[sysid].copy()

    def _learn(self, sysid: int, address: Address) -> None:
        if self._address_of.get(sysid) == address:
            return
        old = self._sysid_at.get(address)
        if old is not None and old != sysid and self._address_of.get(old) == address:
            del self._address_of[old]  # the address now belongs to another system
            self._pos_ned_m[old] = np.nan
        self._address_of[sysid] = address
        self._sysid_at[address] = sysid
        self._version += 1
        self._vehicles = np.array([s for s in self._address_of if not self.spec.is_ground(s)], dtype=np.intp)
        self._grounds = [s for s in self._address_of if self.spec.is_ground(s)]

    # ---------------------------------------------------------------- the medium
    def receive(self, datagram: bytes, source: Address, now: float) -> list[Output]:
        """Who hears `datagram` (sent by `source` at `now`) and when. Never raises on bad bytes."""
        self.datagrams += 1
        msgs = self._parser.feed(datagram)
        if not msgs:
            self.malformed += 1
            if not datagram:
                self.drops["empty_datagram"] += 1  # the parser has nothing to say about no bytes
            return []
        src = msgs[0].get_srcSystem()
        if src == 0:
            self.malformed += 1
            self.drops["sysid_0"] += 1
            return []
        self._learn(src, source)
        targets: set[int] = set()
        broadcast = False
        for m in msgs:
            if m.get_msgId() == _ID_GLOBAL_POSITION_INT and m.get_srcSystem() == src:
                self._pos_ned_m[src] = self.geo_origin.to_ned(m.lat / 1e7, m.lon / 1e7, m.alt / 1e3)
                self._version += 1
            target = getattr(m, "target_system", 0)
            if target:
                targets.add(target)
            else:
                broadcast = True
        if broadcast:
            grounds = [g for g in self._grounds if g != src]
            vehicles = None  # every other vehicle node: _reach_of's cached answer
        else:
            targets.discard(src)
            known = [t for t in targets if t in self._address_of]
            if not known:
                self.no_destination += 1
                return []
            grounds = [t for t in known if self.spec.is_ground(t)]
            vehicles = np.array([t for t in known if not self.spec.is_ground(t)], dtype=np.intp)
        out: list[Output] = []
        for dst in grounds:
            self._transmit(src, dst, datagram, now, 0.0, out)
        if self.spec.is_ground(src):
            for dst in (self._vehicles[self._vehicles != src] if vehicles is None else vehicles).tolist():
                self._transmit(src, dst, datagram, now, 0.0, out)
            return out
        if vehicles is None:
            reach = self._broadcast_reach.get(src)
            if reach is None or reach[0] != self._version:
                if reach is not None:
                    self._count_out_of_range(src, reach)
                reach = self._broadcast_reach[src] = [self._version,
                                                      *self._reach_of(src, self._vehicles[self._vehicles != src]), 0]
            reach[5] += 1  # its out-of-range pairs are counted when the reach changes (or is reported)
            heard, loss_p, unplaced = reach[1], reach[2], reach[4]
        elif len(vehicles):
            heard, loss_p, out_of_range, unplaced = self._reach_of(src, vehicles)
            if len(out_of_range):
                self._out_of_range[src, out_of_range] += 1  # each dst once: a plain fancy-index add
        else:
            return out
        self.unplaced += unplaced
        for dst, p in zip(heard, loss_p):
            self._transmit(src, dst, datagram, now, p, out)
        return out

    def _count_out_of_range(self, src: int, reach: list) -> None:
        """Add a cached broadcast reach's uses to the out-of-range counts of its pairs."""
        if reach[5] and len(reach[3]):
            self._out_of_range[src, reach[3]] += reach[5]
        reach[5] = 0

    def _reach_of(self, src: int, vehicles: np.ndarray) -> tuple[list[int], list[float], np.ndarray, int]:
        """Which of the vehicle nodes `vehicles` a datagram from vehicle `src` reaches now: (heard
        sysids, their distance-loss probabilities, the placed ones out of range, how many are
        unplaced, counting all of them when `src` itself is)."""
        pos = self._pos_ned_m
        if math.isnan(pos[src, 0]):
            return [], [], vehicles[:0], len(vehicles)
        distance_m = np.linalg.norm(pos[vehicles] - pos[src], axis=1)  # NaN for an unplaced receiver
        placed = ~np.isnan(distance_m)
        in_range = distance_m <= self._range_m  # NaN compares False
        heard = vehicles[in_range]
        return (heard.tolist(), self.spec.distance_loss_p(distance_m[in_range]).tolist(),
                vehicles[placed & ~in_range], int(len(vehicles) - placed.sum()))

    def _link(self, src: int, dst: int) -> _Link:
        link = self._links.get((src, dst))
        if link is None:
            spec = self.spec
            if spec.is_ground(src) or spec.is_ground(dst):
                config = spec.ground
                model = None
                if config:
                    uplink, downlink = build_link(config, "mesh.ground")
                    model = uplink if spec.is_ground(src) else downlink
            else:
                config = spec.vehicle_link_config(src, dst)
                model = build_model(config, f"mesh.links.pair.{src}-{dst}") if config else None
            needs_rng = model is not None or (spec.distance_loss is not None and not spec.is_ground(src)
                                              and not spec.is_ground(dst))
            rng = link_rng(self.seed, f"mesh {src}->{dst}", LINK_NAME) if needs_rng else None
            link = self._links[(src, dst)] = _Link(model, rng)
        return link

    def _transmit(self, src: int, dst: int, datagram: bytes, now: float, loss_p: float, out: list[Output]) -> None:
        link = self._link(src, dst)
        stats = link.stats
        stats.sent += 1
        address = self._address_of[dst]
        if loss_p > 0.0 and link.rng.random() < loss_p:
            stats.lost += 1
            return
        if link.model is None:
            stats.delivered += 1
            out.append((now, address, datagram))
            return
        start = self.run_start_s
        deliveries = link.model.transmit(datagram, now - start, link.rng)
        if not deliveries:
            stats.lost += 1
            return
        stats.duplicated += len(deliveries) - 1
        for deliver_at_run, data in deliveries:
            deliver_at = deliver_at_run + start
            stats.delivered += 1
            stats.delay_sum_s += deliver_at - now
            out.append((deliver_at, address, data))

    # ---------------------------------------------------------------- reports
    def pair_stats(self) -> dict[tuple[int, int], PairStats]:
        """(src_sysid, dst_sysid) -> the statistics of that directed link now, for every pair that saw
        traffic (offered, or out of range), in sysid order."""
        for src, reach in self._broadcast_reach.items():
            self._count_out_of_range(src, reach)
        out_of_range = self._out_of_range
        stats = {}
        for (src, dst), link in self._links.items():
            link.stats.out_of_range = int(out_of_range[src, dst])
            stats[(src, dst)] = link.stats
        for src, dst in zip(*np.nonzero(out_of_range)):
            pair = (int(src), int(dst))
            if pair not in stats:
                stats[pair] = PairStats(out_of_range=int(out_of_range[pair]))
        return dict(sorted(stats.items()))

    def as_dict(self) -> dict:
        """JSON-safe report: counters, nodes (address, ground or not, position) and every pair's statistics."""
        nodes = {}
        for sysid, address in self._address_of.items():
            pos = self.position_ned_m(sysid)
            nodes[str(sysid)] = {"address": _fmt(address), "ground": self.spec.is_ground(sysid),
                                 "position_ned_m": None if pos is None else [round(float(v), 3) for v in pos]}
        return {"seed": self.seed, "datagrams": self.datagrams, "malformed": self.malformed,
                "unplaced": self.unplaced, "no_destination": self.no_destination, "drops": dict(self.drops),
                "nodes": nodes,
                "pairs": {f"{src}->{dst}": stats.as_dict() for (src, dst), stats in self.pair_stats().items()},
                "spec": self.spec.as_dict()}


def _fmt(address: Address) -> str:
    if isinstance(address, tuple) and len(address) == 2:
        return f"{address[0]}:{address[1]}"
    return str(address)


# ---------------------------------------------------------------- the virtual-clock driver

def attach_virtual(network, relay: MeshRelay, address: Address) -> MeshRelay:
    """Run `relay` at `address` of a protocol.netsim.VirtualNetwork, on its virtual clock: each output is
    scheduled with `scheduler.call_at(deliver_at, ...)` and sent from the relay's address, so a pcap shows
    node -> relay and relay -> node datagrams as a real-time run's does.

    The mesh's faults are the relay's: the network's own paths to and from `address` must be ideal (its
    model_factory returns None for them; `relay_paths_ideal` wraps a factory so)."""
    scheduler = network.scheduler

    def deliver(datagram: bytes, source: Address) -> None:
        now = scheduler.time()
        for deliver_at, destination, data in relay.receive(datagram, source, now):
            if deliver_at <= now:  # at once, as a LinkPath delivers on an ideal link
                send(data, destination)
            else:
                scheduler.call_at(deliver_at, send, data, destination)

    send = network.attach_raw(address, deliver)
    return relay


def relay_paths_ideal(model_factory: Callable[[Address, Address], Any] | None,
                      address: Address) -> Callable[[Address, Address], Any]:
    """`model_factory` with every path to or from the relay at `address` ideal (None)."""
    def factory(src: Address, dst: Address) -> Any:
        if src == address or dst == address or model_factory is None:
            return None
        return model_factory(src, dst)
    return factory
