"""Correspondences from the registered surface: scan <-> body model, and scan <-> scan through the body model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Correspondences:
    scan_to_template: np.ndarray  # (N,) int32 body-model vertex of each scan point, -1 = clutter
    template_to_scan: np.ndarray  # (V,) int32 scan point nearest to each body-model vertex
    clutter_threshold: float  # distance beyond which a scan point is judged clutter (same units as inputs)
    scan_confidence: np.ndarray | None = None  # (N,) float32 in [0, 1], 0 for clutter (``confidences``)
    vertex_confidence: np.ndarray | None = None  # (V,) float32 in [0, 1] (``confidences``)
    scan_distance: np.ndarray | None = None  # (N,) float32 distance of each scan point to its body vertex


QUERY_CHUNK = 1 << 18  # query points per cKDTree call: bounds the temporaries on scans of millions of points


def nearest(tree: cKDTree, points: np.ndarray, chunk: int = QUERY_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """(float32 distance, int32 index) of the nearest tree point to each of ``points`` (N, 3), queried
    ``chunk`` points at a time into preallocated arrays (a few MB of temporaries whatever N is)."""
    n = len(points)
    dist, index = np.empty(n, np.float32), np.empty(n, np.int32)
    for i in range(0, n, chunk):
        d, j = tree.query(points[i:i + chunk], k=1, workers=-1)
        dist[i:i + chunk], index[i:i + chunk] = d, j
    return dist, index


def scan_tree(points: np.ndarray) -> cKDTree:
    """A k-d tree over scan points (N, 3), built the fast way (sliding midpoint splits, no node shrinking:
    2.3x faster to build on 3M points, the same exact answers): on scans of millions of points its
    build is most of the correspondence stage."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def clutter_threshold(vertices: np.ndarray, relative: float = 0.16) -> float:
    """A distance that scales with the registered body: 16% of its largest side (~29 cm for an adult).

    Clutter that does not touch the person (a floor, objects apart from them) is found before the fit
    (``model.clutter``) and labelled through ``known_clutter``; this threshold only catches what the fit
    could not explain and nothing flagged before it. On real people such points are mostly a limb the fit
    left uncovered, not clutter, and a point labelled -1 loses its correspondence altogether: at 8% (~14 cm)
    the realval clean scans lost up to 6.3% of a person's points to clutter (2 shapes over 2%) and the mean
    pairwise error was 6.40 cm; at 16%, at most 0.5% and 6.02 cm, while 96.3% of the clutter variant's floor
    and box points stay labelled -1 (98.3% at 8%; session 20, the same registrations relabelled)."""
    return relative * float((vertices.max(0) - vertices.min(0)).max())


def scan_body_correspondences(scan_points: np.ndarray, vertices: np.ndarray, threshold: float | None = None,
                              known_clutter: np.ndarray | None = None, touching: float = 0.02,
                              known_person: np.ndarray | None = None) -> Correspondences:
    """scan_points (N, 3) and registered body vertices (V, 3) in one frame (metres for ``touching`` and the
    confidences).

    A scan point is clutter (-1) when it lies farther than ``threshold`` from the body, or when it was
    found to be clutter before the fit (``known_clutter`` (N,) bool: floor, detached objects) and does not
    touch the body (within ``touching``). A point known to be the person (``known_person`` (N,) bool: a
    piece of a single view apart from the rest) is never clutter, however far it lies: it takes its nearest
    vertex like any other. Body vertices match the nearest scan point that is not clutter.
    Every query is chunked (``nearest``), so memory grows with N by a few bytes per point only."""
    threshold = clutter_threshold(vertices) if threshold is None else threshold
    dist, nearest_vertex = nearest(cKDTree(vertices), scan_points)
    clutter = dist > threshold
    if known_person is not None:
        clutter &= ~np.asarray(known_person, bool)
    doubtful = np.zeros(len(scan_points), bool)  # found to be clutter before the fit, kept as it touches the body
    if known_clutter is not None:
        known = np.asarray(known_clutter, bool)
        clutter |= known & (dist > touching)
        doubtful = known & ~clutter
    scan_to_template = np.where(clutter, -1, nearest_vertex).astype(np.int32)
    body = np.flatnonzero(~clutter)
    if len(body) == 0:
        body = np.arange(len(scan_points))
    person = scan_points if len(body) == len(scan_points) else scan_points[body]  # no copy when all are
    to_body, near = scan_tree(person).query(vertices, k=NEIGHBOURS, workers=-1)
    to_clutter = None
    if clutter.any() and len(body) < len(scan_points):
        to_clutter = scan_tree(scan_points[clutter]).query(vertices, k=NEIGHBOURS, workers=-1)[0]
    scan_conf, vertex_conf = confidences(dist, clutter, doubtful, to_body, doubtful[body[np.minimum(
        near, len(body) - 1)]], to_clutter)
    return Correspondences(scan_to_template, body[near[:, 0]].astype(np.int32), threshold, scan_conf,
                           vertex_conf, dist)


