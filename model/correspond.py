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


def clutter_threshold(vertices: np.ndarray, relative: float = 0.03) -> float:
    """A distance that scales with the registered body: 3% of its largest side (~5 cm for an adult)."""
    return relative * float((vertices.max(0) - vertices.min(0)).max())


def scan_body_correspondences(scan_points: np.ndarray, vertices: np.ndarray,
                              threshold: float | None = None) -> Correspondences:
    """scan_points (N, 3) and registered body vertices (V, 3) in one frame."""
    threshold = clutter_threshold(vertices) if threshold is None else threshold
    dist, nearest_vertex = cKDTree(vertices).query(scan_points, k=1, workers=-1)
    scan_to_template = np.where(dist <= threshold, nearest_vertex, -1).astype(np.int32)
    _, nearest_point = cKDTree(scan_points).query(vertices, k=1, workers=-1)
    return Correspondences(scan_to_template, nearest_point.astype(np.int32), threshold)


def scan_to_scan(a: Correspondences, b: Correspondences) -> tuple[np.ndarray, np.ndarray]:
    """Dense matches between two registered scans through the shared body-model vertices.

    a_to_b[i] is the point of B nearest to the body vertex that point i of A lies on (-1 when A's point is
    clutter); b_to_a likewise.
    """
    a_to_b = np.where(a.scan_to_template >= 0, b.template_to_scan[np.maximum(a.scan_to_template, 0)], -1)
    b_to_a = np.where(b.scan_to_template >= 0, a.template_to_scan[np.maximum(b.scan_to_template, 0)], -1)
    return a_to_b.astype(np.int32), b_to_a.astype(np.int32)
