"""A registration in another SMPL-format body model (real SMPL files), with the shipped checkpoint unchanged.

The network and the fit work with the body model the checkpoint was trained for (the source). To give the
result in a user's model (the target, e.g. ``SMPL_NEUTRAL.pkl``, 6,890 vertices), the pipeline computes a
correspondence between the two templates itself, once per pair of models (cached on disk):
``template_map`` registers the source's mean body to the target's mean mesh (Chamfer over pose, shape, scale,
from the rest pose and from arms raised to a T pose, the better one kept) and records, for each target
vertex, the source triangle it lies nearest to and its barycentric coordinates there.

``transfer`` then carries a registered source surface over: each target vertex's point on it (the same
triangle and barycentric coordinates on the posed source mesh) gives the target a dense set of known
correspondences; the target model is fitted to them (``fit_to_points``) and polished by a Chamfer refinement
against the registered surface. All in the metric frame (metres, Y up).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from model.body_model import BodyModel
from model.checkpoint import body_model_fingerprint
from model.fitting import BodyParams, fit_to_points, refine_chamfer
from model.pose_prior import PosePrior

MAP_VERSION = 1  # bump when template_map's method changes: cached maps of another version are recomputed
T_POSE_ABDUCTION = 0.8  # shoulder abduction (rad) from the default model's A pose to arms horizontal
LEFT_SHOULDER_Z, RIGHT_SHOULDER_Z = 15 * 3 + 2, 16 * 3 + 2  # body_pose entries: joints 16 and 17, about z


@dataclass
class TemplateMap:
    """Where each target-model vertex lies on the source model's surface (source topology, any pose)."""

    triangles: np.ndarray  # (S,) int64 source face of each target vertex
    barycentric: np.ndarray  # (S, 3) float64 coordinates in that face
    rest_distance_m: float  # mean distance of the target's mean mesh to the fitted source surface

    def points_on(self, source_faces: np.ndarray, source_vertices: np.ndarray) -> np.ndarray:
        """(S, 3) the target vertices' points on a source mesh (V, 3) of the source topology."""
        corners = np.asarray(source_vertices, np.float64)[np.asarray(source_faces)[self.triangles]]  # (S, 3, 3)
        return np.einsum("sk,skd->sd", self.barycentric, corners)


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(..., 3) barycentric coordinates of the point of triangle (a, b, c) nearest to p (Ericson's regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp, cp = p - b, p - c
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom  # inside the face
        regions = [  # (condition, (u, v, w)), first match wins, as in Ericson's Real-Time Collision Detection
            ((d1 <= 0) & (d2 <= 0), (1.0, 0.0, 0.0)),
            ((d3 >= 0) & (d4 <= d3), (0.0, 1.0, 0.0)),
            ((d6 >= 0) & (d5 <= d6), (0.0, 0.0, 1.0)),
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), (1 - d1 / (d1 - d3), d1 / (d1 - d3), 0.0)),
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), (1 - d2 / (d2 - d6), 0.0, d2 / (d2 - d6))),
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
             (0.0, 1 - (d4 - d3) / ((d4 - d3) + (d5 - d6)), (d4 - d3) / ((d4 - d3) + (d5 - d6)))),
        ]
        out = np.stack(np.broadcast_arrays(1 - v - w, v, w), -1)
        done = np.zeros(out.shape[:-1], bool)
        for cond, coords in regions:
            take = cond & ~done
            out[take] = np.stack(np.broadcast_arrays(*coords, d1)[:3], -1)[take]
            done |= take
    return np.nan_to_num(out, nan=1.0 / 3.0)


