"""What an endpoint knows about the systems it hears: one record per (sysid, compid)."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Hashable

# A sequence jump of more than this many counts backwards-or-forwards is treated as a late
# (reordered) packet rather than as ~200 lost ones.
_MAX_FORWARD_GAP = 128


@dataclass(slots=True)  # attributes read per message: slots are faster to reach
class PeerStats:
    """Link health of one remote component, estimated from its MAVLink sequence numbers."""

    system_id: int
    component_id: int
    address: Hashable
    first_heard_s: float
    last_heard_s: float
    last_seq: int
    received: int = 1
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    by_type: Counter = field(default_factory=Counter)

    def observe(self, seq: int, now: float) -> None:
        gap = (seq - self.last_seq) & 0xFF
        self.received += 1
        self.last_heard_s = now
        if gap == 1:
            self.last_seq = seq
        elif gap == 0:
            self.duplicates += 1
        elif gap <= _MAX_FORWARD_GAP:
            self.lost += gap - 1
            self.last_seq = seq
        else:
            # Arrived after a later packet: it was counted lost when the gap opened.
            self.reordered += 1
            if self.lost > 0:
                self.lost -= 1

    @property
    def loss_ratio(self) -> float:
        """Estimated share of this peer's packets that never arrived."""
        expected = self.received - self.duplicates + self.lost
        return self.lost / expected if expected > 0 else 0.0


@dataclass
class AddressStats:
    """Per source address: what arrived there, including what could not be attributed to a sysid."""

    datagrams: int = 0
    bytes: int = 0
    drops: Counter = field(default_factory=Counter)

    @property
    def malformed(self) -> int:
        return sum(self.drops.values())


MAX_SOURCES = 1024
"""Source addresses an endpoint keeps a parser and statistics for. A flood from spoofed ports must
not grow memory without bound: past this, the oldest source that is not a live route is forgotten
(its drop counts are kept in the total)."""


def forget_oldest_source(parsers: dict, addresses: dict, keep, forgotten: Counter) -> None:
    """Drop the longest-known source address not in `keep` from `parsers` and `addresses`,
    adding its drop counts to `forgotten`."""
    for address in parsers:
        if address not in keep:
            break
    else:
        return
    del parsers[address]
    stats = addresses.pop(address, None)
    if stats is not None:
        forgotten.update(stats.drops)
        forgotten["forgotten_sources"] += 1
