"""Single-view scans: is this scan the whole person, or one side of them seen from one place?

A depth camera, a phone or one scanner head sees a person from one side only. Fitting such a scan as if it
were whole pulls the body's hidden back onto its visible front; the scan-to-model Chamfer direction alone
(``kind: "partial"``) leaves hidden parts free. Users seldom say which they send, so ``kind: "auto"``
decides here, from the points alone (no normals, no faces: point clouds are the common single-view case).

The cue is visibility: ``visible_share`` counts the points within ``depth`` of the front-most point of
their ``cell`` on the image plane seen from a direction. A single view is a sheet: from its camera and from
straight behind it nearly every point is the front-most of its cell, while a whole person shows at most
the half facing each way (front plus back make about one). ``single_view`` searches view axes for the
largest mean of the two shares. On the 22 real validation shapes (their vertices, metres, <= 10,000 points)
whole scans reach 0.47-0.62 at their best axis (0.51-0.64 with a floor and a box beside them), one-side
views (a depth image's points) 0.85-0.93.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: A scan whose best view axis sees more than this share of its points (mean of both ways) is one view.
SINGLE_VIEW_SHARE = 0.72


@dataclass(frozen=True)
class View:
    """The axis a scan is best seen along and the share of its points visible along it (mean of the two
    ways)."""

    direction: np.ndarray  # (3,) unit vector, towards the camera (the way that sees more of the points)
    share: float

    @property
    def single(self) -> bool:
        return self.share > SINGLE_VIEW_SHARE


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(azimuth) * np.sin(polar), np.cos(polar), np.sin(azimuth) * np.sin(polar)], 1)


def image_plane(direction: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal axes (u, v) of the image plane of a camera looking along ``direction`` (3,)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(d, u)])


def visible_mask(points: np.ndarray, direction: np.ndarray, cell: float = 0.02, depth: float = 0.03,
                 occluders: np.ndarray | None = None) -> np.ndarray:
    """(N,) True for the ``points`` (N, 3), metres, seen from far along ``direction`` (3,): those within
    ``depth`` of the front-most point of their ``cell`` x ``cell`` square of the image plane (a depth
    camera's z-buffer, at the resolution the points allow). ``occluders`` (M, 3): the surface that hides
    them where it is not the points themselves (a dense sample of the mesh the points are the vertices of,
    whose own vertices are too sparse to hide one another); a point whose square holds none is seen."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    hiding = points if occluders is None else np.asarray(occluders, np.float64)
    every = points if occluders is None else np.concatenate([hiding, points])
    ij = np.floor(every @ image_plane(d).T / cell).astype(np.int64)
    ij -= ij.min(0)
    _, pixel = np.unique(ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1], return_inverse=True)
    pixel = pixel.reshape(-1)
    toward = every @ d
    front = np.full(int(pixel.max()) + 1, -np.inf)
    np.maximum.at(front, pixel[:len(hiding)], toward[:len(hiding)])
    return (toward >= front[pixel] - depth)[len(every) - len(points):]


def silhouette_overshoot(body: np.ndarray, points: np.ndarray, direction: np.ndarray) -> float:
    """Mean distance (metres) on the image plane of a camera along ``direction`` (3,) from each ``body``
    point (B, 3) to the nearest scan point (N, 3): how far a body fitted to one view reaches out of the
    silhouette that view saw (about 0 for a body inside it, either way along the axis).

    Scan-to-model distance alone cannot tell a body lying on the seen points from one that also sticks out
    where the camera saw nothing (realval shape 39, sitting on the floor seen from one side: a body lying on
    its side covered the seen points better than the sitting one); the camera would have seen such parts, so
    they are evidence against the body whichever side it faced."""
    plane = image_plane(direction).T
    return float(cKDTree(np.asarray(points, np.float64) @ plane).query(np.asarray(body, np.float64) @ plane)[0].mean())


def visible_share(points: np.ndarray, direction: np.ndarray, cell: float = 0.02, depth: float = 0.03) -> float:
    """Share of ``points`` (N, 3) that ``visible_mask`` keeps."""
    return float(visible_mask(points, direction, cell, depth).mean())


def axis_share(points: np.ndarray, direction: np.ndarray) -> float:
    """Mean share of ``points`` (N, 3) visible from far along ``direction`` and from the opposite way."""
    return 0.5 * (visible_share(points, direction) + visible_share(points, -direction))


def single_view(points: np.ndarray, max_points: int = 10_000, coarse: int = 48,
                rounds: tuple[tuple[float, int], ...] = ((0.25, 16), (0.1, 16)), seed: int = 0) -> View:
    """The view axis that sees most of ``points`` (N, 3), metres, both ways: the best of the ``coarse``
    lattice directions of one hemisphere (an axis and its opposite are the same axis), then ``rounds`` of
    (spread, count) random perturbations around the best so far (a camera rarely sits on the lattice)."""
    pts = np.asarray(points, np.float64)
    pts = pts[:: max(1, -(-len(pts) // max_points))]
    lattice = sphere_directions(2 * coarse)
    best_share, best = -1.0, np.array([0.0, 0.0, 1.0])
    for d in lattice[lattice[:, 1] >= 0]:
        share = axis_share(pts, d)
        if share > best_share:
            best_share, best = share, d
    rng = np.random.default_rng(seed)
    for spread, count in rounds:
        for d in best + spread * rng.normal(size=(count, 3)):
            d = d / np.linalg.norm(d)
            share = axis_share(pts, d)
            if share > best_share:
                best_share, best = share, d
    toward = best if visible_share(pts, best) >= visible_share(pts, -best) else -best
    return View(direction=toward, share=best_share)
