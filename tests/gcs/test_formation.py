"""The formation law (gcs.formation): the paper's 4-UAV example by hand, both production paths held to
the plain reference (gcs.formation_reference) bit for bit, hysteresis/fixed/staleness semantics, and
closed-loop checks of the paper's 4-UAV and 6-UAV formations with a test-only double-integrator fleet.
Graph metrics have their own file, tests/gcs/test_graph_metrics.py.
"""
from __future__ import annotations

import math
import struct
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from gcs import formation_kernel
from gcs import formation_reference as reference
from gcs import graph_metrics as gm
from gcs.biases import BiasSchedule
from gcs.formation import Adjacency, FormationCycle, LawParams, Targets, formation_step, generate, neighbor_sets
from gcs.formation_kernel import FUSED_MAX_N
from gcs.references import Circle

# --------------------------------------------------------------------------- the paper's examples

# Section 4: UAV1..UAV4 (indices 0..3), UAV1 the leader, d = 3 m, r(t) = [3 sin 0.1t, 3 cos 0.1t].
P4_INITIAL = np.array([[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0]])
B4 = np.array([[0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [2.0, 0.0]])
L4 = np.array([True, False, False, False])
D4 = 3.0

# The triangle of six: d = 8.5 m, UAV1 the leader; neighbours in formation are 8.49 m apart.
B6 = np.array([[0.0, 6.0], [-6.0, 0.0], [-12.0, -6.0], [0.0, -6.0], [12.0, -6.0], [6.0, 0.0]])
L6 = np.array([True, False, False, False, False, False])
D6 = 8.5

PAPER_CIRCLE = Circle()  # 3 m, 0.1 rad/s

ZERO2 = np.zeros(2)


def _targets(p, biases, leaders, r, params, v=None, r_dot=ZERO2, previous=None, ages=None, valid=None):
    adj = neighbor_sets(p, biases, params, previous, valid)
    v = np.zeros_like(p) if v is None else v
    return adj, generate(p, v, biases, leaders, r, r_dot, adj, params, ages)


class TestPaperFourUav:
    r0 = np.array([0.0, 3.0])  # r(0)

    def test_reference_at_zero(self):
        r, r_dot = PAPER_CIRCLE.at(0.0)
        np.testing.assert_allclose(r, self.r0, atol=1e-15)
        np.testing.assert_allclose(r_dot, [0.3, 0.0], atol=1e-15)

    def test_neighbour_sets(self):
        adj = neighbor_sets(P4_INITIAL, B4, LawParams.paper(D4))
        # Adjacent UAVs are 2.83 m apart (<= 3), opposite ones 4 m (not neighbours).
        assert adj.to_lists() == [[1, 3], [0, 2], [1, 3], [0, 2]]
        assert adj.n_edges == 4

    def test_uav3_inter_distances_and_target(self):
        d32 = B4[2] - B4[1]
        d34 = B4[2] - B4[3]
        np.testing.assert_array_equal(d32, [2.0, -2.0])   # as the paper states
        np.testing.assert_array_equal(d34, [-2.0, -2.0])
        # ((x2 + d32) + (x4 + d34)) / 2 = (((-2,0) + (2,-2)) + ((2,0) + (-2,-2))) / 2 = (0, -2)
        _, tg = _targets(P4_INITIAL, B4, L4, self.r0, LawParams.paper(D4))
        np.testing.assert_allclose(tg.p_target_ne_m[2], [0.0, -2.0], atol=1e-15)
        # Followers start in formation with each other: their targets are where they are.
        np.testing.assert_allclose(tg.p_target_ne_m[1:], P4_INITIAL[1:], atol=1e-15)
        np.testing.assert_array_equal(tg.n_neighbors, [2, 2, 2, 2])
        assert tg.has_target.all()

    def test_uav3_target_with_uav2_displaced(self):
        p = P4_INITIAL.copy()
        p[1] = [-1.5, 0.5]  # 2.92 m from UAV3: still a neighbour
        _, tg = _targets(p, B4, L4, self.r0, LawParams.paper(D4))
        # x2 + d32 = (-1.5, 0.5) + (2, -2) = (0.5, -1.5);  x4 + d34 = (0, -2)  ->  mean (0.25, -1.75)
        np.testing.assert_allclose(tg.p_target_ne_m[2], [0.25, -1.75], atol=1e-15)

    def test_leader_formula_with_r(self):
        # Leader UAV1: neighbours UAV2, UAV4; x2 + d12 = (0, 2), x4 + d14 = (0, 2), r(0) + d10 = (0, 5):
        # ((0,2) + (0,2) + (0,5)) / 3 = (0, 3): the leader is pulled 1 m towards its place.
        _, tg = _targets(P4_INITIAL, B4, L4, self.r0, LawParams.paper(D4))
        np.testing.assert_allclose(tg.p_target_ne_m[0], [0.0, 3.0], atol=1e-15)
        # At t = 5π s, r = (3, 0): ((0,2) + (0,2) + (3,2)) / 3 = (1, 2).
        r, _ = PAPER_CIRCLE.at(5 * math.pi)
        np.testing.assert_allclose(r, [3.0, 0.0], atol=1e-12)
        _, tg = _targets(P4_INITIAL, B4, L4, r, LawParams.paper(D4))
        np.testing.assert_allclose(tg.p_target_ne_m[0], [1.0, 2.0], atol=1e-12)

    def test_leader_feedforward(self):
        v = np.array([[9.0, 9.0], [0.3, 0.0], [5.0, 5.0], [0.0, 0.6]])
        r_dot = np.array([0.3, 0.0])
        _, tg = _targets(P4_INITIAL, B4, L4, self.r0, LawParams.default(D4), v=v, r_dot=r_dot)
        # Leader: (v2 + v4 + r_dot) / 3; its own velocity plays no part.
        np.testing.assert_allclose(tg.v_target_ne_m_s[0], [0.2, 0.2], atol=1e-15)
        # UAV3 (follower): mean of v2, v4.
        np.testing.assert_allclose(tg.v_target_ne_m_s[2], [0.15, 0.3], atol=1e-15)
        # Paper law: position-only setpoints.
        _, tg = _targets(P4_INITIAL, B4, L4, self.r0, LawParams.paper(D4), v=v, r_dot=r_dot)
        assert not tg.v_target_ne_m_s.any()

    def test_cycle_metrics(self):
        cycle = formation_step(P4_INITIAL, np.zeros((4, 2)), B4, L4, self.r0, ZERO2, LawParams.paper(D4))
        m = cycle.metrics
        np.testing.assert_allclose(m.errors_m, 3.0)  # everyone 3 m short of r(0) + d_i0 (r(0) = (0, 3))
        assert m.rms_error_m == pytest.approx(3.0) and m.max_error_m == pytest.approx(3.0)
        assert (m.n_edges, m.n_components, m.n_leaderless_components, m.n_without_target) == (4, 1, 0, 0)
        assert m.algebraic_connectivity == pytest.approx(2.0)  # the cycle C4: eigenvalues 0, 2, 2, 4
        assert m.lambda_max == pytest.approx(4.0)
        assert m.min_separation_m == pytest.approx(2 * math.sqrt(2)) and m.min_separation_pair == (0, 1)
        assert cycle.valid.all() and cycle.params.preset == "paper"

    def test_follower_without_neighbours_holds(self):
        p = P4_INITIAL.copy()
        p[2] = [0.0, -10.0]  # UAV3 far away from everyone
        _, tg = _targets(p, B4, L4, self.r0, LawParams.paper(D4))
        assert tg.has_target.tolist() == [True, True, False, True]
        assert tg.n_neighbors[2] == 0
        np.testing.assert_array_equal(tg.p_target_ne_m[2], p[2])  # fallback: its own position
        np.testing.assert_array_equal(tg.v_target_ne_m_s[2], [0.0, 0.0])

    def test_lone_leader_follows_reference(self):
        p = P4_INITIAL + np.array([[0.0, 50.0], [0, 0], [0, 0], [0, 0]])
        _, tg = _targets(p, B4, L4, self.r0, LawParams.default(D4), r_dot=np.array([0.3, 0.0]))
        assert tg.n_neighbors[0] == 0
        np.testing.assert_allclose(tg.p_target_ne_m[0], self.r0 + B4[0])
        np.testing.assert_allclose(tg.v_target_ne_m_s[0], [0.3, 0.0])

    def test_two_leaders(self):
        leaders = np.array([True, False, True, False])
        _, tg = _targets(P4_INITIAL, B4, leaders, self.r0, LawParams.paper(D4))
        # UAV3 as a leader: ((0,-2) + (0,-2) + r + d30) / 3 = ((0,-4) + (0, 1)) / 3 = (0, -1)
        np.testing.assert_allclose(tg.p_target_ne_m[2], [0.0, -1.0], atol=1e-15)
        np.testing.assert_allclose(tg.p_target_ne_m[0], [0.0, 3.0], atol=1e-15)


# --------------------------------------------------------------------------- parameters


class TestLawParams:
    def test_presets(self):
        paper = LawParams.paper(3.0)
        assert (paper.neighbor_mode, paper.feedforward, paper.extrapolate) == ("sensing", "none", False)
        assert math.isinf(paper.stale_after_s)
        default = LawParams.default(8.5)
        assert (default.neighbor_mode, default.feedforward) == ("hysteresis", "neighbors")
        assert default.hysteresis_margin_m == 1.0 and default.sensing_range_m == 8.5
        assert paper.as_dict()["preset"] == "paper" and default.as_dict()["preset"] == "default"
        assert paper.as_dict()["stale_after_s"] is None
        custom = replace(default, hysteresis_margin_m=0.5)
        assert custom.as_dict() == {"preset": "custom", "sensing_range_m": 8.5, "neighbor_mode": "hysteresis",
                                    "hysteresis_margin_m": 0.5, "feedforward": "neighbors",
                                    "stale_after_s": 1.0, "extrapolate": False, "delay_compensation": "none",
                                    "max_prediction_s": 1.0}
        aware = LawParams.delay_aware(8.5)
        assert aware.preset == "delay_aware" and aware == replace(default, delay_compensation="predict")
        assert LawParams.from_dict({"preset": "delay_aware", "sensing_range_m": 8.5}) == aware

    def test_delay_compensation_is_checked(self):
        with pytest.raises(ValueError, match="delay_compensation must be one of"):
            LawParams(delay_compensation="smith")
        with pytest.raises(ValueError, match="extrapolate and delay_compensation"):
            LawParams(delay_compensation="predict", extrapolate=True)
        with pytest.raises(ValueError, match="max_prediction_s"):
            LawParams(max_prediction_s=-0.1)
        with pytest.raises(ValueError, match="law.preset: must be one of paper, default, delay_aware"):
            LawParams.from_dict({"preset": "smith"})

    def test_from_dict_round_trip(self):
        for params in (LawParams.paper(3.0), LawParams.default(8.5), LawParams(extrapolate=True),
                       LawParams.delay_aware(3.0), LawParams(delay_compensation="predict", max_prediction_s=0.2)):
            assert LawParams.from_dict(params.as_dict()) == params
        assert LawParams.from_dict({"preset": "paper", "sensing_range_m": 8.5}) == LawParams.paper(8.5)

    @pytest.mark.parametrize("kwargs, message", [
        ({"sensing_range_m": 0.0}, "sensing_range_m must be a positive"),
        ({"sensing_range_m": math.nan}, "sensing_range_m must be a positive"),
        ({"neighbor_mode": "radius"}, "neighbor_mode must be one of"),
        ({"hysteresis_margin_m": -1.0}, "hysteresis_margin_m must be a finite distance >= 0"),
        ({"feedforward": "leader"}, "feedforward must be one of"),
        ({"stale_after_s": 0.0}, "stale_after_s must be > 0"),
        ({"extrapolate": 1}, "extrapolate must be a bool"),
        ({"sensing_range_m": "3"}, "sensing_range_m must be a number"),
    ])
    def test_validation(self, kwargs, message):
        with pytest.raises(ValueError, match=message):
            LawParams(**kwargs)

    def test_from_dict_errors(self):
        with pytest.raises(ValueError, match=r"law: unknown key\(s\) \['range_m'\]"):
            LawParams.from_dict({"range_m": 3})
        with pytest.raises(ValueError, match="law: LawParams.neighbor_mode must be one of"):
            LawParams.from_dict({"neighbor_mode": "all"})


# --------------------------------------------------------------------------- random fleets

MODES = ("sensing", "hysteresis", "fixed")


def _fleet(seed: int, n: int, density_m: float = 2.0, lattice: bool = False):
    """A random fleet: biases, positions near them (or on a half-metre lattice, to make exact ties at
    d likely), velocities, leaders, and a previous adjacency from slightly different positions."""
    rng = np.random.default_rng(seed)
    extent = density_m * math.sqrt(n) + 1.0
    if lattice:
        biases = rng.integers(0, int(2 * extent) + 1, (n, 2)) * 0.5
        p = rng.integers(0, int(2 * extent) + 1, (n, 2)) * 0.5
    else:
        biases = rng.uniform(0.0, extent, (n, 2))
        p = biases + rng.normal(0.0, 1.0, (n, 2)) + rng.uniform(-5, 5, 2)
    v = rng.normal(0.0, 1.0, (n, 2))
    leaders = rng.random(n) < 0.2
    return rng, p, v, biases, leaders


@st.composite
def fleets(draw, max_n: int = 40, lattice: bool | None = None, min_n: int = 1):
    seed = draw(st.integers(0, 2**32 - 1))
    n = draw(st.integers(min_n, max_n))
    lattice = draw(st.booleans()) if lattice is None else lattice
    rng, p, v, biases, leaders = _fleet(seed, n, lattice=lattice)
    mode = draw(st.sampled_from(MODES))
    params = LawParams(sensing_range_m=draw(st.sampled_from([1.0, 2.5, 3.0, 4.0])), neighbor_mode=mode,
                       hysteresis_margin_m=draw(st.sampled_from([0.0, 0.5, 1.0])),
                       feedforward=draw(st.sampled_from(["none", "neighbors"])),
                       stale_after_s=draw(st.sampled_from([0.2, 1.0, math.inf])),
                       extrapolate=draw(st.booleans()))
    previous = None
    if draw(st.booleans()):
        previous = neighbor_sets(p + rng.normal(0, 0.5, p.shape), biases, params)
    valid = rng.random(n) < 0.85 if draw(st.booleans()) else None
    ages = rng.exponential(0.3, n) if draw(st.booleans()) else None
    rates = rng.normal(0, 0.2, (n, 2)) if draw(st.booleans()) else None
    r = rng.normal(0, 3, 2)
    r_dot = rng.normal(0, 1, 2)
    return dict(p=p, v=v, biases=biases, leaders=leaders, params=params, previous=previous, valid=valid,
                ages=ages, rates=rates, r=r, r_dot=r_dot)


FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Fleet sizes on both sides of FUSED_MAX_N: up to it formation_step is one compiled call, above it the
# k-d tree search and the compiled eq. 4; each is held to the plain reference.
SIZES = (1, 2, 5, 17, FUSED_MAX_N, FUSED_MAX_N + 1, 150, 400)


def _ref_args(f):
    return dict(previous_lists=None if f["previous"] is None else f["previous"].to_lists(), ages_s=f["ages"],
                valid=f["valid"], bias_rates_ne_m_s=f["rates"])


def _assert_matches_reference(cycle, ref, where=""):
    """formation_step's result is the reference's, to the bit."""
    n = len(ref.has_target)
    assert cycle.adjacency.to_lists() == ref.neighbor_lists, where
    assert cycle.valid.tolist() == ref.usable, where
    assert cycle.targets.has_target.tolist() == ref.has_target, where
    assert cycle.targets.n_neighbors.tolist() == ref.n_neighbors, where
    for name in ("p_target_ne_m", "v_target_ne_m_s"):
        got = getattr(cycle.targets, name)
        want = np.array(getattr(ref, name), dtype=float).reshape(n, 2)
        assert got.dtype == np.float64 and got.shape == (n, 2), where
        assert got.tobytes() == want.tobytes(), f"{where} {name}: {got} != {want}"


def _flight(seed: int, n: int):
    """Six cycles of a seeded random fleet wandering about its places: some vehicles invalid, some
    without a position, data of random age (some stale, some NaN), a few leaders (or none, or all),
    biases changing, and the previous cycle's neighbour sets carried over (hysteresis)."""
    rng, p, v, biases, leaders = _fleet(seed, n, density_m=2.5)
    if seed % 5 == 0:
        leaders[:] = seed % 10 == 0  # no leader at all, or every vehicle a leader
    params = LawParams(sensing_range_m=(2.5, 3.0, 4.0)[seed % 3], neighbor_mode=MODES[(seed // 3) % 3],
                       hysteresis_margin_m=(1.0, 0.5)[seed % 2], feedforward=("neighbors", "none")[(seed // 2) % 2],
                       stale_after_s=(0.5, math.inf)[(seed // 4) % 2], extrapolate=bool((seed // 8) % 2))
    r, r_dot = rng.normal(0, 3, 2), rng.normal(0, 1, 2)
    for _ in range(6):
        p = p + rng.normal(0.0, 0.6, p.shape)
        p[rng.random(n) < 0.05] = np.nan
        ages = rng.exponential(0.25, n)
        ages[rng.random(n) < 0.03] = np.nan
        yield dict(p=p, v=v, biases=biases + rng.normal(0, 0.05, biases.shape), leaders=leaders, params=params,
                   r=r, r_dot=r_dot, valid=rng.random(n) < 0.9, ages=ages, rates=rng.normal(0, 0.2, (n, 2)))


@pytest.mark.parametrize("n", SIZES)
def test_formation_step_equals_reference_over_cycles(n):
    seen = {"empty set": 0, "stale": 0, "invalid": 0, "leader": 0, "kept by hysteresis": 0}
    for seed in range(12):
        previous, previous_lists = None, None
        for k, f in enumerate(_flight(seed, n)):
            args = (f["p"], f["v"], f["biases"], f["leaders"], f["r"], f["r_dot"], f["params"])
            kw = dict(ages_s=f["ages"], valid=f["valid"], bias_rates_ne_m_s=f["rates"])
            cycle = formation_step(*args, previous_adjacency=previous, **kw)
            ref = reference.formation_step(*args, previous_lists=previous_lists, **kw)
            _assert_matches_reference(cycle, ref, f"n={n} seed={seed} cycle={k}")
            if previous_lists is not None and f["params"].neighbor_mode == "hysteresis":
                sensing = reference.neighbor_lists(f["p"], f["biases"], replace(f["params"], neighbor_mode="sensing"),
                                                   usable=ref.usable)
                seen["kept by hysteresis"] += sum(len(a) - len(b) for a, b in zip(ref.neighbor_lists, sensing))
            seen["empty set"] += sum(1 for lst, ok in zip(ref.neighbor_lists, ref.usable) if ok and not lst)
            seen["stale"] += int(np.sum(~(f["ages"] <= f["params"].stale_after_s)))
            seen["invalid"] += int(np.sum(~f["valid"]))
            seen["leader"] += int(np.sum(f["leaders"]))
            previous, previous_lists = cycle.adjacency, ref.neighbor_lists
    if n >= 5:  # the cases the comparison is about did occur
        assert min(seen.values()) > 0, seen


@FAST
@given(fleets(max_n=2 * FUSED_MAX_N))
def test_formation_step_equals_reference(f):
    args = (f["p"], f["v"], f["biases"], f["leaders"], f["r"], f["r_dot"], f["params"])
    cycle = formation_step(*args, previous_adjacency=f["previous"], ages_s=f["ages"], valid=f["valid"],
                           bias_rates_ne_m_s=f["rates"])
    _assert_matches_reference(cycle, reference.formation_step(*args, **_ref_args(f)))


@FAST
@given(fleets(max_n=2 * FUSED_MAX_N))
def test_neighbour_sets_and_eq4_equal_reference(f):
    """The two halves alone: eq. 3 on both sides of FUSED_MAX_N, and eq. 4 on given sets (where a
    stale vehicle keeps its own neighbours)."""
    adj = neighbor_sets(f["p"], f["biases"], f["params"], f["previous"], f["valid"])
    usable = reference.usable_vehicles(f["p"], f["params"], f["valid"])
    lists = reference.neighbor_lists(f["p"], f["biases"], f["params"], _ref_args(f)["previous_lists"], usable)
    assert adj.to_lists() == lists
    assert all(i in lists[j] for i in range(len(lists)) for j in lists[i])  # symmetric in every mode
    tg = generate(f["p"], f["v"], f["biases"], f["leaders"], f["r"], f["r_dot"], adj, f["params"], f["ages"],
                  bias_rates_ne_m_s=f["rates"])
    ref = reference.eq4(f["p"], f["v"], f["biases"], f["leaders"], f["r"], f["r_dot"], lists, f["params"],
                        ages_s=f["ages"], bias_rates_ne_m_s=f["rates"])
    cycle = FormationCycle(adjacency=adj, targets=tg, valid=np.array(ref.usable, dtype=bool), metrics=None,
                           params=f["params"])
    _assert_matches_reference(cycle, ref)


def _assert_same_bits(a, b, where="cycle"):
    """Two results are the same values, dtypes and shapes, to the bit."""
    if isinstance(a, (FormationCycle, Targets, Adjacency, gm.CycleMetrics)):
        assert type(a) is type(b), where
        for field_ in fields(a):
            if field_.name not in ("memo", "params"):
                _assert_same_bits(getattr(a, field_.name), getattr(b, field_.name), f"{where}.{field_.name}")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), where
        assert a.tobytes() == b.tobytes(), f"{where}: {a} != {b}"
    elif isinstance(a, float):
        assert type(a) is type(b) and struct.pack("<d", a) == struct.pack("<d", b), f"{where}: {a!r} != {b!r}"
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fleets(max_n=FUSED_MAX_N), st.integers(0, 3))
def test_compiled_cycle_metrics_give_the_bits_of_graph_metrics(f, n_lost):
    # Up to FUSED_MAX_N the kernel computes the per-vehicle metrics itself; above, graph_metrics does.
    p = f["p"].copy()
    p[np.random.default_rng(n_lost).integers(0, len(p), n_lost)] = np.nan  # vehicles without a position
    args = (p, f["v"], f["biases"], f["leaders"], f["r"], f["r_dot"], f["params"])
    kw = dict(previous_adjacency=f["previous"], ages_s=f["ages"], valid=f["valid"], bias_rates_ne_m_s=f["rates"])
    fused = formation_step(*args, **kw)
    metrics = gm.cycle_metrics(p, f["biases"], f["leaders"], f["r"], fused.adjacency, fused.targets.has_target,
                               previous_adjacency=f["previous"], valid=fused.valid)
    _assert_same_bits(fused.metrics, metrics)
    # The next cycle from its own adjacency: unchanged sets keep the previous object, no edge changes.
    again = formation_step(*args, **{**kw, "previous_adjacency": fused.adjacency})
    assert again.adjacency is fused.adjacency
    assert again.metrics.n_edges == fused.adjacency.n_edges and again.metrics.edges_broken.shape == (0, 2)
    without = formation_step(*args, with_metrics=False, **kw)
    assert without.metrics is None
    _assert_same_bits(without.targets, fused.targets)


@pytest.mark.parametrize("n", [4, FUSED_MAX_N + 1])
def test_both_paths_check_their_inputs_alike(n):
    p = np.vstack([P4_INITIAL, np.arange(2 * (n - 4), dtype=float).reshape(-1, 2) * 10.0 + 50.0])
    v, biases, leaders = np.zeros((n, 2)), p.copy(), np.arange(n) == 0
    ages = np.zeros(n)
    ages[1] = -0.5
    with pytest.raises(ValueError, match=r"ages_s must be >= 0 \(data from the future\?\), got min -0.5 s"):
        formation_step(p, v, biases, leaders, ZERO2, ZERO2, LawParams.default(), ages_s=ages)
    with pytest.raises(ValueError, match=rf"leaders must be a boolean array of shape \({n},\)"):
        formation_step(p, v, biases, leaders.astype(int), ZERO2, ZERO2, LawParams.default())
    with pytest.raises(ValueError, match="v_ne_m_s is needed"):
        formation_step(p, None, biases, leaders, ZERO2, ZERO2, LawParams.default())
    with pytest.raises(ValueError, match="previous_adjacency is for 3 vehicles"):
        formation_step(p, v, biases, leaders, ZERO2, ZERO2, LawParams.default(), previous_adjacency=Adjacency.empty(3))
    frozen = biases.copy()
    frozen.setflags(write=False)  # read-only inputs (a schedule's own biases) are accepted
    cycle = formation_step(p, v, frozen, leaders, np.array([0.0, 3.0]), ZERO2, LawParams.paper(D4))
    assert cycle.adjacency.n_edges == 4 and cycle.metrics.n_components == n - 3


def test_compiled_rms_sums_the_squares_in_numpys_order():
    # np.sum of up to 128 terms: 8 interleaved partial sums; a plain left-to-right sum differs in the last bits.
    rng = np.random.default_rng(11)
    differs = 0
    for n in range(0, 129):
        a = rng.uniform(0.0, 3.0, n) ** 2
        assert formation_kernel.block_sum(a, n) == np.sum(a), n
        differs += n >= 8 and math.fsum(a) != np.sum(a)
    assert differs > 0  # the order matters for these inputs: the equality above is not trivial


@pytest.mark.parametrize("side", [6, 12])  # 36 vehicles: the compiled search; 144: the k-d tree
def test_neighbour_sets_on_exact_ties_equal_reference(side):
    # A 1 m lattice with d = 1, sqrt(2), 2: hundreds of pairs at exactly d.
    g = np.stack(np.meshgrid(np.arange(float(side)), np.arange(float(side))), -1).reshape(-1, 2)
    assert (len(g) <= FUSED_MAX_N) == (side == 6)
    for d in (1.0, math.sqrt(2.0), 2.0):
        params = LawParams.paper(d)
        assert neighbor_sets(g, g, params).to_lists() == reference.neighbor_lists(g, g, params)
    assert neighbor_sets(g, g, LawParams.paper(1.0)).n_edges == 2 * side * (side - 1)


@FAST
@given(fleets(), st.integers(0, 2**32 - 1))
def test_in_formation_targets_equal_positions(f, seed):
    """With every vehicle at r + d_i0 (and moving with ṙ), eq. 4 returns exactly where they are, for
    any graph, any mode; only a follower without neighbours has no target."""
    params = f["params"]
    p = f["r"] + f["biases"]
    v = np.broadcast_to(f["r_dot"], p.shape).copy()
    previous = neighbor_sets(p + np.random.default_rng(seed).normal(0, 0.3, p.shape), f["biases"], params)
    adj = neighbor_sets(p, f["biases"], params, previous)
    tg = generate(p, v, f["biases"], f["leaders"], f["r"], f["r_dot"], adj, params)
    np.testing.assert_array_equal(tg.has_target, f["leaders"] | (adj.degree > 0))
    np.testing.assert_allclose(tg.p_target_ne_m, p, atol=1e-9)
    if params.feedforward == "neighbors":
        np.testing.assert_allclose(tg.v_target_ne_m_s[tg.has_target], v[tg.has_target], atol=1e-12)
    count, _ = gm.connected_components(adj)
    if count == 1 and len(p) > 1:
        assert tg.has_target.all()


@FAST
@given(fleets(lattice=False), st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)))
def test_translation_moves_targets(f, shift):
    shift = np.array(shift)
    params, p, biases = f["params"], f["p"], f["biases"]
    adj = neighbor_sets(p, biases, params, f["previous"])
    # Rounding in the shifted coordinates may flip a pair sitting within a hair of d; skip those.
    i, j = np.triu_indices(len(p), 1)
    pts = biases if params.neighbor_mode == "fixed" else p
    dist = np.hypot(*(pts[i] - pts[j]).T)
    edges = (params.sensing_range_m, params.sensing_range_m + params.hysteresis_margin_m)
    assume(all(np.all(np.abs(dist - e) > 1e-6) for e in edges))
    moved = neighbor_sets(p + shift, biases, params, f["previous"])
    assert moved == adj
    t0 = generate(p, f["v"], biases, f["leaders"], f["r"], f["r_dot"], adj, params)
    t1 = generate(p + shift, f["v"], biases, f["leaders"], f["r"] + shift, f["r_dot"], moved, params)
    has = t0.has_target
    np.testing.assert_allclose(t1.p_target_ne_m[has], t0.p_target_ne_m[has] + shift, atol=1e-9)
    np.testing.assert_array_equal(t1.v_target_ne_m_s, t0.v_target_ne_m_s)


# --------------------------------------------------------------------------- neighbour modes


class TestNeighbourModes:
    d = 3.0
    biases = np.array([[0.0, 0.0], [2.0, 0.0]])

    def positions(self, separation_m: float) -> np.ndarray:
        return np.array([[0.0, 0.0], [separation_m, 0.0]])

    def test_hysteresis_keeps_an_existing_edge_beyond_d(self):
        params = replace(LawParams.default(self.d), hysteresis_margin_m=1.0)
        linked = neighbor_sets(self.positions(2.9), self.biases, params)
        assert linked.n_edges == 1
        stretched = self.positions(self.d + params.hysteresis_margin_m / 2)
        assert neighbor_sets(stretched, self.biases, LawParams.paper(self.d)).n_edges == 0  # sensing drops it
        kept = neighbor_sets(stretched, self.biases, params, previous_adjacency=linked)
        assert kept.to_lists() == [[1], [0]]
        # Past d + margin it breaks, and once broken it needs <= d again.
        broken = neighbor_sets(self.positions(4.01), self.biases, params, previous_adjacency=kept)
        assert broken.n_edges == 0
        assert neighbor_sets(stretched, self.biases, params, previous_adjacency=broken).n_edges == 0
        assert neighbor_sets(self.positions(3.0), self.biases, params, previous_adjacency=broken).n_edges == 1

    def test_hysteresis_without_history_is_sensing(self):
        params = LawParams.default(self.d)
        assert neighbor_sets(self.positions(3.5), self.biases, params).n_edges == 0

    def test_fixed_mode_ignores_positions(self):
        params = replace(LawParams.paper(self.d), neighbor_mode="fixed")
        rng = np.random.default_rng(7)
        first = neighbor_sets(B4, B4, params)
        assert first.to_lists() == [[1, 3], [0, 2], [1, 3], [0, 2]]  # 2.83 m apart in the geometry
        for _ in range(5):
            scattered = rng.uniform(-100, 100, (4, 2))
            assert neighbor_sets(scattered, B4, params) == first
        # ... but invalid vehicles still leave it.
        assert neighbor_sets(B4, B4, params, valid=np.array([True, True, False, True])).to_lists() == \
            [[1, 3], [0], [], [0]]

    def test_invalid_vehicle_is_in_nobodys_set(self):
        p = P4_INITIAL.copy()
        valid = np.array([True, False, True, True])
        adj = neighbor_sets(p, B4, LawParams.paper(D4), valid=valid)
        assert adj.to_lists() == [[3], [], [3], [0, 2]]
        p[1] = np.nan  # never heard from: same
        assert neighbor_sets(p, B4, LawParams.paper(D4)) == adj

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match=r"biases must have shape \(4, 2\)"):
            neighbor_sets(P4_INITIAL, B4[:3], LawParams.paper())
        with pytest.raises(ValueError, match=r"leaders must be a boolean array of shape \(4,\)"):
            generate(P4_INITIAL, None, B4, np.array([1, 0, 0, 0]), ZERO2, ZERO2, Adjacency.empty(4),
                     LawParams.paper())
        with pytest.raises(ValueError, match="previous_adjacency is for 3 vehicles"):
            neighbor_sets(P4_INITIAL, B4, LawParams.default(), Adjacency.empty(3))


class TestStaleness:
    params = replace(LawParams.default(D4), stale_after_s=0.5)
    v = np.array([[0.0, 0.0], [1.0, -2.0], [0.0, 0.0], [0.0, 0.0]])

    def test_stale_neighbour_is_not_used(self):
        adj = neighbor_sets(P4_INITIAL, B4, self.params)
        ages = np.array([0.0, 0.6, 0.0, 0.0])  # UAV2 older than 0.5 s
        tg = generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, self.params, ages)
        assert tg.n_neighbors.tolist() == [1, 2, 1, 2]   # UAV2 itself still uses its neighbours
        # UAV3 now follows UAV4 alone: x4 + d34 = (0, -2); the leader only UAV4 and r.
        np.testing.assert_allclose(tg.p_target_ne_m[2], [0.0, -2.0])
        np.testing.assert_allclose(tg.p_target_ne_m[0], ((P4_INITIAL[3] + B4[0] - B4[3]) + B4[0]) / 2)
        # Exactly at the limit it is still used.
        tg = generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, self.params, np.array([0, 0.5, 0, 0]))
        assert tg.n_neighbors.tolist() == [2, 2, 2, 2]

    def test_extrapolation_moves_the_contribution_by_v_age(self):
        adj = neighbor_sets(P4_INITIAL, B4, self.params)
        ages = np.array([0.0, 0.4, 0.0, 0.0])
        plain = generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, self.params, ages)
        extrapolating = replace(self.params, extrapolate=True)
        ahead = generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, extrapolating, ages)
        shift = self.v[1] * 0.4  # (0.4, -0.8)
        # UAV3 averages UAV2 and UAV4 -> half the shift; the leader averages 3 terms -> a third.
        np.testing.assert_allclose(ahead.p_target_ne_m[2] - plain.p_target_ne_m[2], shift / 2)
        np.testing.assert_allclose(ahead.p_target_ne_m[0] - plain.p_target_ne_m[0], shift / 3)
        np.testing.assert_allclose(ahead.p_target_ne_m[1], plain.p_target_ne_m[1])  # its own age: no effect
        # A stale neighbour is dropped, not extrapolated.
        stale = generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, extrapolating, np.array([0, 0.7, 0, 0]))
        np.testing.assert_allclose(stale.p_target_ne_m[2], [0.0, -2.0])

    def test_negative_age_is_an_error(self):
        adj = neighbor_sets(P4_INITIAL, B4, self.params)
        with pytest.raises(ValueError, match="ages_s must be >= 0"):
            generate(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, adj, self.params, np.array([0, -1.0, 0, 0]))

    def test_formation_step_drops_stale_vehicles_from_the_graph(self):
        first = formation_step(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, self.params)
        assert first.adjacency.n_edges == 4 and first.metrics.edges_broken.shape == (0, 2)
        second = formation_step(P4_INITIAL, self.v, B4, L4, ZERO2, ZERO2, self.params,
                                previous_adjacency=first.adjacency, ages_s=np.array([0, 2.0, 0, 0]))
        assert second.valid.tolist() == [True, False, True, True]
        assert second.adjacency.to_lists() == [[3], [], [3], [0, 2]]
        assert second.metrics.edges_broken.tolist() == [[0, 1], [1, 2]]
        assert second.metrics.n_without_target == 1  # UAV2 itself: no neighbours, holds
        assert second.metrics.n_components == 2 and second.metrics.n_leaderless_components == 1
        assert math.isnan(second.metrics.errors_m[1])


