"""The UDP receive benchmark (tools/bench/udp.py) over real loopback sockets: every datagram sent is
counted."""
from __future__ import annotations

import pytest

from tests.helpers import free_consecutive_ports
from tools.bench import udp as bench_udp


@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["raw", "shared", "per-vehicle"])
def test_udp_receive_bench_counts_every_datagram_it_was_sent(mode):
    n = 8
    r = bench_udp.measure(n, rate_hz=50.0, seconds=0.4, mode=mode, port_base=free_consecutive_ports(n))
    assert r["sent"] >= n * 10 and r["sent"] % n == 0  # whole bursts, one frame per sender each
    assert r["received"] == r["sent"]  # 8 senders on loopback fit any receive buffer
    assert 0 < r["cpu_us_per_datagram"] < 1e5
