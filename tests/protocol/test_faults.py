"""Tests for protocol.faults: exact behaviour where it is deterministic, statistics where not.

Statistical checks use fixed seeds and tolerances derived from the sampling distribution
(5 sigma for counts and means, the 1% Kolmogorov-Smirnov critical value for distributions).
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.faults import (
    Bandwidth, BernoulliLoss, Chain, Duplicate, FaultConfigError, FixedDelay, GilbertElliott,
    Ideal, Jitter, LinkModel, Outage, SHORTHAND_ORDER, build_link, build_model, format_shorthand,
    link_rng, parse_shorthand,
)

ROOT = Path(__file__).resolve().parents[2]
PAYLOAD = b"\xfd" + bytes(range(71))  # 72 bytes + 28 overhead = 100 wire bytes = 800 bits


def rng(seed: int = 1) -> np.random.Generator:
    return np.random.default_rng(seed)


def loss_flags(model: LinkModel, n: int, generator: np.random.Generator) -> np.ndarray:
    """True where datagram i (sent at t = i ms) was lost."""
    return np.array([not model.transmit(b"x", i * 1e-3, generator) for i in range(n)])


def run_lengths(flags: np.ndarray, value: bool) -> np.ndarray:
    """Lengths of maximal runs of `value`, leaving out runs cut by the start or end of the record."""
    inside = np.concatenate(([False], flags == value, [False])).astype(np.int8)
    edges = np.diff(inside)
    lengths = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    if flags[0] == value:
        lengths = lengths[1:]
    if flags[-1] == value:
        lengths = lengths[:-1]
    return lengths


def ks_statistic(samples: np.ndarray, cdf) -> float:
    x = np.sort(samples)
    n = len(x)
    f = cdf(x)
    return float(max(np.max(np.arange(1, n + 1) / n - f), np.max(f - np.arange(n) / n)))


def five_sigma_binomial(n: int, p: float) -> float:
    return 5 * math.sqrt(n * p * (1 - p))


# --- exact models ------------------------------------------------------------------------------

def test_ideal_delivers_immediately_and_unchanged():
    model = Ideal()
    assert model.transmit(PAYLOAD, 12.5, rng()) == [(12.5, PAYLOAD)]
    assert model.counters() == {"packets_in": 1, "packets_out": 1, "lost": 0, "duplicated": 0}
    assert isinstance(model, LinkModel)


def test_fixed_delay_adds_exactly_the_delay():
    model = FixedDelay(0.25)
    assert [model.transmit(PAYLOAD, t, rng()) for t in (0.0, 1.5, 100.0)] == [
        [(0.25, PAYLOAD)], [(1.75, PAYLOAD)], [(100.25, PAYLOAD)]]
    assert FixedDelay(0).transmit(b"a", 3.0, rng()) == [(3.0, b"a")]


@pytest.mark.parametrize("make, message", [
    (lambda: BernoulliLoss(1.5), "p: must be a number in [0, 1], got 1.5"),
    (lambda: BernoulliLoss(True), "p: must be a number in [0, 1], got True"),
    (lambda: FixedDelay(-0.1), "delay_s: must be a non-negative number, got -0.1"),
    (lambda: FixedDelay(float("nan")), "delay_s: must be a non-negative number, got nan"),
    (lambda: Jitter(0.01, distribution="cauchy"), "distribution: must be one of"),
    (lambda: Jitter(0.01, reorder=1), "reorder: must be true or false, got 1"),
    (lambda: GilbertElliott(1.2, 0.1), "p_good_to_bad: must be a number in [0, 1], got 1.2"),
    (lambda: GilbertElliott(0.1, 0.1, loss_bad=-1), "loss_bad: must be a number in [0, 1]"),
    (lambda: Duplicate(0.1, gap_s=-1), "gap_s: must be a non-negative number"),
    (lambda: Bandwidth(0), "rate_bps: must be a positive number, got 0"),
    (lambda: Bandwidth(1000, queue_limit_bytes=0), "queue_limit_bytes: must be an integer >= 1, got 0"),
    (lambda: Bandwidth(1000, overhead_bytes=2.5), "overhead_bytes: must be an integer >= 0, got 2.5"),
    (lambda: Outage([(2.0, 1.0)]), "windows[0]: must be a [start_s, end_s] pair"),
    (lambda: Outage([(0.0, 1.0), (3.0, 3.0)]), "windows[1]:"),
    (lambda: Chain([FixedDelay(1), object()]), "models[1]:"),
    (lambda: link_rng(-1, "a", "uplink"), "run_seed: must be a non-negative integer"),
])
def test_constructors_reject_bad_parameters_naming_them(make, message):
    with pytest.raises(ValueError) as info:
        make()
    assert str(info.value).startswith(message)


# --- Bernoulli loss ----------------------------------------------------------------------------

def test_bernoulli_loss_rate_and_independence():
    n, p = 200_000, 0.1
    model = BernoulliLoss(p)
    lost = loss_flags(model, n, rng(11))
    assert abs(lost.sum() - n * p) <= five_sigma_binomial(n, p)
    assert model.lost == lost.sum() and model.packets_out == n - lost.sum() and model.packets_in == n
    x = lost.astype(float)
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert abs(lag1) < 5 / math.sqrt(n)


def test_bernoulli_extremes_are_deterministic():
    assert not loss_flags(BernoulliLoss(0.0), 1000, rng(2)).any()
    assert loss_flags(BernoulliLoss(1.0), 1000, rng(2)).all()


def test_lag1_correlation_check_detects_bursty_loss():
    # Control for the independence test above: a bursty process must fail it.
    lost = loss_flags(GilbertElliott(0.05, 0.3), 50_000, rng(3)).astype(float)
    assert np.corrcoef(lost[:-1], lost[1:])[0, 1] > 0.5


# --- jitter ------------------------------------------------------------------------------------

JITTER_S = 0.02
JITTER_CDFS = {
    "uniform": lambda x: np.clip(x / JITTER_S, 0.0, 1.0),
    "normal": lambda x: np.array([math.erf(v / (JITTER_S * math.sqrt(2))) for v in x]),
    "exponential": lambda x: 1.0 - np.exp(-x / JITTER_S),
}


def jitter_deliveries(distribution: str, n: int, seed: int, reorder: bool = True, spacing_s: float = 1e-3):
    """(sent_s, delivered_s) arrays for n datagrams sent every spacing_s."""
    model = Jitter(JITTER_S, distribution=distribution, reorder=reorder)
    generator = rng(seed)
    sent = np.arange(n) * spacing_s
    return sent, np.array([model.transmit(b"j", t, generator)[0][0] for t in sent])


def jitter_samples(distribution: str, n: int, seed: int, reorder: bool = True, spacing_s: float = 1e-3):
    sent, delivered = jitter_deliveries(distribution, n, seed, reorder, spacing_s)
    return delivered - sent


@pytest.mark.parametrize("distribution", sorted(JITTER_CDFS))
def test_jitter_matches_its_distribution_ks(distribution):
    n = 20_000
    extra = jitter_samples(distribution, n, seed=5)
    assert extra.min() >= 0.0
    assert ks_statistic(extra, JITTER_CDFS[distribution]) < 1.63 / math.sqrt(n)


@pytest.mark.parametrize("wrong", ["normal", "exponential"])
def test_ks_check_rejects_the_wrong_distribution(wrong):
    extra = jitter_samples("uniform", 20_000, seed=5)
    assert ks_statistic(extra, JITTER_CDFS[wrong]) > 5 * 1.63 / math.sqrt(20_000)


def test_jitter_fifo_keeps_order_and_reorder_lets_packets_overtake():
    n = 5000  # 1 ms spacing, 20 ms jitter: plenty of would-be overtakes
    for distribution in JITTER_CDFS:
        sent, fifo = jitter_deliveries(distribution, n, seed=8, reorder=False)
        assert np.all(np.diff(fifo) >= 0.0) and np.all(fifo >= sent)
        _, free = jitter_deliveries(distribution, n, seed=8, reorder=True)
        assert np.sum(np.diff(free) < 0) > n // 10


def test_jitter_fifo_leaves_sparse_traffic_untouched():
    # Packets 1 s apart never catch up, so FIFO must not alter the drawn delays.
    sparse_fifo = jitter_samples("exponential", 2000, seed=9, reorder=False, spacing_s=1.0)
    sparse_free = jitter_samples("exponential", 2000, seed=9, reorder=True, spacing_s=1.0)
    np.testing.assert_allclose(sparse_fifo, sparse_free, rtol=0, atol=1e-9)


# --- Gilbert-Elliott ---------------------------------------------------------------------------

def test_gilbert_elliott_draws_loss_before_stepping():
    # Documented convention: loss uses the state the datagram finds, then the chain steps.
    starts_bad_leaves_at_once = GilbertElliott(p_good_to_bad=0.0, p_bad_to_good=1.0, start_bad=True)
    assert loss_flags(starts_bad_leaves_at_once, 5, rng()).tolist() == [True, False, False, False, False]
    starts_good_goes_bad = GilbertElliott(p_good_to_bad=1.0, p_bad_to_good=0.0)
    assert loss_flags(starts_good_goes_bad, 5, rng()).tolist() == [False, True, True, True, True]


def test_gilbert_elliott_theory_values():
    model = GilbertElliott(0.05, 0.3)
    assert model.stationary_loss() == pytest.approx(0.05 / 0.35)
    assert model.mean_burst_length() == pytest.approx(1 / 0.3)
    assert model.mean_gap_length() == pytest.approx(1 / 0.05)
    lossy = GilbertElliott(0.05, 0.3, loss_good=0.1, loss_bad=0.5)
    assert lossy.stationary_loss() == pytest.approx(0.05 / 0.35 * 0.5 + 0.3 / 0.35 * 0.1)


@pytest.mark.parametrize("loss_good, loss_bad", [(0.0, 1.0), (0.02, 0.7)])
def test_gilbert_elliott_long_run_loss_matches_stationary(loss_good, loss_bad):
    n, p_gb, p_bg = 200_000, 0.05, 0.3
    model = GilbertElliott(p_gb, p_bg, loss_good=loss_good, loss_bad=loss_bad)
    lost = loss_flags(model, n, rng(21))
    q = model.stationary_loss()
    # Correlated samples: inflate the binomial variance by the chain's (1 + lambda) / (1 - lambda).
    lam = 1 - p_gb - p_bg
    sigma = math.sqrt(q * (1 - q) * (1 + lam) / (1 - lam) / n)
    assert abs(lost.mean() - q) < 5 * sigma


def test_gilbert_elliott_bursts_and_gaps_are_geometric():
    p_gb, p_bg = 0.05, 0.3
    lost = loss_flags(GilbertElliott(p_gb, p_bg), 200_000, rng(22))
    for lengths, p_end in ((run_lengths(lost, True), p_bg), (run_lengths(lost, False), p_gb)):
        n = len(lengths)
        assert n > 5000
        mean, sd = 1 / p_end, math.sqrt(1 - p_end) / p_end
        assert abs(lengths.mean() - mean) < 5 * sd / math.sqrt(n)
        for k in range(1, 6):  # P(L = k) = p (1 - p)^(k - 1)
            p_k = p_end * (1 - p_end) ** (k - 1)
            assert abs(np.sum(lengths == k) - n * p_k) < five_sigma_binomial(n, p_k), k


def test_gilbert_elliott_mean_burst_length_general_case():
    model = GilbertElliott(0.05, 0.3, loss_good=0.02, loss_bad=0.7)
    assert model.mean_burst_length() != pytest.approx(1 / 0.3, rel=0.05)  # the general formula matters
    lost = loss_flags(model, 200_000, rng(23))
    for lengths, theory in ((run_lengths(lost, True), model.mean_burst_length()),
                            (run_lengths(lost, False), model.mean_gap_length())):
        assert abs(lengths.mean() - theory) < 5 * lengths.std() / math.sqrt(len(lengths))


# --- duplicate ---------------------------------------------------------------------------------

def test_duplicate_rate_and_gap():
    n, p, gap_s = 100_000, 0.2, 0.003
    model = Duplicate(p, gap_s=gap_s)
    generator = rng(31)
    copies = 0
    for i in range(n):
        now = i * 0.01
        out = model.transmit(PAYLOAD, now, generator)
        assert out[0] == (now, PAYLOAD)
        if len(out) == 2:
            copies += 1
            assert out[1] == (now + gap_s, PAYLOAD)
        else:
            assert len(out) == 1
    assert abs(copies - n * p) < five_sigma_binomial(n, p)
    assert model.duplicated == copies and model.packets_out == n + copies and model.lost == 0


def test_duplicate_extremes():
    assert Duplicate(1.0).transmit(b"d", 2.0, rng()) == [(2.0, b"d"), (2.0, b"d")]
    assert Duplicate(0.0, gap_s=1.0).transmit(b"d", 2.0, rng()) == [(2.0, b"d")]


# --- bandwidth ---------------------------------------------------------------------------------

RATE_BPS = 6400.0  # 800 bits per PAYLOAD -> 0.125 s, exact in binary
TX_S = 0.125


def test_bandwidth_burst_is_spaced_by_serialisation_time_exactly():
    model = Bandwidth(RATE_BPS, queue_limit_bytes=10_000)
    times = [model.transmit(PAYLOAD, 0.0, rng())[0][0] for _ in range(20)]
    assert times == [TX_S * (k + 1) for k in range(20)]
    assert model.tx_time_s(len(PAYLOAD)) == TX_S


def test_bandwidth_throughput_equals_rate_under_overload():
    model = Bandwidth(RATE_BPS, queue_limit_bytes=10**7)
    generator = rng(41)
    sizes = generator.integers(1, 300, 2000)
    wire_bits = 0
    last = 0.0
    for i, size in enumerate(sizes):  # offered every 10 ms, far above the rate
        last = model.transmit(bytes(int(size)), i * 0.01, generator)[0][0]
        wire_bits += (int(size) + 28) * 8
    assert model.dropped_queue_full == 0
    assert wire_bits / last == pytest.approx(RATE_BPS, rel=1e-12)  # link busy from t = 0 to last


def test_bandwidth_tail_drop_exact_counts():
    model = Bandwidth(RATE_BPS, queue_limit_bytes=1000)  # room for exactly 10 wire-100-byte datagrams
    burst = [model.transmit(PAYLOAD, 0.0, rng()) for _ in range(25)]
    assert sum(1 for out in burst if out) == 10
    assert model.dropped_queue_full == 15 and model.lost == 15
    # At t = 3 * TX_S three datagrams are fully out (finish == now counts as out): room for 3 more.
    later = [model.transmit(PAYLOAD, 3 * TX_S, rng()) for _ in range(5)]
    assert [bool(out) for out in later] == [True, True, True, False, False]
    assert later[0][0][0] == 11 * TX_S
    assert model.dropped_queue_full == 17
    assert model.counters()["dropped_queue_full"] == 17


@pytest.mark.parametrize("limit_bytes, overhead_bytes, accepted", [
    (1099, 28, 10),  # the queue counts wire bytes: an 11th 100-byte datagram does not fit
    (1100, 28, 11),  # ... unless it fits exactly
    (1099, 0, 15),   # without overhead 72-byte datagrams: floor(1099 / 72)
])
def test_bandwidth_queue_counts_wire_bytes(limit_bytes, overhead_bytes, accepted):
    model = Bandwidth(RATE_BPS, queue_limit_bytes=limit_bytes, overhead_bytes=overhead_bytes)
    assert sum(1 for _ in range(30) if model.transmit(PAYLOAD, 0.0, rng())) == accepted
    assert model.queued_bytes == accepted * (72 + overhead_bytes)


def test_bandwidth_no_drops_below_rate():
    generator = rng(42)
    model = Bandwidth(RATE_BPS, queue_limit_bytes=100)  # a single datagram's worth
    for i in range(500):  # exactly at the rate: each one finishes as the next arrives
        assert model.transmit(PAYLOAD, i * TX_S, generator) == [(i * TX_S + TX_S, PAYLOAD)]
    model = Bandwidth(RATE_BPS, queue_limit_bytes=100)
    for i, size in enumerate(generator.integers(0, 73, 500)):
        now = i * 0.2
        out = model.transmit(bytes(int(size)), now, generator)
        assert out == [(now + (int(size) + 28) * 8 / RATE_BPS, bytes(int(size)))]
    assert model.dropped_queue_full == 0


# --- outage ------------------------------------------------------------------------------------

def test_outage_loses_exactly_the_datagrams_in_windows():
    model = Outage([(5.0, 5.5), (1.0, 2.0)])  # unsorted on purpose
    assert model.windows == [(1.0, 2.0), (5.0, 5.5)]
    sent = np.round(np.arange(0, 700) * 0.01, 10)
    lost = {float(t) for t in sent if not model.transmit(b"o", float(t), rng())}
    expected = {float(t) for t in sent if 1.0 <= t < 2.0 or 5.0 <= t < 5.5}
    assert lost == expected and len(expected) == 150


def test_outage_boundaries_start_inclusive_end_exclusive():
    model = Outage([[10, 12]])
    delivered = {t: bool(model.transmit(b"o", t, rng())) for t in (9.999, 10.0, 11.0, 11.999, 12.0)}
    assert delivered == {9.999: True, 10.0: False, 11.0: False, 11.999: False, 12.0: True}


# --- chain -------------------------------------------------------------------------------------

def test_empty_chain_is_ideal():
    assert Chain([]).transmit(b"c", 4.0, rng()) == [(4.0, b"c")]


def test_chain_delay_and_loss_compose():
    n, p = 50_000, 0.3
    model = Chain([FixedDelay(0.1), BernoulliLoss(p)])
    generator = rng(51)
    delivered = 0
    for i in range(n):
        out = model.transmit(b"c", float(i), generator)
        assert out in ([], [(i + 0.1, b"c")])
        delivered += len(out)
    assert abs((n - delivered) - n * p) < five_sigma_binomial(n, p)
    assert model.lost == n - delivered and model.packets_in == n


def test_chain_duplicate_then_delay_gives_two_delayed_copies():
    model = Chain([Duplicate(1.0, gap_s=0.01), FixedDelay(0.1)])
    assert model.transmit(b"c", 1.0, rng()) == [(1.1, b"c"), (1.0 + 0.01 + 0.1, b"c")]
    assert model.duplicated == 1 and model.packets_out == 2


def test_chain_order_matters():
    before = Chain([Duplicate(1.0), Bandwidth(RATE_BPS)])  # both copies are serialised
    assert [t for t, _ in before.transmit(PAYLOAD, 0.0, rng())] == [TX_S, 2 * TX_S]
    after = Chain([Bandwidth(RATE_BPS), Duplicate(1.0)])  # the copy appears after the link
    assert [t for t, _ in after.transmit(PAYLOAD, 0.0, rng())] == [TX_S, TX_S]
    # An outage is judged when the datagram reaches that stage.
    assert Chain([Outage([(0.1, 0.2)]), FixedDelay(0.1)]).transmit(b"c", 0.05, rng()) == [(0.05 + 0.1, b"c")]
    assert Chain([FixedDelay(0.1), Outage([(0.1, 0.2)])]).transmit(b"c", 0.05, rng()) == []


# --- seeding and determinism -------------------------------------------------------------------

FULL_SHORTHAND = {
    "delay_ms": 40, "jitter_ms": 15, "jitter_distribution": "normal", "reorder": True,
    "loss": 0.05, "burst": {"p_good_to_bad": 0.02, "p_bad_to_good": 0.4}, "duplicate": 0.05,
    "duplicate_gap_ms": 2, "bandwidth_bps": 200_000, "queue_bytes": 4000, "outages": [[0.5, 0.7]],
}


def run_link(seed: int, link: str, direction: str, n: int = 2000) -> list:
    model = build_model(FULL_SHORTHAND)
    generator = link_rng(seed, link, direction)
    return [model.transmit(bytes([i % 256]) * 40, i * 0.002, generator) for i in range(n)]


def test_same_seed_same_deliveries():
    assert run_link(7, "uav1", "uplink") == run_link(7, "uav1", "uplink")


def test_different_links_directions_and_seeds_differ():
    reference = run_link(7, "uav1", "uplink")
    assert run_link(7, "uav2", "uplink") != reference
    assert run_link(7, "uav1", "downlink") != reference
    assert run_link(8, "uav1", "uplink") != reference


def test_link_rng_is_the_documented_seed_sequence():
    expected = np.random.default_rng(np.random.SeedSequence(
        entropy=99, spawn_key=(zlib.crc32(b"uav-3"), zlib.crc32(b"downlink"))))
    assert link_rng(99, "uav-3", "downlink").random(5).tolist() == expected.random(5).tolist()


def test_link_rng_does_not_depend_on_pythonhashseed():
    code = ("from protocol.faults import link_rng; "
            "print(hash('uav-3'), link_rng(2024, 'uav-3', 'downlink').integers(0, 2**32, 4).tolist())")
    outputs = []
    for hash_seed in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                                capture_output=True, text=True, check=True, timeout=60)
        string_hash, draws = result.stdout.split(" ", 1)
        outputs.append((string_hash, draws.strip()))
    assert outputs[0][0] != outputs[1][0]  # the control: str hashes do differ between the runs
    in_process = str(link_rng(2024, "uav-3", "downlink").integers(0, 2**32, 4).tolist())
    assert outputs[0][1] == outputs[1][1] == in_process


# --- configuration -----------------------------------------------------------------------------

def test_none_and_empty_are_ideal():
    assert isinstance(build_model(None), Ideal) and isinstance(build_model({}), Ideal)
    up, down = build_link(None, "links.a")
    assert isinstance(up, Ideal) and isinstance(down, Ideal) and up is not down


def test_shorthand_builds_the_documented_chain_order():
    reversed_keys = dict(reversed(list(FULL_SHORTHAND.items())))
    for config in (FULL_SHORTHAND, reversed_keys):
        chain = build_model(config)
        assert [type(m).__name__ for m in chain.models] == [
            "Outage", "GilbertElliott", "BernoulliLoss", "Duplicate", "Bandwidth", "FixedDelay", "Jitter"]
    assert SHORTHAND_ORDER == ("outage", "burst", "loss", "duplicate", "bandwidth", "delay", "jitter")
    outage, burst, loss, duplicate, bandwidth, delay, jitter = build_model(FULL_SHORTHAND).models
    assert outage.windows == [(0.5, 0.7)]
    assert (burst.p_good_to_bad, burst.p_bad_to_good, burst.loss_good, burst.loss_bad) == (0.02, 0.4, 0.0, 1.0)
    assert loss.p == 0.05 and (duplicate.p, duplicate.gap_s) == (0.05, 0.002)
    assert (bandwidth.rate_bps, bandwidth.queue_limit_bytes) == (200_000, 4000)
    assert delay.delay_s == 0.04
    assert (jitter.jitter_s, jitter.distribution, jitter.reorder) == (0.015, "normal", True)


def test_shorthand_only_builds_the_given_stages_and_judges_outages_at_send_time():
    model = build_model({"delay_ms": 100, "outages": [[0.05, 0.1]]})
    assert [type(m) for m in model.models] == [Outage, FixedDelay]
    assert model.transmit(b"s", 0.0, rng()) == [(0.1, b"s")]  # arrives inside the window: kept
    assert model.transmit(b"s", 0.06, rng()) == []


def test_explicit_chain_in_listed_order():
    model = build_model({"chain": [
        {"model": "delay", "delay_ms": 100},
        {"model": "loss", "p": 0.0},
        {"model": "jitter", "jitter_ms": 0, "distribution": "exponential"},
        {"model": "burst", "p_good_to_bad": 0.1, "p_bad_to_good": 0.5, "loss_bad": 0.9, "start_bad": True},
        {"model": "duplicate", "p": 1.0, "gap_ms": 5},
        {"model": "bandwidth", "rate_bps": 1000, "queue_bytes": 500, "overhead_bytes": 0},
        {"model": "outage", "windows": [[1, 2]]},
        {"model": "ideal"},
    ]})
    assert [type(m).__name__ for m in model.models] == [
        "FixedDelay", "BernoulliLoss", "Jitter", "GilbertElliott", "Duplicate", "Bandwidth", "Outage", "Ideal"]
    assert model.models[0].delay_s == 0.1 and model.models[4].gap_s == 0.005
    assert model.models[3].start_bad and model.models[5].overhead_bytes == 0
    single = build_model({"model": "delay", "delay_ms": 20})
    assert isinstance(single, FixedDelay) and single.delay_s == 0.02


def test_build_link_overrides_per_direction_with_separate_instances():
    config = {"loss": 0.1, "jitter_ms": 10, "downlink": {"loss": 0.3}, "uplink": {"delay_ms": 50}}
    up, down = build_link(config, "links.default")
    assert [type(m) for m in up.models] == [BernoulliLoss, FixedDelay, Jitter]
    assert [type(m) for m in down.models] == [BernoulliLoss, Jitter]
    assert up.models[0].p == 0.1 and down.models[0].p == 0.3
    assert up.models[-1] is not down.models[-1]
    assert config == {"loss": 0.1, "jitter_ms": 10, "downlink": {"loss": 0.3}, "uplink": {"delay_ms": 50}}


def test_build_link_direction_state_is_independent():
    up, down = build_link({"burst": {"p_good_to_bad": 1.0, "p_bad_to_good": 0.0}}, "links.a")
    assert [bool(up.transmit(b"u", 0.0, rng())) for _ in range(3)] == [True, False, False]
    assert bool(down.transmit(b"d", 0.0, rng()))  # downlink's chain is still in the good state
    up, down = build_link({"jitter_ms": 10}, "links.a")
    up.transmit(b"u", 100.0, rng())  # uplink's FIFO horizon is now ~100 s ...
    assert down.transmit(b"d", 0.0, rng())[0][0] <= 0.01  # ... and must not hold back the downlink


def test_build_link_error_paths_point_to_where_the_key_was_written():
    with pytest.raises(FaultConfigError, match=r"^links\.a\.loss: must be a number in \[0, 1\], got 2$"):
        build_link({"loss": 2}, "links.a")
    with pytest.raises(FaultConfigError, match=r"^links\.a\.downlink\.loss: must be a number"):
        build_link({"loss": 0.1, "downlink": {"loss": "high"}}, "links.a")
    with pytest.raises(FaultConfigError, match=r"^links\.a\.uplink: must be a table"):
        build_link({"uplink": 5}, "links.a")


PLUGIN_SOURCE = textwrap.dedent('''
    class Stretch:
        """Doubles the age of every datagram; counts calls."""
        def __init__(self, factor=2.0, origin_s=0.0):
            self.factor, self.origin_s, self.calls = factor, origin_s, 0
        def transmit(self, datagram, now, rng):
            self.calls += 1
            return [(self.origin_s + (now - self.origin_s) * self.factor, datagram)]

    class NoTransmit:
        pass

    def factory():
        return Stretch()
''')


@pytest.fixture
def plugin_module(tmp_path, monkeypatch):
    name = "faults_test_plugin"
    (tmp_path / f"{name}.py").write_text(PLUGIN_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, name, raising=False)
    yield name
    sys.modules.pop(name, None)


def test_plugin_model_from_module_path(plugin_module):
    model = build_model({"chain": [{"model": "delay", "delay_ms": 500},
                                   {"model": f"{plugin_module}:Stretch", "factor": 3.0}]})
    stretch = model.models[1]
    assert type(stretch).__name__ == "Stretch" and stretch.factor == 3.0
    assert model.transmit(b"p", 1.0, rng()) == [(4.5, b"p")] and stretch.calls == 1


@pytest.mark.parametrize("entry, message", [
    ({"model": "no_such_module_xyz:Model"}, r"^links\.a\.chain\[0\]\.model: cannot import module 'no_such_module_xyz'"),
    ({"model": "{plugin}:Missing"}, r"^links\.a\.chain\[0\]\.model: module '{plugin}' has no attribute 'Missing'"),
    ({"model": "{plugin}:NoTransmit"}, r"^links\.a\.chain\[0\]\.model: '{plugin}:NoTransmit' has no transmit\(\)"),
    ({"model": "{plugin}:factory"}, r"has no transmit\(\)"),
    ({"model": ":Stretch"}, r"^links\.a\.chain\[0\]\.model: plug-in must be 'package\.module:ClassName'"),
    ({"model": "{plugin}:Stretch", "speed": 3}, r"^links\.a\.chain\[0\]: {plugin}:Stretch\(\*\*\{{'speed': 3\}}\) failed"),
])
def test_bad_plugins_raise_config_errors(plugin_module, entry, message):
    entry = {key: value.format(plugin=plugin_module) if isinstance(value, str) else value
             for key, value in entry.items()}
    with pytest.raises(FaultConfigError, match=message.format(plugin=plugin_module)):
        build_model({"chain": [entry]}, where="links.a")


@pytest.mark.parametrize("config, message", [
    ({"loss": "a lot"}, "links.default.uplink.loss: must be a number in [0, 1], got 'a lot'"),
    ({"loss": True}, "links.default.uplink.loss: must be a number in [0, 1], got True"),
    ({"loss": 1.5}, "links.default.uplink.loss: must be a number in [0, 1], got 1.5"),
    ({"lossy": 0.1}, "links.default.uplink.lossy: unknown key; valid keys: chain, model, outages, burst, loss,"),
    ({"delay_ms": -5}, "links.default.uplink.delay_ms: must be a non-negative number, got -5"),
    ({"delay_ms": "100ms"}, "links.default.uplink.delay_ms: must be a non-negative number, got '100ms'"),
    ({"jitter_ms": False}, "links.default.uplink.jitter_ms: must be a non-negative number, got False"),
    ({"jitter_ms": 5, "jitter_distribution": "cauchy"}, "links.default.uplink.jitter_distribution: must be one of"),
    ({"jitter_ms": 5, "reorder": "yes"}, "links.default.uplink.reorder: must be true or false, got 'yes'"),
    ({"reorder": True}, "links.default.uplink.reorder: needs jitter_ms as well"),
    ({"duplicate_gap_ms": 3}, "links.default.uplink.duplicate_gap_ms: needs duplicate as well"),
    ({"queue_bytes": 3000}, "links.default.uplink.queue_bytes: needs bandwidth_bps as well"),
    ({"bandwidth_bps": 0}, "links.default.uplink.bandwidth_bps: must be a positive number, got 0"),
    ({"bandwidth_bps": 1e6, "queue_bytes": 10.5}, "links.default.uplink.queue_bytes: must be an integer >= 1, got 10.5"),
    ({"burst": 0.3}, "links.default.uplink.burst: must be a table (dict), got 0.3"),
    ({"burst": {"p_good_to_bad": 0.1}}, "links.default.uplink.burst: model 'burst' needs p_bad_to_good"),
    ({"burst": {"p_good_to_bad": 0.1, "p_bad_to_good": 0.5, "loss_ugly": 1}},
     "links.default.uplink.burst.loss_ugly: unknown key for model 'burst'; valid keys: p_good_to_bad,"),
    ({"burst": {"p_good_to_bad": 0.1, "p_bad_to_good": -0.5}},
     "links.default.uplink.burst.p_bad_to_good: must be a number in [0, 1], got -0.5"),
    ({"outages": "10-12"}, "links.default.uplink.outages: must be a list of [start_s, end_s] pairs"),
    ({"outages": [[0, 1], [12, 10]]}, "links.default.uplink.outages[1]: must be a [start_s, end_s] pair"),
    ({"outages": [[0, 1, 2]]}, "links.default.uplink.outages[0]: must be a [start_s, end_s] pair"),
    ({"chain": "delay"}, "links.default.uplink.chain: must be a list of model tables"),
    ({"chain": [5]}, "links.default.uplink.chain[0]: must be a table (dict), got 5"),
    ({"chain": [{"p": 0.1}]}, "links.default.uplink.chain[0]: missing 'model'"),
    ({"chain": [{"model": 3}]}, "links.default.uplink.chain[0].model: must be a string, got 3"),
    ({"chain": [{"model": "warp"}]}, "links.default.uplink.chain[0].model: unknown model 'warp'; valid: ideal, delay,"),
    ({"chain": [{"model": "delay"}]}, "links.default.uplink.chain[0]: model 'delay' needs delay_ms"),
    ({"chain": [{"model": "delay", "delay_ms": 1}, {"model": "loss", "p": 2}]},
     "links.default.uplink.chain[1].p: must be a number in [0, 1], got 2"),
    ({"chain": [{"model": "loss", "p": 0.1, "delay_ms": 3}]},
     "links.default.uplink.chain[0].delay_ms: unknown key for model 'loss'; valid keys: p"),
    ({"chain": [], "loss": 0.1}, "links.default.uplink.loss: cannot be combined with 'chain'"),
    ({"model": "loss", "p": "x"}, "links.default.uplink.p: must be a number in [0, 1], got 'x'"),
    ("loss=0.1", "links.default.uplink: must be a table (dict), got 'loss=0.1'"),
])
def test_config_mistakes_name_the_field_path(config, message):
    with pytest.raises(FaultConfigError) as info:
        build_model(config, where="links.default.uplink")
    assert str(info.value).startswith(message), str(info.value)
    assert isinstance(info.value, ValueError) and info.value.path.startswith("links.default.uplink")


def test_config_errors_without_prefix_use_the_bare_key():
    with pytest.raises(FaultConfigError, match=r"^loss: must be a number"):
        build_model({"loss": 7})


shorthand_numbers = st.one_of(st.integers(0, 10**6), st.floats(0, 1e6, allow_nan=False, allow_infinity=False))
shorthand_probabilities = st.floats(0, 1)
shorthand_configs = st.fixed_dictionaries({}, optional={
    "delay_ms": shorthand_numbers,
    "jitter_ms": shorthand_numbers,
    "jitter_distribution": st.sampled_from(["uniform", "normal", "exponential"]),
    "reorder": st.booleans(),
    "loss": shorthand_probabilities,
    "burst": st.lists(shorthand_probabilities, min_size=2, max_size=4).map(
        lambda ps: dict(zip(["p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"], ps))),
    "duplicate": shorthand_probabilities,
    "duplicate_gap_ms": shorthand_numbers,
    "bandwidth_bps": st.integers(1, 10**9),
    "queue_bytes": st.integers(1, 10**6),
    "outages": st.lists(st.tuples(shorthand_numbers, shorthand_numbers).map(sorted).map(list), max_size=3),
})


@settings(max_examples=150, deadline=None)
@given(shorthand_configs)
def test_format_then_parse_round_trips(config):
    text = format_shorthand(config)
    parsed = parse_shorthand(text)
    assert parsed == config
    assert format_shorthand(parsed) == text  # types survive too (1 stays 1, 1.0 stays 1.0)


def test_parse_shorthand_example():
    text = "delay_ms=100,loss=0.2,reorder=true,outages=10-12;30-31.5"
    parsed = parse_shorthand(text)
    assert parsed == {"delay_ms": 100, "loss": 0.2, "reorder": True, "outages": [[10, 12], [30, 31.5]]}
    assert type(parsed["delay_ms"]) is int and type(parsed["loss"]) is float
    assert format_shorthand(parsed) == text
    assert parse_shorthand(" jitter_ms = 5 , jitter_distribution = normal , reorder = FALSE ") == {
        "jitter_ms": 5, "jitter_distribution": "normal", "reorder": False}
    assert parse_shorthand("burst=0.01/0.3/0/0.9") == {
        "burst": {"p_good_to_bad": 0.01, "p_bad_to_good": 0.3, "loss_good": 0, "loss_bad": 0.9}}
    assert parse_shorthand("") == {} and parse_shorthand("   ") == {}
    chain = build_model(parse_shorthand("loss=0.2,delay_ms=100"))
    assert [type(m) for m in chain.models] == [BernoulliLoss, FixedDelay]


@pytest.mark.parametrize("text, message", [
    ("delay_ms", "--uplink: expected key=value, got 'delay_ms'"),
    ("=5", "--uplink: expected key=value, got '=5'"),
    ("loss=", "--uplink: expected key=value, got 'loss='"),
    ("loss=0.1,", "--uplink: expected key=value, got ''"),
    ("lose=0.1", "--uplink.lose: unknown key; valid keys: outages, burst,"),
    ("loss=0.1,loss=0.2", "--uplink.loss: given twice"),
    ("outages=10", "--uplink.outages: expected start_s-end_s pairs separated by ';', got '10'"),
    ("outages=10-12;", "--uplink.outages: expected start_s-end_s pairs separated by ';', got ''"),
    ("outages=a-b", "--uplink.outages: expected start_s-end_s pairs"),
    ("burst=0.1", "--uplink.burst: expected P_GB/P_BG[/LOSS_GOOD[/LOSS_BAD]] numbers, got '0.1'"),
    ("burst=0.1/x", "--uplink.burst: expected P_GB/P_BG"),
])
def test_parse_shorthand_errors(text, message):
    with pytest.raises(FaultConfigError) as info:
        parse_shorthand(text, where="--uplink")
    assert str(info.value).startswith(message), str(info.value)


def test_parsed_values_are_range_checked_by_build_model():
    with pytest.raises(FaultConfigError, match=r"^--uplink\.loss: must be a number in \[0, 1\], got 'high'"):
        build_model(parse_shorthand("loss=high"), where="--uplink")


# --- properties over random configurations -----------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(config=shorthand_configs.filter(
    lambda c: ("jitter_ms" in c or not ({"reorder", "jitter_distribution"} & set(c)))
    and ("duplicate" in c or "duplicate_gap_ms" not in c)
    and ("bandwidth_bps" in c or "queue_bytes" not in c)
    and all(a < b for a, b in c.get("outages", []))),
    seed=st.integers(0, 2**32 - 1))
def test_any_shorthand_model_never_delivers_early_or_alters_data(config, seed):
    model = build_model(config)
    generator = np.random.default_rng(seed)
    total = 0
    for i in range(200):
        datagram, now = bytes([i % 256]) * (i % 50), i * 0.001
        out = model.transmit(datagram, now, generator)
        assert len(out) <= 2 and all(at >= now and d == datagram for at, d in out)
        total += len(out)
    assert model.packets_in == 200 and model.packets_out == total
