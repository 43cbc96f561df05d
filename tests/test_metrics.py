"""Tests for model/metrics.py on constructed examples with known answers."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from model.metrics import (
    DEFAULT_THRESHOLDS,
    correspondence_accuracy,
    correspondence_error,
    nearest_neighbors,
    shape_diameter,
    vertex_error,
)

REPO = Path(__file__).resolve().parents[1]


def _line(n: int = 11) -> np.ndarray:
    """(n, 3) points at x = 0, 1, ..., n-1: diameter n - 1, neighbours 1 apart."""
    return np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)


def test_no_torch() -> None:
    code = "import sys, model.metrics; assert 'torch' not in sys.modules and 'trimesh' not in sys.modules"
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


# --------------------------------------------------------------------------------------------------
# vertex_error


def test_vertex_error_constant_shift() -> None:
    gt = np.random.default_rng(0).normal(size=(500, 3))
    assert vertex_error(gt, gt) == 0.0
    assert vertex_error(gt + [3.0, 4.0, 0.0], gt) == pytest.approx(5.0, abs=1e-12)


def test_vertex_error_mixed() -> None:
    gt = np.zeros((4, 3))
    pred = np.array([[1.0, 0, 0], [0, 2, 0], [0, 0, 0], [0, 0, -5]])
    assert vertex_error(pred, gt) == pytest.approx((1 + 2 + 0 + 5) / 4)


@pytest.mark.parametrize("pred, gt", [(np.zeros((3, 3)), np.zeros((4, 3))), (np.zeros((3, 2)), np.zeros((3, 2))),
                                      (np.zeros((0, 3)), np.zeros((0, 3)))])
def test_vertex_error_bad_shapes(pred, gt) -> None:
    with pytest.raises(ValueError):
        vertex_error(pred, gt)


# --------------------------------------------------------------------------------------------------
# shape_diameter


def test_diameter_small_exact() -> None:
    assert shape_diameter(np.zeros((1, 3))) == 0.0
    assert shape_diameter(np.array([[0.0, 0, 0], [1, 2, 2]])) == pytest.approx(3.0)
    assert shape_diameter(_line()) == pytest.approx(10.0)


def test_diameter_hull_path_is_exact() -> None:
    """20k points in a body-sized box with two corners included: hull path, exact answer."""
    rng = np.random.default_rng(1)
    size = np.array([0.5, 1.8, 0.3])
    pts = rng.uniform(0, 1, size=(20000, 3)) * size
    pts[123] = 0.0
    pts[4567] = size
    assert shape_diameter(pts) == pytest.approx(float(np.linalg.norm(size)), rel=1e-12)


def test_diameter_matches_brute_force_on_body_like_cloud() -> None:
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(3500, 3)) * [0.15, 0.5, 0.1]  # over the exact-pairs limit: hull path
    assert shape_diameter(pts) == pytest.approx(float(pdist(pts).max()), rel=1e-12)


@pytest.mark.parametrize("kind", ["sphere", "flat-disc"])
def test_diameter_fallback_within_one_percent(kind) -> None:
    """Every point on the hull (sphere) or a flat set Qhull refuses (disc): the direction fallback."""
    rng = np.random.default_rng(3)
    if kind == "sphere":
        pts = rng.normal(size=(20000, 3))
        pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    else:
        a = rng.uniform(0, 2 * np.pi, size=20000)
        pts = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1) * np.sqrt(rng.uniform(size=20000))[:, None]
        pts[0], pts[1] = [1.0, 0, 0], [-1.0, 0, 0]
    d = shape_diameter(pts)
    assert 0.99 * 2.0 <= d <= 2.0 + 1e-12


def test_diameter_fast_for_50k() -> None:
    pts = np.random.default_rng(4).normal(size=(50000, 3)) * [0.2, 0.8, 0.1]
    t = time.perf_counter()
    shape_diameter(pts)
    assert time.perf_counter() - t < 3.0  # generous: the machine is shared; typical ~0.05 s


# --------------------------------------------------------------------------------------------------
# correspondence accuracy and error


def test_default_thresholds() -> None:
    assert len(DEFAULT_THRESHOLDS) == 21
    assert DEFAULT_THRESHOLDS[0] == 0.0 and DEFAULT_THRESHOLDS[-1] == pytest.approx(0.2)


def test_identity_matches_are_all_correct_at_zero() -> None:
    target = np.random.default_rng(5).normal(size=(400, 3))
    idx = np.arange(400)
    acc = correspondence_accuracy(idx, idx, target)
    assert acc.shape == (21,)
    np.testing.assert_array_equal(acc, 1.0)
    assert correspondence_error(idx, idx, target) == 0.0


def test_accuracy_known_curve() -> None:
    """Half the matches are one neighbour off (1 = 10% of the diameter 10): 50% below r = 0.1, 100% above."""
    target = _line(11)
    gt = np.arange(10)
    pred = gt.copy()
    pred[::2] += 1
    acc = correspondence_accuracy(pred, gt, target, thresholds=(0.0, 0.05, 0.099, 0.101, 0.2))
    np.testing.assert_allclose(acc, [0.5, 0.5, 0.5, 1.0, 1.0])
    assert correspondence_error(pred, gt, target) == pytest.approx(0.5)
    # an explicit diameter is used as given: with diameter 100, r = 0.011 already covers distance 1
    acc = correspondence_accuracy(pred, gt, target, thresholds=(0.009, 0.011), diameter=100.0)
    np.testing.assert_allclose(acc, [0.5, 1.0])


def test_accuracy_is_monotone_and_counts_misses() -> None:
    rng = np.random.default_rng(6)
    target = rng.normal(size=(300, 3))
    gt = rng.integers(0, 300, size=200)
    pred = rng.integers(0, 300, size=200)
    pred[:50] = -1  # no match: never correct, left out of the error
    acc = correspondence_accuracy(pred, gt, target)
    assert np.all(np.diff(acc) >= 0)
    assert acc[-1] <= 0.75
    d = np.linalg.norm(target[pred[50:]] - target[gt[50:]], axis=1)
    assert correspondence_error(pred, gt, target) == pytest.approx(d.mean())
    assert np.isnan(correspondence_error(np.full(5, -1), np.arange(5), target))


@pytest.mark.parametrize(
    "pred, gt",
    [(np.array([0, 1, 11]), np.array([0, 1, 2])), (np.array([0, 1, 2]), np.array([0, 1, 11])),
     (np.array([0, -2, 1]), np.array([0, 1, 2])), (np.array([0, 1]), np.array([0, 1, 2])),
     (np.array([0.0, 1.0]), np.array([0, 1]))],
)
def test_correspondence_bad_indices(pred, gt) -> None:
    with pytest.raises(ValueError):
        correspondence_accuracy(pred, gt, _line(11))
    with pytest.raises(ValueError):
        correspondence_error(pred, gt, _line(11))


# --------------------------------------------------------------------------------------------------
# nearest neighbours


def test_nearest_neighbors_permutation_and_shift() -> None:
    g = np.arange(10, dtype=float)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)  # spacing 1
    perm = np.random.default_rng(7).permutation(len(grid))
    dist, idx = nearest_neighbors(grid, grid[perm])
    assert idx.dtype == np.int64 and dist.shape == (len(grid),)
    np.testing.assert_array_equal(idx, np.argsort(perm))
    np.testing.assert_array_equal(dist, 0.0)
    dist, idx = nearest_neighbors(grid + [0.0, 0.0, 0.1], grid)
    np.testing.assert_allclose(dist, 0.1, atol=1e-12)
    np.testing.assert_array_equal(idx, np.arange(len(grid)))
    with pytest.raises(ValueError):
        nearest_neighbors(grid, np.zeros((0, 3)))
