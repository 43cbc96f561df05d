"""model.nearest answers exactly as scipy's cKDTree, which it replaced in the engine's inner loops."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from model.nearest import PointTree
from model.runtime import cpu_threads


def test_point_tree_matches_scipy_on_a_body_sized_cloud():
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(6700, 3)) * [0.15, 0.8, 0.1]
    queries = np.vstack([ref[rng.permutation(len(ref))[:3000]] + rng.normal(size=(3000, 3)) * 0.01,
                         rng.normal(size=(3000, 3)) * 2.0])  # near the cloud and far from it
    dist, idx = PointTree(ref).query(queries)
    want_dist, want_idx = cKDTree(ref).query(queries)
    assert idx.dtype == np.int64 and idx.shape == (6000,)
    np.testing.assert_allclose(dist, want_dist, rtol=1e-12, atol=1e-12)
    # the same point, or one exactly as near (a tie between equidistant points)
    same = idx == want_idx
    assert same.mean() > 0.999
    np.testing.assert_allclose(np.linalg.norm(queries[~same] - ref[idx[~same]], axis=1), want_dist[~same])


def test_point_tree_upper_bound_marks_points_with_nothing_near_as_scipy_does():
    rng = np.random.default_rng(4)
    ref = rng.uniform(size=(500, 3))
    queries = rng.uniform(-0.3, 1.3, size=(2000, 3))
    dist, idx = PointTree(ref).query(queries, upper_bound=0.1)
    want_dist, want_idx = cKDTree(ref).query(queries, distance_upper_bound=0.1)
    far = ~np.isfinite(want_dist)
    assert 0.2 < far.mean() < 0.95  # the bound bites on some queries and not on others
    assert np.array_equal(~np.isfinite(dist), far)
    assert np.all(idx[far] == len(ref))
    np.testing.assert_allclose(dist[~far], want_dist[~far], rtol=1e-12)


def test_point_tree_refuses_no_points_and_answers_no_queries():
    with pytest.raises(ValueError, match="R >= 1"):
        PointTree(np.zeros((0, 3)))
    dist, idx = PointTree(np.zeros((1, 3))).query(np.zeros((0, 3)))
    assert dist.shape == idx.shape == (0,)


def test_the_thread_cap_is_read_from_nficp_threads(monkeypatch):
    monkeypatch.setenv("NFICP_THREADS", "3")
    assert cpu_threads() == 3
    monkeypatch.setenv("NFICP_THREADS", "0")
    assert cpu_threads() == 1  # at least one
    monkeypatch.delenv("NFICP_THREADS")
    assert cpu_threads() is None  # unset: each library's own default
