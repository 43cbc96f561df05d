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


def clutter_threshold(vertices: np.ndarray, relative: float = 0.08) -> float:
    """A distance that scales with the registered body: 8% of its largest side (~14 cm for an adult).

    Clutter that does not touch the person is found before the fit (``model.clutter``); this threshold only
    catches what touches it. A scan point a few cm off the fitted body is a fit error, not clutter: labelling
    it -1 would lose its correspondence (measured on realval: 5-10% of body points at 3%)."""
    return relative * float((vertices.max(0) - vertices.min(0)).max())


def scan_body_correspondences(scan_points: np.ndarray, vertices: np.ndarray, threshold: float | None = None,
                              known_clutter: np.ndarray | None = None, touching: float = 0.02) -> Correspondences:
    """scan_points (N, 3) and registered body vertices (V, 3) in one frame (metres for ``touching``).

    A scan point is clutter (-1) when it lies farther than ``threshold`` from the body, or when it was
    found to be clutter before the fit (``known_clutter`` (N,) bool: floor, detached objects) and does not
    touch the body (within ``touching``). Body vertices match the nearest scan point that is not clutter."""
    threshold = clutter_threshold(vertices) if threshold is None else threshold
    dist, nearest_vertex = cKDTree(vertices).query(scan_points, k=1, workers=-1)
    clutter = dist > threshold
    if known_clutter is not None:
        clutter |= np.asarray(known_clutter, bool) & (dist > touching)
    scan_to_template = np.where(clutter, -1, nearest_vertex).astype(np.int32)
    body = np.flatnonzero(~clutter)
    if len(body) == 0:
        body = np.arange(len(scan_points))
    _, nearest = cKDTree(scan_points[body]).query(vertices, k=1, workers=-1)
    return Correspondences(scan_to_template, body[nearest].astype(np.int32), threshold)


def registration_quality(scan_points: np.ndarray, vertices: np.ndarray, corr: Correspondences,
                         within: float = 0.02, min_covered: float = 0.6, max_clutter: float = 0.25) -> dict:
    """How well the registered body (V, 3) explains the scan (N, 3), metres, for users and the service:

    ``scan_within_2cm``: share of the scan's body points (not labelled clutter) within ``within`` of a body
    vertex; ``labelled_clutter``: share of all scan points labelled -1; ``mean_distance_m`` of the body
    points; ``ok``: covered >= ``min_covered`` and clutter <= ``max_clutter`` (a fit with a limb on the
    torso leaves a limb's worth of scan uncovered or labelled clutter)."""
    body = corr.scan_to_template >= 0
    pts = scan_points[body] if body.any() else scan_points
    dist, _ = cKDTree(vertices).query(pts, k=1, workers=-1)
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
