"""A remote system's clock and its link's latencies, from TIMESYNC exchanges and timestamped messages.

A TIMESYNC exchange (PX4 `mavlink_timesync.cpp`, ArduPilot `GCS_Common.cpp`): we send tc1 = 0,
ts1 = our clock; the vehicle answers tc1 = its clock since boot (ns), ts1 echoed. With

    t1  our clock when the request left,  t2  its clock when it answered,  t3  our clock on the answer

and the true offset θ (its clock - ours), uplink latency u and downlink latency δ:

    t2 - t1 = u + θ        t3 - t2 = δ - θ        t3 - t1 = u + δ (the round trip)

Three observations of four unknowns less one: u + δ is known, θ + u is known, but θ and the
split of the round trip into u and δ are not. The usual assumption (NTP's, PX4's) is a symmetric
link, θ̂ = t2 - (t1 + t3) / 2, which is off by (u - δ) / 2 on an asymmetric one; the estimated
uplink and downlink are then both (u + δ) / 2. What that cannot spoil: the time from a sample's
stamp on the vehicle to the moment a command sent now acts there, age + u = now - stamp + (θ + u),
is observed directly (`horizon_s`), whatever the asymmetry.

The filter, robust to jitter and loss: the offset comes from the exchange with the shortest round
trip among the recent ones (least queueing, so least asymmetric by chance; NTP's clock filter;
the newest of equals, against drift), and θ + u is their median (the latency a command typically
meets, not the luckiest one). The window is short enough that a crystal's drift (tens of ppm) moves
the offset by well under a millisecond within it. An answer whose offset disagrees with the estimate
by more than its round trip allows is not believed (a stray or forged frame), unless
JUMP_CONFIRMATIONS answers in a row agree on the new offset: then the remote clock really jumped (a
reboot) and the estimate restarts from them; `reset` restarts it at once (the owner saw the reboot
in the telemetry stamps). Everything takes times as arguments: no clock is read here.
"""
from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass

WINDOW_S = 20.0  # exchanges older than this are forgotten (drift: 50 ppm x 20 s = 1 ms)
MAX_EXCHANGES = 32
MAX_RTT_S = 10.0  # an "answer" this late (or from the future) is not one: a stray or replayed frame
DOWNLINK_SMOOTHING = 0.05  # weight of each new sample in the running mean of the downlink latency
JUMP_TOLERANCE_S = 0.05  # beyond its round trip, how far an answer's offset may stray from the estimate
JUMP_CONFIRMATIONS = 3  # answers in a row that agree on a new offset: the remote clock jumped


@dataclass(frozen=True, slots=True)
class Exchange:
    sent_s: float  # t1, our clock
    remote_s: float  # t2, its clock
    received_s: float  # t3, our clock

    @property
    def rtt_s(self) -> float:
        return self.received_s - self.sent_s

    @property
    def forward_s(self) -> float:
        """t2 - t1 = uplink latency + offset."""
        return self.remote_s - self.sent_s


