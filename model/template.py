"""The 690-point registration template and its 16 spectral segments.

The template is a subset of the body model's vertices (farthest-point sampling on the mean body's main
surface), so a fitted body gives its template points by indexing. The segments are k-means clusters of the
template points in the space of the mesh's low Laplacian eigenvectors (spectral segmentation, Liu & Zhang
2004); each of the network's 16 heads owns one segment. Both are stored inside the checkpoint, and
``Template.fingerprint`` lets the engine refuse a checkpoint built for another template.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.cluster.vq import kmeans2
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.sparse.linalg import eigsh

NUM_TEMPLATE_POINTS = 690
NUM_SEGMENTS = 16


@dataclass
class Template:
    indices: np.ndarray  # (690,) int64 body-model vertex ids
    segments: np.ndarray  # (690,) int64 segment id in [0, 16)
    points: np.ndarray  # (690, 3) float32 on the mean body in rest pose

    @property
    def fingerprint(self) -> str:
        h = hashlib.sha256(self.indices.astype(np.int64).tobytes() + self.segments.astype(np.int64).tobytes())
        return h.hexdigest()[:16]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"indices": self.indices, "segments": self.segments, "points": self.points}

    @classmethod
    def from_arrays(cls, arrays) -> "Template":
        return cls(np.asarray(arrays["indices"], np.int64), np.asarray(arrays["segments"], np.int64),
                   np.asarray(arrays["points"], np.float32))


def mesh_adjacency(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency of a triangle mesh."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_vertices,) * 2)
    adj = ((adj + adj.T) > 0).astype(np.float64)
    return adj.tocsr()


def main_component(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Vertex ids of the largest connected component (drops eyes and other loose parts)."""
    _, labels = connected_components(mesh_adjacency(faces, num_vertices), directed=False)
    return np.flatnonzero(labels == np.bincount(labels).argmax())


def farthest_point_sampling(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """(k,) indices into points (N, 3), greedy farthest-point order from ``start``."""
    chosen = np.empty(k, dtype=np.int64)
    chosen[0] = start
    dist = np.linalg.norm(points - points[start], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def spectral_embedding(adj: sp.csr_matrix, dims: int) -> np.ndarray:
    """(N, dims) low eigenvectors of the normalised graph Laplacian, skipping the constant one."""
    deg = np.asarray(adj.sum(1)).ravel()
    d_inv = sp.diags(1.0 / np.sqrt(deg))
    lap = sp.eye(adj.shape[0]) - d_inv @ adj @ d_inv
    # Shift-invert around a small negative sigma finds the smallest eigenpairs fast and deterministically.
    v0 = np.ones(adj.shape[0]) / np.sqrt(adj.shape[0])
    vals, vecs = eigsh(lap.tocsc(), k=dims + 1, sigma=-1e-3, which="LM", v0=v0)
    order = np.argsort(vals)
    emb = vecs[:, order[1:]] * d_inv.diagonal()[:, None]
    return emb / np.linalg.norm(emb, axis=0, keepdims=True)


def template_graph(v_template: np.ndarray, faces: np.ndarray, indices: np.ndarray) -> sp.csr_matrix:
    """(K, K) adjacency of template points whose geodesic Voronoi cells on the mesh touch."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lengths = np.linalg.norm(v_template[edges[:, 0]] - v_template[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(len(v_template),) * 2).tocsr()
    graph = graph.maximum(graph.T)
    _, _, cell = dijkstra(graph, directed=False, indices=indices, min_only=True, return_predecessors=True)
    label = -np.ones(len(v_template), dtype=np.int64)
    label[indices] = np.arange(len(indices))
    ok = cell >= 0
    label[ok] = np.searchsorted(np.sort(indices), cell[ok])
    label[ok] = np.argsort(indices)[label[ok]]
    a, b = label[edges[:, 0]], label[edges[:, 1]]
    keep = (a >= 0) & (b >= 0) & (a != b)
    adj = sp.coo_matrix((np.ones(keep.sum()), (a[keep], b[keep])), shape=(len(indices),) * 2)
    return ((adj + adj.T) > 0).astype(np.float64).tocsr()


def build_template(v_template: np.ndarray, faces: np.ndarray, k: int = NUM_TEMPLATE_POINTS,
                   num_segments: int = NUM_SEGMENTS, seed: int = 0) -> Template:
    """The template points and segments for a body model's mean mesh (V, 3) and faces (F, 3)."""
    keep = main_component(faces, len(v_template))
    # Start from the top of the head so the order does not depend on vertex numbering quirks.
    start = int(np.argmax(v_template[keep, 1]))
    local = farthest_point_sampling(v_template[keep], k, start=start)
    indices = keep[local]

    # The spectrum of the full-resolution mesh is dominated by its fingers; the segments are computed on the
    # coarse graph of the template points instead (as the authors do on their decimated template).
    emb = spectral_embedding(template_graph(v_template, faces, indices), dims=num_segments)

    best, best_cost = None, np.inf
    rng = np.random.default_rng(seed)
    for _ in range(8):  # k-means restarts; keep the tightest clustering
        centroids, labels = kmeans2(emb, num_segments, minit="++", seed=rng)
        cost = float(((emb - centroids[labels]) ** 2).sum())
        if len(np.unique(labels)) == num_segments and cost < best_cost:
            best, best_cost = labels, cost
    if best is None:
        raise RuntimeError("spectral k-means left a segment empty")
    # Number segments by height, head first, so they are easy to read in plots and logs.
    order = np.argsort([-v_template[indices[best == s], 1].mean() for s in range(num_segments)])
    segments = np.argsort(order)[best]
    return Template(indices.astype(np.int64), segments.astype(np.int64), v_template[indices].astype(np.float32))


def vertex_segments(template: Template, v_template: np.ndarray) -> np.ndarray:
    """(V,) segment of every body-model vertex: the segment of the nearest template point on the rest mesh."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(template.points).query(np.asarray(v_template, np.float64))
    return template.segments[nearest]