def test_bias_rates_feed_forward_is_the_derivative_of_eq4():
    """With biases changing, v_target is d/dt of eq. 4 (neighbour sets held): check by differences."""
    schedule = BiasSchedule(B4, [(1.0, 1.5 * B4, 4.0)])
    params = replace(LawParams.default(D4), hysteresis_margin_m=5.0)
    v = np.random.default_rng(3).normal(0, 0.5, (4, 2))
    t, h = 2.3, 1e-6
    adj = neighbor_sets(P4_INITIAL, B4, params)

    def eq4(tt):
        d, d_dot = schedule.at(tt)
        r, r_dot = PAPER_CIRCLE.at(tt)
        return generate(P4_INITIAL + v * (tt - t), v, d, L4, r, r_dot, adj, params, bias_rates_ne_m_s=d_dot)

    numeric = (eq4(t + h).p_target_ne_m - eq4(t - h).p_target_ne_m) / (2 * h)
    np.testing.assert_allclose(eq4(t).v_target_ne_m_s, numeric, atol=1e-6)
    assert np.abs(schedule.at(t)[1]).max() > 0.1  # the rates really matter here


# --------------------------------------------------------------------------- closed loop

# Test-only fleet model: planar double integrators, each tracking its setpoint with PD,
#   a = KP (p_target - p) + KD (v_target - v).
# The gains are PX4's default horizontal position loop collapsed to PD: v_sp = MPC_XY_P e + v_ff and
# a = MPC_XY_VEL_P_ACC (v_sp - v) give KP = 0.95 * 1.8 = 1.71 s^-2, KD = 1.8 s^-1, i.e. a natural
# frequency of 1.31 rad/s and damping 0.69 (velocity-loop integrator, limits and attitude lag left out).
# The ground station runs the law at 20 Hz and holds each setpoint; the fleet is integrated at 80 Hz.
KP_PX4 = 0.95 * 1.8
KD_PX4 = 1.8
LAW_DT_S = 0.05
SUBSTEPS = 4