def closest_points(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray,
                   k: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each query point (Q, 3), its nearest point on the triangle mesh (vertices, faces) among the faces
    around its ``k`` nearest mesh vertices (exact on a mesh of even density): (points (Q, 3), distances (Q,),
    face index (Q,), barycentric coordinates (Q, 3))."""
    v, f, q = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(queries, np.float64)
    incident = [[] for _ in range(len(v))]
    for fi, tri in enumerate(f):
        for vi in tri:
            incident[vi].append(fi)
    width = max(len(x) for x in incident)
    table = np.full((len(v), width), -1, np.int64)
    for vi, fs in enumerate(incident):
        table[vi, :len(fs)] = fs
    near = cKDTree(v).query(q, k=min(k, len(v)))[1].reshape(len(q), -1)
    cand = table[near].reshape(len(q), -1)  # (Q, k * width), -1 padded
    safe = np.maximum(cand, 0)
    tri = v[f[safe]]  # (Q, C, 3, 3)
    bary = _closest_on_triangles(q[:, None], tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
    pts = np.einsum("qck,qckd->qcd", bary, tri)
    dist = np.linalg.norm(pts - q[:, None], axis=-1)
    dist[cand < 0] = np.inf
    best = dist.argmin(1)
    rows = np.arange(len(q))
    return pts[rows, best], dist[rows, best], cand[rows, best], bary[rows, best]


def cache_dir() -> Path:
    """Where template maps are kept: ``NFICP_CACHE_DIR`` or ``~/.cache/nficp``."""
    return Path(os.environ.get("NFICP_CACHE_DIR") or Path.home() / ".cache" / "nficp")


def _vertices(model: BodyModel, params: BodyParams) -> np.ndarray:
    with torch.no_grad():
        return model(**params.as_kwargs()).vertices[0].cpu().numpy().astype(np.float64)


def _rest_params(model: BodyModel, transl: np.ndarray, abduction: float = 0.0) -> BodyParams:
    p = BodyParams(**model.zero_params(1))
    p.transl[0] = torch.as_tensor(transl, dtype=torch.float32, device=p.device)
    p.body_pose[0, LEFT_SHOULDER_Z], p.body_pose[0, RIGHT_SHOULDER_Z] = abduction, -abduction
    return p


def compute_template_map(source: BodyModel, target: BodyModel, prior: PosePrior, iters: int = 200) -> TemplateMap:
    """Register the source's mean body to the target's mean mesh and map each target vertex onto it."""
    goal = target.v_template.detach().cpu().numpy().astype(np.float64)
    shift = goal.mean(0) - source.v_template.detach().cpu().numpy().mean(0)
    goal_t = torch.as_tensor(goal, dtype=torch.float32, device=source.v_template.device)
    best = None
    for abduction in (0.0, T_POSE_ABDUCTION):  # the target's rest pose may be an A pose or a T pose
        params, info = refine_chamfer(source, _rest_params(source, shift, abduction), goal_t, "both", prior,
                                      iters=iters, max_scan_points=None)
        score = info["after"]["s2m"] + info["after"]["m2s"]
        if best is None or score < best[0]:
            best = (score, params)
    _, distance, triangles, bary = closest_points(_vertices(source, best[1]), source.faces, goal)
    return TemplateMap(triangles, bary, float(np.mean(distance)))


def _map_key(source: BodyModel, target: BodyModel) -> str:
    both = f"{MAP_VERSION}:{body_model_fingerprint(source)}:{body_model_fingerprint(target)}"
    return hashlib.sha256(both.encode()).hexdigest()[:20]


def load_template_map(source: BodyModel, target: BodyModel, prior: PosePrior,
                      directory: Path | None = None) -> TemplateMap:
    """``compute_template_map`` once per pair of models, then read from ``directory`` (``cache_dir()``)."""
    path = (directory or cache_dir()) / f"template_map-{_map_key(source, target)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            return TemplateMap(data["triangles"], data["barycentric"], float(data["rest_distance_m"]))
    tmap = compute_template_map(source, target, prior)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, triangles=tmap.triangles, barycentric=tmap.barycentric, rest_distance_m=tmap.rest_distance_m)
    os.replace(tmp, path)
    return tmap


@dataclass
class OutputModel:
    """The model results are given in, and where its vertices lie on the fitting model's surface."""

    model: BodyModel
    template_map: TemplateMap


@dataclass
class Transferred:
    params: BodyParams  # the target model's parameters, metric frame
    vertices: np.ndarray  # (S, 3) the target model's mesh for them (no displacements), metric
    displacements: np.ndarray | None  # (S, 3) what puts it exactly on the registered surface (refinement "detail")
    info: dict


def surface_distances(vertices: np.ndarray, surface_vertices: np.ndarray, surface_faces: np.ndarray) -> np.ndarray:
    """(N,) distance of each of ``vertices`` to the triangle mesh (surface_vertices, surface_faces)."""
    return closest_points(surface_vertices, surface_faces, vertices)[1]


def transfer(target: BodyModel, tmap: TemplateMap, prior: PosePrior, source_faces: np.ndarray,
             registered: np.ndarray, detailed: np.ndarray | None = None, chamfer_iters: int = 100,
             fit_stride: int = 2) -> Transferred:
    """The target model fitted to a registered source body (V, 3), metric frame: to the mapped points of
    every ``fit_stride``-th target vertex first, then by Chamfer against the registered surface. With
    ``detailed`` (V, 3), the same body with its SMPL+D displacements, the target gets displacements that put
    each of its vertices on its mapped point of that surface."""
    device = target.v_template.device
    goal = tmap.points_on(source_faces, registered)  # (S, 3)
    index = np.arange(0, len(goal), fit_stride)
    params, fit_info = fit_to_points(target, index, torch.as_tensor(goal[index], dtype=torch.float32,
                                                                      device=device), prior)
    surface = trimesh.Trimesh(registered, source_faces, process=False).sample(20000, seed=0)
    params, _ = refine_chamfer(target, params, torch.as_tensor(np.concatenate([surface, goal]),
                                                               dtype=torch.float32, device=device),
                               "both", prior, iters=chamfer_iters, sigma=(0.02, 0.005))
    verts = _vertices(target, params)
    dist = surface_distances(verts, registered, source_faces)
    info = {"method": "template map: target vertices on the source surface, fit_to_points, then Chamfer",
            "template_map_rest_distance_m": round(tmap.rest_distance_m, 5),
            "fit_mean_distance_m": round(float(fit_info["data"]), 5),
            "surface_distance_m": {"mean": round(float(dist.mean()), 5),
                                   "p95": round(float(np.percentile(dist, 95)), 5),
                                   "max": round(float(dist.max()), 5)}}
    displacements = None if detailed is None else tmap.points_on(source_faces, detailed) - verts
    return Transferred(params, verts, displacements, info)
