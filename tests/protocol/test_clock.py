import pytest

from protocol.clock import VirtualScheduler, WallClock


def test_events_run_in_time_order_and_ties_in_scheduling_order():
    s = VirtualScheduler()
    seen = []
    s.call_at(2.0, seen.append, "c")
    s.call_at(1.0, seen.append, "a")
    s.call_at(1.0, seen.append, "b")
    s.call_later(0.5, seen.append, "first")
    s.run_until(10.0)
    assert seen == ["first", "a", "b", "c"]
    assert s.time() == 10.0


def test_time_seen_by_callbacks_is_their_own_time():
    s = VirtualScheduler()
    times = []
    for t in (0.25, 3.0, 1.5):
        s.call_at(t, lambda: times.append(s.time()))
    s.run_until(2.0)
    assert times == [0.25, 1.5]
    s.run_until(5.0)
    assert times == [0.25, 1.5, 3.0]


def test_cancelled_events_do_not_run():
    s = VirtualScheduler()
    seen = []
    h = s.call_at(1.0, seen.append, "x")
    s.call_at(2.0, seen.append, "y")
    h.cancel()
    s.run_until(3.0)
    assert seen == ["y"]
    assert s.next_event_time() is None


def test_time_only_moves_forward():
    s = VirtualScheduler(start_s=5.0)
    with pytest.raises(ValueError, match="in the past"):
        s.run_until(4.0)
    seen = []
    s.call_at(1.0, lambda: seen.append(s.time()))  # scheduled in the past: runs at "now"
    s.run_until(5.0)
    assert seen == [5.0]


def test_events_scheduled_by_events_within_the_window_run():
    s = VirtualScheduler()
    ticks = []

    def tick():
        ticks.append(s.time())
        s.call_later(0.1, tick)

    s.call_at(0.0, tick)
    s.run_until(1.0)
    assert len(ticks) == 11  # 0.0, 0.1, ..., 1.0 (floating sums stay below 1.0 + eps)


def test_wall_clock_is_monotonic():
    c = WallClock()
    a, b = c.time(), c.time()
    assert b >= a
