"""Graph metrics (gcs.graph_metrics): Laplacian spectra of known graphs (dense and sparse solvers),
components and leaderless components, edge changes, formation errors, minimum separation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gcs import graph_metrics as gm
from gcs.formation import Adjacency, LawParams, neighbor_sets


def _graph(n: int, edges) -> Adjacency:
    i = np.array([a for a, _ in edges], dtype=np.intp)
    j = np.array([b for _, b in edges], dtype=np.intp)
    return Adjacency.from_undirected(n, i, j)


def _lambda_2(graph, kind="combinatorial", spectral_max_n=gm.SPECTRAL_MAX_N) -> float:
    return gm.laplacian_extremes(graph, kind, spectral_max_n)[0]


class TestGraphMetrics:
    def test_path_of_four(self):
        g = _graph(4, [(0, 1), (1, 2), (2, 3)])
        assert _lambda_2(g) == pytest.approx(2 - math.sqrt(2), abs=1e-12)
        assert gm.laplacian_lambda_max(g) == pytest.approx(2 + math.sqrt(2), abs=1e-12)
        count, labels = gm.connected_components(g)
        assert count == 1 and len(set(labels)) == 1

    def test_cycle_of_five(self):
        g = _graph(5, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)])
        # C_n: 2 - 2 cos(2πk/n)
        assert _lambda_2(g) == pytest.approx(2 - 2 * math.cos(2 * math.pi / 5), abs=1e-12)
        assert gm.laplacian_lambda_max(g) == pytest.approx(2 - 2 * math.cos(4 * math.pi / 5), abs=1e-12)

    def test_two_components(self):
        g = _graph(5, [(0, 1), (2, 3), (3, 4)])
        count, labels = gm.connected_components(g)
        assert count == 2
        assert labels[0] == labels[1] != labels[2] == labels[3] == labels[4]
        assert _lambda_2(g) == 0.0
        assert gm.laplacian_lambda_max(g) == pytest.approx(3.0)  # the path of 3
        assert gm.leaderless_components(labels, np.array([True, False, False, False, False])) == 1
        assert gm.leaderless_components(labels, np.array([False, False, False, False, True])) == 1
        assert gm.leaderless_components(labels, np.zeros(5, bool)) == 2

    def test_no_edges_and_tiny_graphs(self):
        assert gm.laplacian_lambda_max(Adjacency.empty(3)) == 0.0
        assert math.isnan(_lambda_2(Adjacency.empty(1)))
        assert gm.connected_components(Adjacency.empty(3))[0] == 3
        assert gm.delay_margin_s(0.0, 1.0) == math.inf
        assert gm.delay_margin_s(2.0, 0.5) == pytest.approx(math.pi / 2)

    def test_normalized_laplacian_of_the_path(self):
        # Random-walk spectrum of P_n: 1 - cos(πk/(n-1)); P_4: λ_2 = 1/2, λ_max = 2.
        g = _graph(4, [(0, 1), (1, 2), (2, 3)])
        assert _lambda_2(g, kind="normalized") == pytest.approx(0.5, abs=1e-12)
        assert gm.laplacian_lambda_max(g, kind="normalized") == pytest.approx(2.0, abs=1e-12)

    def test_large_path_uses_the_sparse_solver(self):
        n = gm.DENSE_MAX_N + 100
        g = _graph(n, [(k, k + 1) for k in range(n - 1)])
        assert _lambda_2(g) == pytest.approx(2 - 2 * math.cos(math.pi / n), rel=1e-6)
        assert gm.laplacian_lambda_max(g) == pytest.approx(2 - 2 * math.cos(math.pi * (n - 1) / n), rel=1e-9)
        assert math.isnan(_lambda_2(g, spectral_max_n=n - 1))
        assert math.isnan(gm.laplacian_lambda_max(g, spectral_max_n=n - 1))

    def test_sparse_spectrum_equals_dense(self):
        rng = np.random.default_rng(5)
        side = 13  # 169 vehicles: above DENSE_MAX_N, so eigsh
        grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) * 3.0
        g = neighbor_sets(grid + rng.normal(0, 0.4, grid.shape), grid, LawParams.paper(4.0))
        assert g.n > gm.DENSE_MAX_N and gm.connected_components(g)[0] == 1
        for kind in ("combinatorial", "normalized"):
            dense = np.linalg.eigvalsh(gm.laplacian(g, kind).toarray())
            lambda_2, lambda_max = gm.laplacian_extremes(g, kind)
            assert lambda_2 == pytest.approx(dense[1], rel=1e-8)
            assert lambda_max == pytest.approx(dense[-1], rel=1e-8)

    def test_edge_changes(self):
        before = _graph(4, [(0, 1), (1, 2), (2, 3)])
        after = _graph(4, [(0, 1), (3, 2), (0, 3)])
        changes = gm.edge_changes(before, after)
        assert changes.added.tolist() == [[0, 3]] and changes.broken.tolist() == [[1, 2]]
        assert (changes.n_added, changes.n_broken) == (1, 1)
        assert gm.edge_changes(after, after).n_added == 0

    def test_errors_and_rms(self):
        p = np.array([[3.0, 4.0], [1.0, 1.0]])
        errors = gm.formation_errors(p, np.array([1.0, 1.0]), np.array([[-1.0, 0.0], [0.0, 0.0]]))
        np.testing.assert_allclose(errors, [math.hypot(3, 3), 0.0])
        assert gm.rms_error(errors) == pytest.approx(3.0)
        assert gm.rms_error(np.array([3.0, np.nan])) == 3.0

    def test_min_separation(self):
        p = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 1.5], [20.0, 20.0]])
        assert gm.min_separation(p) == (1.5, (1, 2))
        assert gm.min_separation(p, valid=np.array([True, True, False, True])) == (5.0, (0, 1))
        assert gm.min_separation(p[:1]) == (math.inf, (-1, -1))
        rng = np.random.default_rng(11)
        many = rng.uniform(0, 300, (500, 2))  # cKDTree path
        diff = many[:, None] - many[None]
        dist = np.hypot(diff[..., 0], diff[..., 1]) + np.diag(np.full(500, np.inf))
        best, (i, j) = gm.min_separation(many)
        assert best == pytest.approx(dist.min()) and dist[i, j] == pytest.approx(best) and i < j


class TestLeaderlessComponents:
    def test_against_a_plain_count(self):
        rng = np.random.default_rng(21)
        for n in (1, 2, 5, 40, 300):
            for _ in range(20):
                n_components = int(rng.integers(1, n + 1))
                labels = np.concatenate([np.arange(n_components), rng.integers(0, n_components, n - n_components)])
                labels = rng.permutation(labels).astype(np.int32)
                leaders = rng.random(n) < 0.2
                plain = sum(1 for c in range(n_components) if not any(leaders[labels == c]))
                assert gm.leaderless_components(labels, leaders) == plain
                assert gm.leaderless_components(labels, leaders, n_components) == plain
                # Any integer labels and leader flags given as a list.
                assert gm.leaderless_components(labels.astype(np.int64), leaders.tolist()) == plain

    def test_empty_fleet_and_mismatched_lengths(self):
        assert gm.leaderless_components(np.empty(0, np.int32), np.empty(0, bool)) == 0
        with pytest.raises(ValueError, match="3 labels but 2 leader flags"):
            gm.leaderless_components(np.zeros(3, np.int32), np.zeros(2, bool))

    def test_cycle_metrics_count_them(self):
        # Two groups 10 m apart, the leader in the first: the second drifts with nothing to anchor it.
        p = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [11.0, 0.0]])
        adjacency = neighbor_sets(p, p, LawParams.paper(2.0))
        leaders = np.array([True, False, False, False])
        m = gm.cycle_metrics(p, p, leaders, np.zeros(2), adjacency, np.ones(4, bool))
        assert (m.n_components, m.n_leaderless_components) == (2, 1)
        m = gm.cycle_metrics(p, p, np.zeros(4, bool), np.zeros(2), adjacency, np.ones(4, bool))
        assert m.n_leaderless_components == 2