def fly(p0, biases, leaders, params, *, seconds=180.0, kp=KP_PX4, kd=KD_PX4, reference=PAPER_CIRCLE):
    """Closed loop with the GCS law; returns (times, errors (K, N), components per second, final adjacency)."""
    p = np.array(p0, dtype=float)
    v = np.zeros_like(p)
    adjacency = None
    hold = p.copy()
    steps = int(round(seconds / LAW_DT_S))
    errors = np.empty((steps, len(p)))
    components = []
    dt = LAW_DT_S / SUBSTEPS
    for k in range(steps):
        t = k * LAW_DT_S
        r, r_dot = reference.at(t)
        adjacency = neighbor_sets(p, biases, params, adjacency)
        tg = generate(p, v, biases, leaders, r, r_dot, adjacency, params)
        hold = np.where(tg.has_target[:, None], tg.p_target_ne_m, hold)  # no target: hold the last one
        errors[k] = gm.formation_errors(p, r, biases)
        if k % 20 == 0:
            components.append(gm.connected_components(adjacency)[0])
        for _ in range(SUBSTEPS):
            a = kp * (hold - p) + kd * (tg.v_target_ne_m_s - v)
            v = v + a * dt
            p = p + v * dt
    return np.arange(steps) * LAW_DT_S, errors, np.array(components), adjacency


