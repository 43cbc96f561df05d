"""Discrete search over limb directions: a fit start that no local refinement reaches.

A fit to the field's 690 points on a real person can leave a limb somewhere the scan has none (a leg kicked
back, an arm raised or held out, realval), and every Chamfer refinement after it is local: the nearest scan
points of a leg hanging down are the other leg's. This stage tries, one limb at a time, a set of directions
for its root joint (shoulder or hip) and bends for its middle joint (elbow or knee), poses the whole body with
each in one batch, and keeps the one under which the body explains the scan best (truncated Chamfer). The
refinement then starts from there (``model.pipeline.stage_fit_and_refine``).

Pure functions of tensors and arrays: the candidates (``limb_candidates``), their score
(``limb_score``) and the greedy search (``search_limbs``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.body_model import BodyModel
from model.fitting import BodyParams, Skinner, _surface_indices
from model.synthetic import _ELBOW_AXIS


@dataclass(frozen=True)
class Limb:
    name: str
    root: int  # SMPL joint (1..23) whose rotation points the limb: shoulder or hip
    middle: int  # the joint it bends at: elbow or knee
    bend_axis: tuple[float, float, float]  # the middle joint's flexion axis in its own frame (rest pose)


# SMPL joints: 1/2 hips, 4/5 knees, 16/17 shoulders, 18/19 elbows. The knee flexes about +x; the elbow about
# the axis that swings the forearm forward from the rest A pose (``_ELBOW_AXIS``, keyed by body_pose row).
LIMBS = (
    Limb("left_leg", 1, 4, (1.0, 0.0, 0.0)),
    Limb("right_leg", 2, 5, (1.0, 0.0, 0.0)),
    Limb("left_arm", 16, 18, tuple(float(x) for x in _ELBOW_AXIS[17])),
    Limb("right_arm", 17, 19, tuple(float(x) for x in _ELBOW_AXIS[18])),
)
BENDS = (0.0, 1.0, 2.0)  # radians at the middle joint


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    y = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - y ** 2)
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    return np.column_stack([r * np.cos(phi), y, r * np.sin(phi)])


def limb_candidates(rest_direction: np.ndarray, bend_axis: np.ndarray, directions: int = 32,
                    bends: tuple[float, ...] = BENDS) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors for a limb's root joint (C, 3) and middle joint (C, 3): every one of ``directions``
    directions (relative to the parent's frame) for the bone whose rest direction is ``rest_direction`` (3,),
    no twist, times every bend angle about ``bend_axis`` (3,). C = directions x len(bends)."""
    d0 = np.asarray(rest_direction, np.float64)
    d0 = d0 / np.linalg.norm(d0)
    roots = []
    for d in sphere_directions(directions):
        axis = np.cross(d0, d)
        s, c = np.linalg.norm(axis), float(np.dot(d0, d))
        angle = np.arctan2(s, c)
        if s < 1e-8:  # parallel (no turn) or opposite (half a turn about any perpendicular)
            perp = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 0.0, 1.0])
            roots.append(np.zeros(3) if c > 0 else np.pi * perp / np.linalg.norm(perp))
        else:
            roots.append(axis / s * angle)
    axis = np.asarray(bend_axis, np.float64) / np.linalg.norm(bend_axis)
    root = np.repeat(np.array(roots), len(bends), axis=0)
    middle = np.tile(np.array([axis * b for b in bends]), (len(roots), 1))
    return root, middle


def limb_score(limb_verts: torch.Tensor, scan: torch.Tensor, scan_tree: cKDTree, rest_distance: np.ndarray,
               direction: str, cap: float = 0.3) -> np.ndarray:
    """(B,) how well B placements of one limb explain the scan: the mean over scan points of the truncated
    distance (capped at ``cap``, metres) to the nearer of the rest of the body (``rest_distance`` (N,), fixed)
    and the limb (``limb_verts`` (B, K, 3)), plus the mean truncated distance from the limb's vertices to the
    scan (the directions ``direction`` uses, as in the refinement). Only the limb moves, so only the scan
    points the rest of the body leaves unexplained can change the first term, and the second is the limb's
    alone: a limb folded onto the torso lies on scan points but leaves the scan's own limb unexplained."""
    out = np.zeros(len(limb_verts))
    v = limb_verts.detach()
    if direction in ("both", "model_to_scan"):
        d = scan_tree.query(v.reshape(-1, 3).cpu().numpy())[0].reshape(len(v), -1)
        out += np.minimum(d, cap).mean(1)
    if direction in ("both", "scan_to_model"):
        far = rest_distance > 0.01  # points the rest of the body explains to 1 cm cannot gain much
        base = np.minimum(rest_distance, cap)
        pts = scan.detach().cpu().numpy()[far]
        verts = v.cpu().numpy()
        for i in range(len(verts)):
            d = cKDTree(verts[i]).query(pts, distance_upper_bound=cap)[0] if len(pts) else np.zeros(0)
            out[i] += (np.minimum(d, base[far]).sum() + base[~far].sum()) / len(base)
    return out


def limb_vertices(body_model: BodyModel, root: int, vertices: np.ndarray) -> np.ndarray:
    """Positions (into ``vertices``, a vertex subset) of the vertices mostly skinned to joint ``root`` and
    the joints below it."""
    parents = body_model.smpl.parents.detach().cpu().numpy()
    chain = {root}
    for j in range(len(parents)):
        if parents[j] in chain:  # SMPL orders every joint after its parent
            chain.add(j)
    w = body_model.smpl.lbs_weights.detach().cpu().numpy()[vertices]
    return np.flatnonzero(w[:, sorted(chain)].sum(1) > 0.5)


