"""Exact nearest neighbours for the engine's inner loops: the refinements and the limb search build a k-d tree
on the posed body and query it every other step, so these queries are the engine's largest single cost (on
scipy's ``cKDTree``: half of the refinements' time, 9.6 of 34.6 s on a realval scan, session-26 profile).

``pykdtree`` gives the same answers (exact Euclidean nearest neighbour, in float64 as scipy) about 1.5x
faster on one thread and runs its queries on OpenMP threads; its OpenMP runtime is its own (not torch's),
so its thread count is set before it loads, from the same cap as torch's (``model.runtime.cpu_threads``).
"""

from __future__ import annotations

import os

import numpy as np

from model.runtime import cpu_threads

if cpu_threads() is not None:  # must precede the first import of pykdtree (its OpenMP reads this once)
    os.environ["OMP_NUM_THREADS"] = str(cpu_threads())

from pykdtree.kdtree import KDTree  # noqa: E402


class PointTree:
    """A k-d tree over points (R, 3); ``query`` answers as ``scipy.spatial.cKDTree(points).query(q)``."""

    def __init__(self, points: np.ndarray, leafsize: int = 16):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or len(self.points) == 0:
            raise ValueError(f"need (R, 3) points with R >= 1, got shape {self.points.shape}")
        self._tree = KDTree(self.points, leafsize=leafsize)

    def __len__(self) -> int:
        return len(self.points)

    def query(self, queries: np.ndarray, upper_bound: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(distance (Q,) float64, index (Q,) int64) of the nearest point to each of ``queries`` (Q, 3); with
        ``upper_bound``, points with none within it get distance inf and index ``len(self)`` (as scipy)."""
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        if len(q) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        kw = {} if upper_bound is None else {"distance_upper_bound": float(upper_bound)}
        dist, idx = self._tree.query(q, k=1, **kw)
        idx = idx.astype(np.int64)
        if upper_bound is not None:
            idx[~np.isfinite(dist)] = len(self.points)
        return dist, idx