CONFIDENCE_SIGMA = 0.02  # metres: a point or vertex this far from the other surface has confidence 0.61
NEIGHBOURS = 8  # scan points around a body vertex that say whether it lies among the person or clutter
DOUBTFUL = 0.5  # confidence factor of a point judged clutter before the fit but touching the body


def confidences(scan_distance: np.ndarray, scan_clutter: np.ndarray, scan_doubtful: np.ndarray,
                vertex_to_body: np.ndarray, body_doubtful: np.ndarray, vertex_to_clutter: np.ndarray | None,
                sigma: float = CONFIDENCE_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """How sure each correspondence is, in [0, 1]: ((N,) per scan point, (V,) per body-model vertex).

    Inputs: per scan point its distance to the body (N,), whether it is clutter (N,) and whether it is
    doubtful (N,: judged clutter before the fit, kept because it touches the body); per vertex the distances
    (V, k) to its k nearest non-clutter scan points, whether each of those is doubtful (V, k), and the
    distances (V, k) to its k nearest clutter points (None: no clutter).

    Scan point: exp(-d^2 / 2 sigma^2), d its distance to the registered body; 0 for clutter, halved
    (``DOUBTFUL``) for a doubtful point. Body vertex: exp(-d^2 / 2 sigma^2), d its distance to the nearest
    scan point of the person, so what the scan did not see (the far side of a partial scan, holes) is low;
    times the share of its k nearest scan points that are the person beyond doubt, so a vertex among
    clutter (a hand in a bag, the soles on a floor) is low too."""
    def gauss(d: np.ndarray) -> np.ndarray:
        return np.exp(-0.5 * (np.asarray(d, np.float32) / np.float32(sigma)) ** 2)

    scan_conf = gauss(scan_distance) * np.where(scan_doubtful, np.float32(DOUBTFUL), np.float32(1.0))
    scan_conf = np.where(scan_clutter, np.float32(0.0), scan_conf).astype(np.float32)
    to_body = np.asarray(vertex_to_body, np.float32).reshape(len(vertex_to_body), -1)
    sure = ~np.asarray(body_doubtful, bool).reshape(to_body.shape)
    k = to_body.shape[1]
    if vertex_to_clutter is None:
        person = sure.mean(1)
    else:
        both = np.concatenate([to_body, np.asarray(vertex_to_clutter, np.float32).reshape(to_body.shape)], 1)
        order = np.argsort(both, axis=1, kind="stable")[:, :k]  # the k nearest of either kind
        is_sure = np.concatenate([sure, np.zeros_like(sure)], 1)
        person = np.take_along_axis(is_sure, order, 1).mean(1)
    return scan_conf, (gauss(to_body[:, 0]) * person).astype(np.float32)


def registration_quality(scan_points: np.ndarray, vertices: np.ndarray, corr: Correspondences,
                         within: float = 0.02, min_covered: float = 0.6, max_clutter: float = 0.25) -> dict:
    """How well the registered body (V, 3) explains the scan (N, 3), metres, for users and the service:

    ``scan_within_2cm``: share of the scan's body points (not labelled clutter) within ``within`` of a body
    vertex; ``labelled_clutter``: share of all scan points labelled -1; ``mean_distance_m`` of the body
    points; ``ok``: covered >= ``min_covered`` and clutter <= ``max_clutter`` (a fit with a limb on the
    torso leaves a limb's worth of scan uncovered or labelled clutter)."""
    body = corr.scan_to_template >= 0
    dist = corr.scan_distance if corr.scan_distance is not None else nearest(cKDTree(vertices), scan_points)[0]
    dist = dist[body] if body.any() else dist
    covered = float((dist <= within).mean())
    clutter = float((~body).mean())
    return {"scan_within_2cm": round(covered, 4), "labelled_clutter": round(clutter, 4),
            "mean_distance_m": round(float(dist.mean()), 5),
            "ok": bool(covered >= min_covered and clutter <= max_clutter)}


def scan_to_scan(a: Correspondences, b: Correspondences) -> tuple[np.ndarray, np.ndarray]:
    """Dense matches between two registered scans through the shared body-model vertices.

    a_to_b[i] is the point of B nearest to the body vertex that point i of A lies on (-1 when A's point is
    clutter); b_to_a likewise.
    """
    a_to_b = np.where(a.scan_to_template >= 0, b.template_to_scan[np.maximum(a.scan_to_template, 0)], -1)
    b_to_a = np.where(b.scan_to_template >= 0, a.template_to_scan[np.maximum(b.scan_to_template, 0)], -1)
    return a_to_b.astype(np.int32), b_to_a.astype(np.int32)