def _rest_direction(skin: Skinner, betas: torch.Tensor, root: int, middle: int) -> np.ndarray:
    joints = skin.j_template + torch.einsum("bl,jcl->bjc", betas, skin.j_dirs)[0]
    return (joints[middle] - joints[root]).detach().cpu().numpy().astype(np.float64)


def search_limbs(body_model: BodyModel, params: BodyParams, scan_points: torch.Tensor, direction: str = "both",
                 limbs: tuple[Limb, ...] = LIMBS, directions: int = 48, bends: tuple[float, ...] = BENDS,
                 vertex_stride: int = 4, max_scan_points: int = 2000, cap: float = 0.3,
                 local_steps: tuple[float, ...] = (0.25, 0.12, 0.06), polish: int = 3,
                 min_gain: float = 0.002,
                 seed: int = 0) -> tuple[BodyParams, dict]:
    """Greedy discrete search: for each limb in turn, the root/middle joint rotations among
    ``limb_candidates`` (the current ones included) under which the limb best explains the scan (N, 3),
    metres (``limb_score``). Returns (params, info) with the score before and after and the limbs that moved. A limb moves only if that lowers the mean scan -> body distance by ``min_gain`` metres or more
    (where the direction uses it). Global orientation, shape and the other joints stay as they are."""
    dev = params.device
    rng = np.random.default_rng(seed)
    scan = scan_points.detach().to(dev)
    if len(scan) > max_scan_points:
        scan = scan[torch.as_tensor(np.sort(rng.choice(len(scan), max_scan_points, replace=False)), device=dev)]
    tree = cKDTree(scan.cpu().numpy())
    surface = _surface_indices(body_model)[::max(1, vertex_stride)]
    skin = Skinner(body_model, surface, device=dev)
    best = params.detach()
    rep = lambda t, b: t.expand(b, -1)

    def posed(pose: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            b = len(pose)
            return skin(rep(best.betas, b), pose, rep(best.global_orient, b), rep(best.transl, b),
                        rep(best.scale, b))[0]

    def whole(verts: torch.Tensor) -> float:  # the body's truncated Chamfer, for the record
        v = verts[0].cpu().numpy()
        parts = []
        if direction in ("both", "model_to_scan"):
            parts.append(np.minimum(tree.query(v)[0], cap).mean())
        if direction in ("both", "scan_to_model"):
            parts.append(np.minimum(cKDTree(v).query(scan.cpu().numpy())[0], cap).mean())
        return float(sum(parts))

    before = whole(posed(best.body_pose))
    moved = []
    for limb in limbs:
        members = limb_vertices(body_model, limb.root, surface)
        rest = np.setdiff1d(np.arange(len(surface)), members)
        current = posed(best.body_pose)[0]
        rest_distance = cKDTree(current[rest].cpu().numpy()).query(scan.cpu().numpy())[0]
        idx = torch.as_tensor(members, device=dev)
        r, m = (limb.root - 1) * 3, (limb.middle - 1) * 3
        axis = np.array(limb.bend_axis) / np.linalg.norm(limb.bend_axis)

        def scored(root: np.ndarray, middle: np.ndarray, pose0: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
            pose = pose0.repeat(len(root) + 1, 1)  # row 0: the pose it starts from
            pose[1:, r:r + 3] = torch.as_tensor(root, dtype=pose.dtype, device=dev)
            pose[1:, m:m + 3] = torch.as_tensor(middle, dtype=pose.dtype, device=dev)
            return pose, limb_score(posed(pose)[:, idx], scan, tree, rest_distance, direction, cap)

        def polished(pose: torch.Tensor) -> tuple[torch.Tensor, float]:
            """Pattern search around one candidate (the grid is ~30 degrees apart and the score is steep)."""
            score = np.inf
            for step in local_steps:
                root = Rotation.from_rotvec(pose[0, r:r + 3].cpu().numpy().astype(np.float64))
                bend = float(pose[0, m:m + 3].cpu().numpy() @ axis)
                turns = [Rotation.from_rotvec(step * e) * root for e in np.vstack([np.eye(3), -np.eye(3)])]
                roots = np.array([t.as_rotvec() for t in turns for _ in range(3)] + [root.as_rotvec()] * 2)
                middles = np.array([axis * (bend + db) for _ in turns for db in (-step, 0.0, step)]
                                   + [axis * (bend - step), axis * (bend + step)])
                poses, scores = scored(roots, middles, pose)
                k = int(np.argmin(scores))
                pose, score = poses[k:k + 1].clone(), float(scores[k])
            return pose, score

        poses, scores = scored(*limb_candidates(_rest_direction(skin, best.betas, limb.root, limb.middle),
                                                axis, directions, bends), best.body_pose)
        start_score = float(scores[0])
        tops = [int(k) for k in np.argsort(scores)[:polish]]
        pose, final = min((polished(poses[k:k + 1].clone()) for k in tops), key=lambda t: t[1])
        gain = np.inf
        if direction in ("both", "scan_to_model"):
            # a limb moves to explain scan points the body leaves unexplained, not merely to sit nearer to the
            # scan: in a single-view scan a limb on the hidden side is far from every point and right there
            explained = limb_score(posed(torch.cat([best.body_pose, pose]))[:, idx], scan, tree, rest_distance,
                                   "scan_to_model", cap)
            gain = float(explained[0] - explained[1])
        if final < start_score - 1e-6 and gain >= min_gain:
            best.body_pose = pose
            moved.append(limb.name)
    after = whole(posed(best.body_pose))
    return best, {"before": before, "after": after, "moved": moved}
