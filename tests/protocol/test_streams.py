"""protocol.streams.StreamTable: the deadline cached by due() is the one a fresh scan finds, and
due() sends what the version that rescanned on every ask sent, over random schedules."""
from __future__ import annotations

import random

import pytest

from protocol.streams import CATCH_UP_SLOTS, StreamTable


def reference_due(table: StreamTable, now: float) -> list[int]:
    """due() as it was: scan every stream, advance the due ones (no cached deadline)."""
    out = []
    for s in table._streams.values():
        if s.next_due_s is not None and s.next_due_s <= now:
            out.append(s.msg_id)
            nxt = s.next_due_s + s.interval_s
            s.next_due_s = nxt if nxt > now - CATCH_UP_SLOTS * s.interval_s else now + s.interval_s
    return out


def fresh_deadline(table: StreamTable) -> float | None:
    due = [s.next_due_s for s in table._streams.values() if s.next_due_s is not None]
    return min(due) if due else None


@pytest.mark.parametrize("seed", range(20))
def test_cached_deadline_and_due_streams_match_a_full_rescan(seed):
    rng = random.Random(seed)
    fast, slow = StreamTable(), StreamTable()
    now = 0.0
    for msg_id in range(rng.randint(0, 6)):
        interval = rng.choice([None, 0.02, 0.1, 1.0, 0.013])
        for t in (fast, slow):
            t.register(msg_id, lambda now: None, interval, now)
    phase = rng.random()
    for t in (fast, slow):
        t.stagger(phase)
    for _ in range(400):
        now += rng.choice([0.0, 0.001, 0.01, 0.01, 0.05, 0.3])  # on time, late, and very late
        if rng.random() < 0.03 and fast._streams:
            msg_id, interval_us = rng.choice(list(fast._streams)), rng.choice([-1, 0, 5000, 250000])
            assert fast.set_interval(msg_id, interval_us, now) == slow.set_interval(msg_id, interval_us, now)
        got = [s.msg_id for s in fast.due(now)]
        assert got == reference_due(slow, now)
        assert fast.next_deadline() == fresh_deadline(fast) == fresh_deadline(slow)


def test_nothing_due_until_the_deadline():
    t = StreamTable()
    t.register(1, lambda now: None, 0.1, 0.0)
    t.register(2, lambda now: None, None, 0.0)
    assert [s.msg_id for s in t.due(0.0)] == [1]
    assert t.next_deadline() == pytest.approx(0.1)
    assert t.due(0.0999) == []
    assert [s.msg_id for s in t.due(0.1)] == [1]
    t.set_interval(2, 20000, 0.1)  # enabling a stream makes it due at once
    assert t.next_deadline() == pytest.approx(0.1)
    assert [s.msg_id for s in t.due(0.1)] == [2]
