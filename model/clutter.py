"""Clutter: what in a scan is not the person (a floor, furniture, a box beside them), found before the
network sees the scan.

The network normalises a scan by its bounding box, so a 2 m floor under a person shrinks the person to a
third of the size it was trained on, and the fit then spends itself on points no body can explain. Two
geometric cues, both in the metric Y-up frame:

- ``floor_mask``: the dominant plane facing up (normal within ``max_tilt`` of +Y) at the bottom of the scan,
  accepted only if it spans more than a person's footprint (``min_extent`` in both horizontal directions);
- ``component_mask``: connected components at ``link`` metres; pieces much smaller than the largest one that
  do not touch it (a box, a chair, scanner noise) are clutter.

An object that touches the person (a box at their foot) passes both; once a body is registered,
``solid_pieces`` finds it among what the body leaves unexplained.

A single view can break the person apart too: a hand raised beside the head, its arm hidden behind it, is a
piece 30 cm from the rest (realval partial 10 and 39: 11% and 6% of the scan). It is kept out of the network's
input and the fit like any detached piece, but when it is a thin surface patch rather than a solid object
(``thin_pieces``) a single view's correspondences give it the nearest body vertex instead of -1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from model.grid import nearest_labels

#: metres: the spread along its thinnest principal axis from which a piece of scan is a solid object. What a
#: fit leaves unexplained of a person, or what a single view shows of a limb apart from the body, is a patch
#: of surface or a limb, thin across at least one axis (a forearm ~3 cm, a leg ~4 cm about its axis; a
#: patch of back ~1 cm; the raised hands of realval partial 10 and 39: 1.1 and 1.7 cm); a box, a chair or a
#: bag is solid (a 35 cm box: ~10 cm).
MIN_SOLID_THICKNESS = 0.05


def thinnest_spread(points: np.ndarray) -> float:
    """The standard deviation (metres) of points (K, 3) along their thinnest principal axis."""
    if len(points) < 4:
        return 0.0
    return float(np.sqrt(max(float(np.linalg.eigvalsh(np.cov(np.asarray(points, np.float64).T))[0]), 0.0)))


def linked_pieces(points: np.ndarray, link: float) -> np.ndarray:
    """(K,) piece label of points (K, 3): connected components of the graph linking points closer than
    ``link``."""
    pairs = cKDTree(points).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    return connected_components(graph, directed=False)[1]


def floor_mask(points: np.ndarray, tol: float = 0.015, max_tilt_deg: float = 15.0, min_extent: float = 0.8,
               min_share: float = 0.03, min_fill: float = 0.4, iters: int = 500, seed: int = 0,
               max_points: int = 200_000) -> np.ndarray:
    """(N,) True for points (N, 3) on (or below) a floor plane; all False when there is none.

    The plane is found and judged on an even subsample of at most ``max_points`` (shares, extents and fill
    hardly change), then every point is tested against it: one pass over a scan of millions."""
    everything = np.asarray(points, np.float64)
    n = len(everything)
    none = np.zeros(n, bool)
    if n < 50:
        return none
    pts = everything[::max(1, -(-n // max_points))]
    rng = np.random.default_rng(seed)
    low = pts[pts[:, 1] <= np.quantile(pts[:, 1], 0.3)]  # a floor lies under the person
    low = low[rng.permutation(len(low))[:4000]]
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    # Candidates: the level plane at the densest height (the common case: up is known), then RANSAC planes.
    hist, edges = np.histogram(low[:, 1], bins=max(1, int(np.ptp(low[:, 1]) / tol) + 1))
    level = np.array([0.0, 0.5 * (edges[hist.argmax()] + edges[hist.argmax() + 1]), 0.0])
    candidates = [(np.array([0.0, 1.0, 0.0]), level)]
    for _ in range(iters):
        a, b, c = low[rng.choice(len(low), 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal = normal / norm * np.sign(normal[1] or 1.0)
        if normal[1] >= cos_tilt:
            candidates.append((normal, a))
    counts = [int((np.abs((low - a) @ normal) <= tol).sum()) for normal, a in candidates]
    # The level plane first, then the best-supported planes: a plane a few degrees off through the feet and
    # part of the floor outnumbers the floor itself, then fails as one (2-15% of the scan under it), and the
    # level floor was not among the five tried (realval clutter 8 and 32: no floor found, 6% of a body's
    # vertices then matched floor points left beside the feet)
    for i in [0] + [j for j in np.argsort(counts)[::-1][:5] if j != 0]:
        normal, a = candidates[i]
        height = (pts - a) @ normal
        if _is_floor(pts, height, normal, tol, min_extent, min_share, min_fill):
            return height <= tol if len(pts) == n else (everything - a) @ normal <= tol
    return none


def _is_floor(pts: np.ndarray, height: np.ndarray, normal: np.ndarray, tol: float, min_extent: float,
              min_share: float, min_fill: float) -> bool:
    """Whether the points within ``tol`` of a plane (signed ``height`` (N,)) make a floor under the scan."""
    on = np.abs(height) <= tol
    if on.sum() < min_share * len(pts):
        return False
    if (height < -tol).mean() > 0.02:  # not at the bottom: much of the scan would be under it
        return False
    # Extent along two directions in the plane: a floor is wider than any footprint, and fills its extent
    # (spread legs or a lying body that happen to be flat do not).
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    flat = pts[on]
    fu, fv = flat @ u, flat @ v
    if min(np.ptp(fu), np.ptp(fv)) < min_extent:
        return False
    cells = np.unique(np.stack([np.floor((fu - fu.min()) / 0.1), np.floor((fv - fv.min()) / 0.1)], 1), axis=0)
    return len(cells) >= min_fill * (np.ptp(fu) / 0.1 + 1) * (np.ptp(fv) / 0.1 + 1)


def component_mask(points: np.ndarray, link: float = 0.04, keep_ratio: float = 0.5, min_gap: float = 0.15,
                   max_points: int = 20000) -> np.ndarray:
    """(N,) True for points (N, 3) in connected pieces (points closer than ``link`` metres are linked) that
    hold fewer than ``keep_ratio`` of the largest piece's points and lie more than ``min_gap`` metres from it
    (a partial view breaks a body into nearby pieces: those stay). The scan is linked on a subsample of at
    most ``max_points``; every point takes the side (clutter or not) of its nearest subsample point
    (``model.grid.nearest_labels``: a query only for the points near where the side changes)."""
    pts = np.asarray(points, np.float64)
    n = len(pts)
    if n < 10:
        return np.zeros(n, bool)
    step = max(1, n // max_points)
    sub = pts[::step]
    labels = linked_pieces(sub, link)
    sizes = np.bincount(labels)
    main = int(sizes.argmax())
    small = sizes < keep_ratio * sizes.max()
    main_tree = cKDTree(sub[labels == main])
    for piece in np.flatnonzero(small):
        if main_tree.query(sub[labels == piece])[0].min() <= min_gap:
            small[piece] = False
    sub_clutter = small[labels]
    if step == 1:
        return sub_clutter
    return nearest_labels(sub, sub_clutter, pts, cell=link)


def pieces_where(points: np.ndarray, candidates: np.ndarray, pool: int, min_share: float, link: float,
                 max_points: int, keep: Callable[[np.ndarray], bool]) -> np.ndarray:
    """(N,) True for the ``candidates`` (indices into points (N, 3)) in pieces linked at ``link`` that hold at
    least ``min_share`` of ``pool`` points (and 10) and that ``keep(piece_points)`` accepts. Linked on an even
    subsample of at most ``max_points`` candidates; every candidate takes the side of its nearest subsample
    point (``model.grid.nearest_labels``)."""
    out = np.zeros(len(points), bool)
    if len(candidates) < max(10, min_share * pool):
        return out
    step = max(1, -(-len(candidates) // max_points))
    sub = points[candidates[::step]]
    labels = linked_pieces(sub, link)
    kept = np.zeros(len(sub), bool)
    for piece in np.flatnonzero(np.bincount(labels) >= max(10, int(min_share * pool / step))):
        members = labels == piece
        kept[members] = keep(sub[members])
    out[candidates] = kept if step == 1 else nearest_labels(sub, kept, points[candidates], cell=link)
    return out


@dataclass(frozen=True)
class SceneMasks:
    """What :func:`find_clutter` found in a scan of N points."""

    clutter: np.ndarray  # (N,) bool: not fitted: on a floor, or in a small piece apart from the person
    thin: np.ndarray  # (N,) bool, within ``clutter``: the detached pieces that are thin surface patches
    # (``thin_pieces``): in a single view, most likely the person's own (a hand whose arm the view hides)


def find_clutter(points: np.ndarray) -> SceneMasks:
    """The floor, then small disconnected pieces of what is left (``component_mask``), of points (N, 3),
    metric Y-up frame; among those pieces, the thin ones."""
    pts = np.asarray(points, np.float64)
    mask = floor_mask(pts)
    detached = np.zeros(len(pts), bool)
    rest = np.flatnonzero(~mask)
    if len(rest):
        detached[rest[component_mask(pts[rest])]] = True
    mask |= detached
    if mask.mean() > 0.8:  # the "clutter" would be most of the scan: trust the scan instead
        none = np.zeros(len(pts), bool)
        return SceneMasks(none, none)
    return SceneMasks(mask, thin_pieces(pts, detached))


def clutter_mask(points: np.ndarray) -> np.ndarray:
    """(N,) True for points (N, 3), metric Y-up frame, judged not part of the person (floor, then small
    disconnected pieces of what is left)."""
    return find_clutter(points).clutter


def thin_pieces(points: np.ndarray, within: np.ndarray, link: float = 0.04, min_share: float = 0.005,
                max_points: int = 20000) -> np.ndarray:
    """(N,) True for points (N, 3), metres, in the pieces of ``within`` (N,) bool (linked at ``link``) that
    hold at least ``min_share`` of all points and are thin: spread less than ``MIN_SOLID_THICKNESS`` along
    their thinnest axis. Specks of scanner noise are smaller, boxes and chairs thicker. Found on an even
    subsample of at most ``max_points``, every point taking the side of its nearest subsample point."""
    pts = np.asarray(points, np.float64)
    return pieces_where(pts, np.flatnonzero(within), len(pts), min_share, link, max_points,
                        lambda piece: thinnest_spread(piece) < MIN_SOLID_THICKNESS)


def solid_pieces(points: np.ndarray, body_vertices: np.ndarray, within: np.ndarray | None = None,
                 far: float = 0.06, link: float = 0.04, min_share: float = 0.005,
                 min_thickness: float = MIN_SOLID_THICKNESS, max_points: int = 20000) -> np.ndarray:
    """(N,) True for scan points (N, 3), metres, in solid pieces that a registered body (V, 3) leaves
    unexplained: objects touching the person.

    Candidates are the points (among ``within`` (N,) bool, default all) farther than ``far`` from every body
    vertex, linked into pieces at ``link``. A piece is an object when it holds at least ``min_share`` of the
    candidates' pool (the ``within`` points) and is thick in every direction: the standard deviation of its
    points along its thinnest principal axis is at least ``min_thickness`` (``MIN_SOLID_THICKNESS``: what
    a fit leaves unexplained of a person is thinner). As in ``component_mask``, the pieces are found on an
    even subsample of at most ``max_points`` candidates and every candidate takes the side of its nearest
    subsample point."""
    pts = np.asarray(points, np.float64)
    pool = np.ones(len(pts), bool) if within is None else np.asarray(within, bool)
    out = np.zeros(len(pts), bool)
    candidates = np.flatnonzero(pool)
    if len(candidates) == 0:
        return out
    dist = cKDTree(np.asarray(body_vertices, np.float64)).query(pts[candidates])[0]
    candidates = candidates[dist > far]
    return pieces_where(pts, candidates, int(pool.sum()), min_share, link, max_points,
                        lambda piece: thinnest_spread(piece) >= min_thickness)
