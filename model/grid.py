"""Uniform grids over point sets, for the steps whose cost would otherwise grow badly with a scan's size
(scans of millions of points): one integer key per cell, the first point of each cell (a voxel filter),
and the label of each point's nearest labelled point (labels found on a subsample, given to every point).

Everything here is exact: the same answer as the obvious ``np.unique(cells, axis=0)`` or k-d tree query,
only cheaper on millions of points.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

DENSE_CELLS = 1 << 24  # grids up to this many cells (or 4 per point) use a dense array: no sort at all
MAX_KEY = 1 << 62  # larger grids cannot be packed into int64 keys


def _pack(cells: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(N,) int64 key of each non-negative (N, 3) cell index below ``dims`` (row-major)."""
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


def first_in_cell(cells: np.ndarray) -> np.ndarray:
    """Sorted indices of the first row of each distinct row of ``cells`` (N, 3) int: the same as
    ``np.sort(np.unique(cells, axis=0, return_index=True)[1])``, 5-150x faster on millions of rows (that
    one sorts rows as opaque records)."""
    cells = np.asarray(cells, np.int64)
    n = len(cells)
    if n == 0:
        return np.zeros(0, np.int64)
    cells = cells - cells.min(0)
    dims = cells.max(0) + 1
    size = int(np.prod(dims.astype(object)))  # Python ints: no overflow for absurd extents
    if size >= MAX_KEY:
        return np.sort(np.unique(cells, axis=0, return_index=True)[1])
    keys = _pack(cells, dims)
    if size <= max(DENSE_CELLS, 4 * n):
        first = np.full(size, n, np.int64)
        np.minimum.at(first, keys, np.arange(n, dtype=np.int64))
        return np.sort(first[first < n])
    return np.sort(np.unique(keys, return_index=True)[1])


NEIGHBOURHOOD = 2  # cells each side: where the nearest sample of a point in an occupied cell must lie


def nearest_labels(samples: np.ndarray, labels: np.ndarray, points: np.ndarray, cell: float) -> np.ndarray:
    """(N,) the label of the nearest of ``samples`` (S, 3) (``labels`` (S,) int) to each of ``points``
    (N, 3): the same as ``labels[cKDTree(samples).query(points)[1]]`` (up to ties), without a query per
    point where the answer is already known.

    On a grid of ``cell``: a point whose own cell holds a sample has its nearest sample within a cell's
    diagonal (< 2 cells), so within two cells along each axis; where every sample of those 5x5x5 cells has
    one label, that is the point's label. Only the other points (cells with no sample, or near where the
    labels change) are queried. Pick ``cell`` about the samples' spacing."""
    samples, points = np.asarray(samples, np.float64), np.asarray(points, np.float64)
    labels = np.asarray(labels)
    out = np.empty(len(points), labels.dtype)
    if len(points) == 0:
        return out
    if len(np.unique(labels)) == 1:
        out[:] = labels[0]
        return out
    lo = np.minimum(samples.min(0), points.min(0))
    span = np.maximum(samples.max(0), points.max(0)) - lo
    dims = np.floor(span / cell).astype(np.int64) + 1 + 2 * NEIGHBOURHOOD
    known = np.zeros(len(points), bool)
    if float(np.prod(dims.astype(np.float64))) < MAX_KEY:
        def keys(p: np.ndarray) -> np.ndarray:
            return _pack(np.floor((p - lo) / cell).astype(np.int64) + NEIGHBOURHOOD, dims)

        values, codes = np.unique(labels, return_inverse=True)
        occupied, inverse = np.unique(keys(samples), return_inverse=True)
        low = np.full(len(occupied), len(values), np.int64)  # smallest and largest label code per cell
        high = np.full(len(occupied), -1, np.int64)
        np.minimum.at(low, inverse.ravel(), codes.ravel())
        np.maximum.at(high, inverse.ravel(), codes.ravel())
        pure = low == high
        r = range(-NEIGHBOURHOOD, NEIGHBOURHOOD + 1)
        for dx in r:
            for dy in r:
                for dz in r:
                    nbr = occupied + (dx * dims[1] + dy) * dims[2] + dz
                    at = np.minimum(np.searchsorted(occupied, nbr), len(occupied) - 1)
                    pure &= (occupied[at] != nbr) | ((low[at] == low) & (high[at] == low))
        point_keys = keys(points)
        at = np.minimum(np.searchsorted(occupied, point_keys), len(occupied) - 1)
        known = (occupied[at] == point_keys) & pure[at]
        out[known] = values[low[at[known]]]
    rest = np.flatnonzero(~known)
    if len(rest):
        out[rest] = labels[cKDTree(samples).query(points[rest])[1]]
    return out
