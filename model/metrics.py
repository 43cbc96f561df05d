"""Evaluation metrics for registration and correspondence (numpy + scipy only).

Correspondence accuracy follows CorrNet3D (seed ``001``): the share of source points whose predicted
match lies within ``r x diameter`` of the true match on the target shape, for r from 0 to 20%.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import ConvexHull, cKDTree
from scipy.spatial.distance import pdist

__all__ = [
    "DEFAULT_THRESHOLDS",
    "vertex_error",
    "shape_diameter",
    "correspondence_accuracy",
    "correspondence_error",
    "nearest_neighbors",
]

#: r = 0, 1%, ..., 20% of the shape diameter (CorrNet3D's curve).
DEFAULT_THRESHOLDS: tuple[float, ...] = tuple(round(0.01 * i, 2) for i in range(21))

#: Up to this many candidate points the diameter is the exact maximum over all pairs.
_EXACT_PAIRS_LIMIT = 3000


def _as_points(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return a


def vertex_error(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean Euclidean distance between corresponding rows of pred (N, 3) and gt (N, 3)."""
    p, g = _as_points(pred, "pred"), _as_points(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred {p.shape} and gt {g.shape} differ in shape")
    if len(p) == 0:
        raise ValueError("no vertices to compare")
    return float(np.linalg.norm(p - g, axis=1).mean())


def _fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def shape_diameter(points: np.ndarray) -> float:
    """Largest distance between two of the (N, 3) points.

    Exact when the candidates are few: all points when N <= 3000, else the convex hull's vertices
    (the farthest pair is always on the hull) when those are <= 3000. Otherwise (a hull with very
    many vertices, such as a dense sphere) the candidates are the extreme points along 1000 evenly
    spread directions; the result is then a true pairwise distance, and at least cos(~5 deg) > 0.99
    of the diameter because some sampled direction lies within that angle of the diameter's own.
    """
    p = _as_points(points, "points")
    if len(p) < 2:
        return 0.0
    if len(p) <= _EXACT_PAIRS_LIMIT:
        return float(pdist(p).max())
    cand = None
    try:
        hull = ConvexHull(p)
        if len(hull.vertices) <= _EXACT_PAIRS_LIMIT:
            cand = p[hull.vertices]
    except Exception:  # noqa: BLE001 - Qhull refuses flat or degenerate sets; fall back below
        cand = None
    if cand is None:
        # (1000, N), so the arg-reductions run along contiguous rows (the transpose is ~30x slower)
        proj = _fibonacci_directions(1000) @ p.T
        idx = np.unique(np.concatenate([proj.argmax(axis=1), proj.argmin(axis=1)]))
        cand = p[idx]
    return float(pdist(cand).max())


def _check_indices(pred_idx: np.ndarray, gt_idx: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred_idx)
    gt = np.asarray(gt_idx)
    if pred.ndim != 1 or gt.shape != pred.shape:
        raise ValueError(f"pred_idx {pred.shape} and gt_idx {gt.shape} must be equal-length 1-D arrays")
    if pred.dtype.kind not in "iu" or gt.dtype.kind not in "iu":
        raise ValueError("indices must be integers")
    if len(gt) and (gt.min() < 0 or gt.max() >= m):
        raise ValueError(f"gt_idx must index the {m} target points")
    if len(pred) and (pred.min() < -1 or pred.max() >= m):
        raise ValueError(f"pred_idx must index the {m} target points (or be -1 for no match)")
    return pred.astype(np.int64), gt.astype(np.int64)


def _match_distances(pred: np.ndarray, gt: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N,) distance between predicted and true match points; inf where pred is -1 (no match)."""
    d = np.full(len(pred), np.inf)
    ok = pred >= 0
    d[ok] = np.linalg.norm(target[pred[ok]] - target[gt[ok]], axis=1)
    return d


def correspondence_accuracy(
    pred_idx: np.ndarray,
    gt_idx: np.ndarray,
    target_points: np.ndarray,
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    *,
    diameter: float | None = None,
) -> np.ndarray:
    """CorrNet3D's Corr: for each r in ``thresholds``, the share (0..1) of source points whose predicted
    match lies within ``r * diameter`` of the true match.

    pred_idx (N,) int: predicted target index per source point, ``-1`` = no match (always counted
    wrong); gt_idx (N,) int: true target index; target_points (M, 3). ``diameter`` defaults to
    :func:`shape_diameter` of the target. Returns (len(thresholds),) float64; multiply by 100 for %.
    A distance equal to the threshold counts as correct, so exact matches score 1 at r = 0.
    """
    target = _as_points(target_points, "target_points")
    pred, gt = _check_indices(pred_idx, gt_idx, len(target))
    if len(pred) == 0:
        raise ValueError("no source points")
    diam = shape_diameter(target) if diameter is None else float(diameter)
    r = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    d = _match_distances(pred, gt, target)
    return (d[None, :] <= r[:, None] * diam).mean(axis=1)


def correspondence_error(pred_idx: np.ndarray, gt_idx: np.ndarray, target_points: np.ndarray) -> float:
    """Mean Euclidean distance between predicted and true match points on the target (M, 3).

    Source points with no prediction (``-1``) are left out (report their share separately); returns
    NaN when none has a prediction.
    """
    target = _as_points(target_points, "target_points")
    pred, gt = _check_indices(pred_idx, gt_idx, len(target))
    d = _match_distances(pred, gt, target)
    d = d[np.isfinite(d)]
    return float(d.mean()) if len(d) else float("nan")


def nearest_neighbors(src: np.ndarray, dst: np.ndarray, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """For each of the (N, 3) ``src`` points, its nearest of the (M, 3) ``dst`` points.

    Returns (dist (N,) float64, idx (N,) int64). ``workers`` is cKDTree's thread count (1 by default:
    the service shares few cores).
    """
    s, d = _as_points(src, "src"), _as_points(dst, "dst")
    if len(d) == 0:
        raise ValueError("dst has no points")
    dist, idx = cKDTree(d).query(s, k=1, workers=workers)
    return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)