class ClockEstimator:
    """One remote clock as seen from ours. `offset_s` is None until the first exchange."""

    def __init__(self, window_s: float = WINDOW_S, max_exchanges: int = MAX_EXCHANGES) -> None:
        self.window_s = window_s
        self._exchanges: deque[Exchange] = deque(maxlen=max_exchanges)
        self._jumped: list[Exchange] = []  # consecutive answers that disagree with the estimate
        self.rejected = 0  # answers not believed: negative or absurd round trip, or an offset out of line
        self.not_ours = 0  # answers to requests we did not send (the owner counts them here)
        self.resets = 0
        self.offset_s: float | None = None
        self.rtt_min_s = math.nan
        self.rtt_last_s = math.nan
        self._forward_median_s = math.nan
        self._down_raw_mean_s: float | None = None  # running mean of (received - remote stamp) = δ - θ

    @property
    def exchanges(self) -> int:
        return len(self._exchanges)

    def reset(self) -> None:
        """Forget everything measured: the remote clock restarted."""
        self._exchanges.clear()
        self._jumped.clear()
        self.offset_s = None
        self.rtt_min_s = self.rtt_last_s = self._forward_median_s = math.nan
        self._down_raw_mean_s = None
        self.resets += 1

    def add_exchange(self, sent_s: float, remote_s: float, received_s: float) -> bool:
        """One answered request. False (and counted) if it is not believed (see the module docstring)."""
        rtt = received_s - sent_s
        if not (0.0 <= rtt <= MAX_RTT_S) or not math.isfinite(remote_s):
            self.rejected += 1
            return False
        exchange = Exchange(sent_s, remote_s, received_s)
        if self.offset_s is not None and abs(_offset(exchange) - self.offset_s) > rtt + JUMP_TOLERANCE_S:
            jumped = self._jumped
            if jumped and abs(_offset(exchange) - _offset(jumped[-1])) > rtt + jumped[-1].rtt_s + JUMP_TOLERANCE_S:
                jumped.clear()  # not even consistent with the last stray one
            jumped.append(exchange)
            if len(jumped) < JUMP_CONFIRMATIONS:
                self.rejected += 1
                return False
            confirmed = list(jumped)
            self.reset()
            self._exchanges.extend(confirmed[:-1])
        self._jumped.clear()
        exchanges = self._exchanges
        exchanges.append(exchange)
        while exchanges and exchanges[0].received_s < received_s - self.window_s:
            exchanges.popleft()
        best = min(reversed(exchanges), key=_rtt)  # the newest of equally short round trips
        self.offset_s = _offset(best)
        self.rtt_min_s = best.rtt_s
        self.rtt_last_s = rtt
        self._forward_median_s = statistics.median(e.forward_s for e in exchanges)
        return True

    def add_stamp(self, remote_s: float, received_s: float) -> None:
        """A message stamped `remote_s` by the remote clock arrived at `received_s` (ours)."""
        raw = received_s - remote_s
        mean = self._down_raw_mean_s
        self._down_raw_mean_s = raw if mean is None else mean + DOWNLINK_SMOOTHING * (raw - mean)

    def to_local(self, remote_s: float) -> float:
        """A remote clock reading on our clock (NaN before the first exchange)."""
        return remote_s - self.offset_s if self.offset_s is not None else math.nan

    @property
    def uplink_s(self) -> float:
        """Typical latency of what we send, under the symmetric assumption (NaN if unknown)."""
        return self._forward_median_s - self.offset_s if self.offset_s is not None else math.nan

    @property
    def downlink_s(self) -> float:
        """Mean latency of what it sends (from `add_stamp`), under the same assumption."""
        if self.offset_s is None or self._down_raw_mean_s is None:
            return math.nan
        return self._down_raw_mean_s + self.offset_s

    def horizon_s(self, remote_stamp_s: float, now_s: float) -> float:
        """From a sample stamped `remote_stamp_s` on the remote clock to the moment a command sent at
        `now_s` typically takes effect there: age + uplink, free of the link's asymmetry."""
        return now_s - remote_stamp_s + self._forward_median_s

    def as_dict(self) -> dict:
        """Rounded milliseconds for reports; None where unknown."""
        def ms(value) -> float | None:
            return round(value * 1e3, 3) if value is not None and math.isfinite(value) else None
        return {"offset_ms": ms(self.offset_s), "rtt_min_ms": ms(self.rtt_min_s), "rtt_last_ms": ms(self.rtt_last_s),
                "uplink_ms": ms(self.uplink_s), "downlink_ms": ms(self.downlink_s), "exchanges": self.exchanges,
                "rejected": self.rejected, "not_ours": self.not_ours, "resets": self.resets}


def _rtt(e: Exchange) -> float:
    return e.rtt_s


def _offset(e: Exchange) -> float:
    """θ under the symmetric assumption."""
    return e.remote_s - 0.5 * (e.sent_s + e.received_s)