def steady_rms(times, errors, seconds=180.0, window_s=60.0) -> float:
    """RMS of ||x_i - r - d_i0|| over all vehicles and the last window_s seconds."""
    last = errors[times >= seconds - window_s]
    return float(np.sqrt(np.mean(last * last)))


P6_INITIAL = PAPER_CIRCLE.at(0.0)[0] + B6  # in formation around r(0), at rest


@pytest.fixture(scope="module")
def runs():
    """Each closed-loop run once per module (about 0.7 s each)."""
    cache = {}

    def get(name):
        if name not in cache:
            case, law = name.split(":")
            p0, biases, leaders, d = {"4": (P4_INITIAL, B4, L4, D4), "6": (P6_INITIAL, B6, L6, D6)}[case]
            params = {
                "default": LawParams.default(d),
                "paper": LawParams.paper(d),
                "hysteresis_only": replace(LawParams.default(d), feedforward="none"),
                "feedforward_only": replace(LawParams.default(d), neighbor_mode="sensing"),
            }[law]
            cache[name] = fly(p0, biases, leaders, params)
        return cache[name]
    return get


class TestClosedLoop:
    # Measured with this model (PX4-derived gains), RMS over the last 60 s of 180 s:
    #   4 UAVs: default 0.23 m (connected throughout); literal 3.55 m: the leader loses both
    #           neighbours at t = 0.7 s, 3 components at the end; hysteresis only 2.4 m (connected, but
    #           position-only setpoints lag metres behind); feed-forward only 10.7 m (torn apart).
    #   6 UAVs: default 0.37 m; literal 3.64 m: first split at t = 2.75 s, 3-4 components in the last
    #           minute; hysteresis only 2.8 m; feed-forward only 11.3 m.
    # Longest link the default law kept (1 m hysteresis margin): 3.32 m for d = 3, 8.61 m for d = 8.5.
    def test_four_uav_default_law_converges(self, runs):
        times, errors, components, _ = runs("4:default")
        assert steady_rms(times, errors) < 0.3
        assert errors[-1].max() < 0.4
        assert components[-len(components) // 3:].max() == 1  # connected throughout the last minute

    def test_four_uav_literal_law_tears_apart(self, runs):
        # DESIGN 5 reproduced: the leader pulls away in the first seconds, the graph splits for good
        # and the followers left behind hold or drift with each other.
        times, errors, components, adjacency = runs("4:paper")
        assert steady_rms(times, errors) > 2.0
        assert components[-1] >= 2 and gm.connected_components(adjacency)[0] >= 2
        assert components[:3].max() >= 2  # split within the first seconds (t = 0.7 s measured)

    def test_both_ingredients_are_needed(self, runs):
        times, errors, components, _ = runs("4:hysteresis_only")
        assert components[-1] == 1                # hysteresis alone keeps the graph...
        assert steady_rms(times, errors) > 1.5    # ...but position-only setpoints lag by metres
        times, errors, components, _ = runs("4:feedforward_only")
        assert components[-1] >= 2                # feed-forward alone: the graph still splits
        assert steady_rms(times, errors) > 2.0

    def test_six_uav_triangle_default_law(self, runs):
        times, errors, components, adjacency = runs("6:default")
        assert steady_rms(times, errors) < 0.5
        assert components[-len(components) // 3:].max() == 1
        # The formation graph of the triangle, 8.49 m links: 1-2, 1-6, 2-3, 2-4, 4-6, 5-6.
        assert adjacency.to_lists() == [[1, 5], [0, 2, 3], [1], [1, 5], [5], [0, 3, 4]]

    def test_six_uav_triangle_literal_law_tears_apart(self, runs):
        times, errors, components, _ = runs("6:paper")
        assert steady_rms(times, errors) > 2.0
        assert components[-1] >= 2

    def test_default_error_is_the_quasi_static_lag(self):
        """What is left with the default law is the lag of PD tracking behind the rotating reference
        acceleration |r̈| = Rω² = 0.03 m/s², amplified by the graph: in error coordinates
        ë = -M (kp e + kd ė) - r̈ with M = I - W (W the eq. 4 averaging weights), whose steady state
        per vehicle is |[(kp + s kd) M + s² I]^-1 1| R ω², s = -iω. It scales with 1/kp: with
        ωn = 1 rad/s, ζ = 0.9 (kp = 1, kd = 1.8) the 4-UAV steady error is about 0.40 m, not 0.23."""
        kp, kd = 1.0, 1.8
        times, errors, _, adjacency = fly(P4_INITIAL, B4, L4, LawParams.default(D4), kp=kp, kd=kd)
        a = np.zeros((4, 4))
        for i, members in enumerate(adjacency.to_lists()):
            a[i, members] = 1.0
        m = np.eye(4) - a / (a.sum(axis=1) + L4)[:, None]
        s = -1j * PAPER_CIRCLE.rate_rad_s
        per_vehicle = np.abs(np.linalg.solve((kp + s * kd) * m + s * s * np.eye(4), np.ones(4)))
        predicted = float(np.sqrt(np.mean(per_vehicle ** 2))) * PAPER_CIRCLE.radius_m * PAPER_CIRCLE.rate_rad_s ** 2
        measured = steady_rms(times, errors)
        assert predicted == pytest.approx(0.385, abs=0.005)
        assert measured == pytest.approx(predicted, rel=0.1)  # the rest: the 20 Hz sample-and-hold
        assert measured > 0.3


def test_compiled_law_runs_when_no_cache_location_is_writable(tmp_path):
    """A read-only install with no writable home or NUMBA_CACHE_DIR: the ground station still
    imports, compiles its kernels uncached, and gives the reference's bits."""
    import os

    code = (
        "import numba.core.caching as c\n"
        "def refuse(self):\n"
        "    raise OSError('read-only')\n"
        "c._CacheLocator.ensure_cache_path = refuse\n"
        "import numpy as np\n"
        "import gcs.station\n"
        "from gcs import formation_reference as reference\n"
        "from gcs.formation import LawParams, formation_step, neighbor_sets\n"
        "p = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [2.0, 2.0]])\n"
        "args = (p, np.zeros((4, 2)), np.zeros((4, 2)), np.array([True, False, False, False]),\n"
        "        np.zeros(2), np.zeros(2), LawParams.default(3.0))\n"
        "a, b = formation_step(*args), reference.formation_step(*args)\n"
        "assert a.targets.p_target_ne_m.tolist() == [list(t) for t in b.p_target_ne_m]\n"
        "assert a.adjacency.to_lists() == b.neighbor_lists == neighbor_sets(p, p, args[-1]).to_lists()\n"
        "assert a.metrics.rms_error_m > 0\n"
        "print('ok')\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_adjacency_refuses_vehicle_indices_outside_the_fleet():
    # The compiled law reads a previous Adjacency's pairs without bounds checks.
    from gcs.formation import Adjacency

    with pytest.raises(ValueError, match="0..2"):
        Adjacency(3, [0, 2], [7, 1000])
    with pytest.raises(ValueError, match="0..2"):
        Adjacency(3, [-1], [0])
    assert Adjacency(3, [0, 2], [1, 1]).n == 3 and Adjacency(0, [], []).n == 0
