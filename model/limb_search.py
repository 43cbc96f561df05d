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
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.body_model import BodyModel
from model.fitting import BodyParams, Skinner, _surface_indices
from model.nearest import PointTree
from model.synthetic import _ELBOW_AXIS, STRAIGHT_ELBOW
from model.views import sphere_directions


@dataclass(frozen=True)
class Limb:
    name: str
    root: int  # SMPL joint (1..23) whose rotation points the limb: shoulder or hip
    middle: int  # the joint it bends at: elbow or knee
    bend_axis: tuple[float, float, float]  # the middle joint's flexion axis in its own frame (rest pose)
    bends: tuple[float, ...]  # flexions (radians about bend_axis) the search tries at the middle joint


# SMPL joints: 1/2 hips, 4/5 knees, 16/17 shoulders, 18/19 elbows. The knee flexes about +x; the elbow about
# the axis that swings the forearm forward from the rest A pose (``_ELBOW_AXIS``, keyed by body_pose row).
# The rest knee is straight; the rest elbow is bent 43 degrees, so the arms also try it straight
# (``STRAIGHT_ELBOW``): an arm raised straight up is otherwise never a candidate (realval shape 36).
BENDS = (0.0, 1.0, 2.0)  # radians at the middle joint
ARM_BENDS = (STRAIGHT_ELBOW,) + BENDS
LIMBS = (
    Limb("left_leg", 1, 4, (1.0, 0.0, 0.0), BENDS),
    Limb("right_leg", 2, 5, (1.0, 0.0, 0.0), BENDS),
    Limb("left_arm", 16, 18, tuple(float(x) for x in _ELBOW_AXIS[17]), ARM_BENDS),
    Limb("right_arm", 17, 19, tuple(float(x) for x in _ELBOW_AXIS[18]), ARM_BENDS),
)
TWISTS = (0.0, np.pi / 2, np.pi, -np.pi / 2)  # about the bone, for the candidates aimed at the scan
# SMPL joints of the legs and of the arms, (left, right): hips, knees, ankles, feet; collars, shoulders, elbows,
# wrists, hands.
LEG_PAIRS = ((1, 2), (4, 5), (7, 8), (10, 11))
ARM_PAIRS = ((13, 14), (16, 17), (18, 19), (20, 21), (22, 23))


def sides_exchanged(body_pose: torch.Tensor, pairs: tuple[tuple[int, int], ...]) -> torch.Tensor:
    """(B, 69) -> (B, 69): for each (left, right) SMPL joint pair of ``pairs``, each joint takes the other's
    rotation mirrored across the body's sagittal plane (axis-angle (x, y, z) -> (x, -y, -z); SMPL's rest joint
    frames are mirror-symmetric). Twice is no change."""
    src = body_pose.reshape(len(body_pose), 23, 3)
    pose = src.clone()
    sign = torch.tensor([1.0, -1.0, -1.0], dtype=pose.dtype, device=pose.device)
    for left, right in pairs:
        pose[:, left - 1], pose[:, right - 1] = src[:, right - 1] * sign, src[:, left - 1] * sign
    return pose.reshape(len(body_pose), 69)


def legs_exchanged(body_pose: torch.Tensor) -> torch.Tensor:
    """(B, 69) -> (B, 69): each leg takes the other's joint rotations mirrored (``sides_exchanged``).

    Legs spread in one plane (a leap, a stride, a lunge) show a scan nearly the same shape whichever leg is
    forward: only the crotch tells, so a search that places one leg at a time (``search_limbs``) can put each
    on the other's points (realval 32, a leap: 19.8 cm per shape, 3.9 with its legs exchanged). Legs held
    symmetrically are unchanged by this."""
    return sides_exchanged(body_pose, LEG_PAIRS)


def arms_exchanged(body_pose: torch.Tensor) -> torch.Tensor:
    """(B, 69) -> (B, 69): each arm takes the other's joint rotations mirrored (``sides_exchanged``).

    Arms crossed or held together in front of the body (a guard, a fist at the face, arms folded) leave which
    arm is which to a few points where they meet, and the limb search places one arm at a time, as with legs
    spread in one plane."""
    return sides_exchanged(body_pose, ARM_PAIRS)


def _aim(d0: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The rotation vector of the smallest turn taking unit ``d0`` (3,) onto unit ``d`` (3,)."""
    axis = np.cross(d0, d)
    s, c = np.linalg.norm(axis), float(np.dot(d0, d))
    if s < 1e-8:  # parallel (no turn) or opposite (half a turn about any perpendicular)
        perp = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 0.0, 1.0])
        return np.zeros(3) if c > 0 else np.pi * perp / np.linalg.norm(perp)
    return axis / s * np.arctan2(s, c)


def _with_bends(roots: np.ndarray, bend_axis: np.ndarray, bends: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    axis = np.asarray(bend_axis, np.float64) / np.linalg.norm(bend_axis)
    root = np.repeat(np.asarray(roots).reshape(-1, 3), len(bends), axis=0)
    middle = np.tile(np.array([axis * b for b in bends]), (len(roots), 1))
    return root, middle


def limb_candidates(rest_direction: np.ndarray, bend_axis: np.ndarray, directions: int = 32,
                    bends: tuple[float, ...] = BENDS) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vectors for a limb's root joint (C, 3) and middle joint (C, 3): every one of ``directions``
    directions (relative to the parent's frame) for the bone whose rest direction is ``rest_direction`` (3,),
    no twist, times every bend angle about ``bend_axis`` (3,). C = directions x len(bends)."""
    d0 = np.asarray(rest_direction, np.float64)
    d0 = d0 / np.linalg.norm(d0)
    return _with_bends(np.array([_aim(d0, d) for d in sphere_directions(directions)]), bend_axis, bends)


def aimed_candidates(rest_direction: np.ndarray, bend_axis: np.ndarray, targets: np.ndarray,
                     bends: tuple[float, ...] = BENDS, twists: tuple[float, ...] = TWISTS
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Like ``limb_candidates`` for the bone pointed along each unit ``targets`` (E, 3) (parent's frame), each
    also twisted about its own axis by every angle of ``twists``: the rest limb is not straight (the elbow and
    knee are a little bent), so where the rest of it goes depends on the twist. C = E x twists x bends."""
    d0 = np.asarray(rest_direction, np.float64)
    d0 = d0 / np.linalg.norm(d0)
    roots = [(Rotation.from_rotvec(t * d) * Rotation.from_rotvec(_aim(d0, d))).as_rotvec()
             for d in np.asarray(targets, np.float64).reshape(-1, 3) for t in twists]
    return _with_bends(np.array(roots).reshape(-1, 3), bend_axis, bends)


def twisted_candidates(root_rotvec: np.ndarray, rest_direction: np.ndarray, bend_axis: np.ndarray,
                       bends: tuple[float, ...], twists: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """The limb's bone where it is (root rotation ``root_rotvec`` (3,), parent's frame), twisted about itself
    by ``twists`` angles around the full turn, times every bend: the plane the middle joint bends in turns with
    the twist, so these swing the forearm (shin) round the upper arm (thigh) where it is. C = twists x bends."""
    root = Rotation.from_rotvec(np.asarray(root_rotvec, np.float64))
    d = root.apply(np.asarray(rest_direction, np.float64) / np.linalg.norm(rest_direction))
    roots = [(Rotation.from_rotvec(t * d) * root).as_rotvec() for t in np.arange(twists) * 2 * np.pi / twists]
    return _with_bends(np.array(roots), bend_axis, bends)


def directions_to_unexplained(root: np.ndarray, reach: float, scan: np.ndarray, rest_distance: np.ndarray,
                              count: int = 3, unexplained: float = 0.08, min_points: int = 10,
                              link: float = 0.05) -> np.ndarray:
    """(E <= count, 3) unit directions from a limb's root joint ``root`` (3,) to the scan points (N, 3) that
    the rest of the body leaves unexplained (``rest_distance`` (N,) > ``unexplained`` metres) within
    ``reach`` of it. Those points are split into pieces (points within ``link`` of each other are one piece);
    each piece of ``min_points`` or more, largest first, gives its mean direction weighted by that distance
    (the farthest points are the surest limb); the directions farthest from those chosen (greedy) fill the
    rest. Empty when fewer than ``min_points`` such points.

    The grid of ``limb_candidates`` is ~30 degrees apart, and a straight arm 12 degrees off its scan scores
    worse than one laid along the torso; these point the bone at what the scan has there. One mean over all
    the open points points at none of them when the scan has two limbs open (realval shape 36: an arm raised
    straight up and the other forearm held out), hence the pieces."""
    offsets = np.asarray(scan, np.float64) - np.asarray(root, np.float64)
    dist = np.linalg.norm(offsets, axis=1)
    pick = (np.asarray(rest_distance) > unexplained) & (dist < reach) & (dist > 1e-6)
    if pick.sum() < min_points:
        return np.zeros((0, 3))
    dirs = offsets[pick] / dist[pick, None]
    weight = np.asarray(rest_distance)[pick]
    pairs = cKDTree(np.asarray(scan, np.float64)[pick]).query_pairs(link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(dirs), len(dirs)))
    _, piece = connected_components(graph, directed=False)
    sizes = np.bincount(piece)
    chosen = []
    for p in np.argsort(-sizes, kind="stable")[:count]:
        if sizes[p] < min_points:
            break
        mean = (dirs[piece == p] * weight[piece == p, None]).sum(0)
        if np.linalg.norm(mean) > 1e-6:
            chosen.append(mean / np.linalg.norm(mean))
    if not chosen:
        chosen = [dirs[0]]
    while len(chosen) < min(count, len(dirs)):
        gap = (dirs @ np.array(chosen).T).max(1)  # cosine to the nearest chosen direction
        chosen.append(dirs[int(np.argmin(gap))])
    return np.array(chosen)


def parent_rotation(parents: np.ndarray, global_orient: np.ndarray, body_pose: np.ndarray,
                    joint: int) -> Rotation:
    """The world rotation of ``joint``'s parent: the product of the rotations (``global_orient`` (3,), then
    ``body_pose`` (69,), rotation vectors) along the kinematic chain from the root."""
    rotvecs = np.concatenate([np.asarray(global_orient, np.float64).reshape(1, 3),
                              np.asarray(body_pose, np.float64).reshape(-1, 3)])
    chain = []
    j = int(parents[joint])
    while j >= 0:
        chain.append(j)
        j = int(parents[j])
    rot = Rotation.identity()
    for j in reversed(chain):
        rot = rot * Rotation.from_rotvec(rotvecs[j])
    return rot


def distinct_best(scores: np.ndarray, roots: np.ndarray, count: int, min_separation: float) -> np.ndarray:
    """Indices of up to ``count`` of the lowest ``scores`` (C,) whose root rotations ``roots`` (C, 3) turn the
    limb at least ``min_separation`` radians apart from each other (greedy, best first).

    The plain best few are often one pose at three bends, or neighbours on the sphere: an arm laid along the
    torso scores well on the scan it lies on, and the raised arm the scan has, a worse cell of the grid
    away, would never be polished (a synthetic body with one arm straight up)."""
    picked: list[int] = []
    for k in np.argsort(scores, kind="stable"):
        rot = Rotation.from_rotvec(roots[k])
        if all((rot.inv() * Rotation.from_rotvec(roots[j])).magnitude() >= min_separation for j in picked):
            picked.append(int(k))
            if len(picked) == count:
                break
    return np.array(picked, dtype=np.int64)


def limb_score(limb_verts: torch.Tensor, scan: torch.Tensor, scan_tree: PointTree, rest_distance: np.ndarray,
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
            d = PointTree(verts[i]).query(pts, upper_bound=cap)[0] if len(pts) else np.zeros(0)
            out[i] += (np.minimum(d, base[far]).sum() + base[~far].sum()) / len(base)
    return out


def most_gain(scan: np.ndarray, rest_distance: np.ndarray, limb: np.ndarray, root: np.ndarray,
              middle: np.ndarray, cap: float, settled: float = 0.03, margin: float = 0.02) -> float:
    """An upper bound (metres) on how much any placement of one limb can lower the mean truncated scan ->
    body distance (``rest_distance`` (N,) to the rest of the body, ``limb`` (K, 3) the limb's vertices as
    posed now) below ``settled``: the search is for limbs the scan has somewhere else, and distances under a
    few centimetres are the Chamfer refinement's to lower. Every vertex of the limb stays within ``extent`` =
    |middle - root| + |vertex - middle| of the root joint however the root and middle joints turn
    (``margin`` for the blend of the skinning weights), so a scan point (N, 3) at distance r from the root
    can come no nearer to it than r - extent.

    On a scan the body already lies on (most scans, once the arms are restarted) no limb can gain, and its
    search (a third of the refinement stage's time, realval profile) is skipped."""
    extent = np.linalg.norm(middle - root) + np.linalg.norm(limb - middle, axis=1).max() + margin
    now = np.minimum(np.minimum(rest_distance, PointTree(limb).query(scan)[0]), cap)
    floor = np.maximum(np.linalg.norm(scan - root, axis=1) - extent, settled)
    return float(np.maximum(now - floor, 0.0).sum() / len(scan))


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
                 limbs: tuple[Limb, ...] = LIMBS, directions: int = 48, bends: tuple[float, ...] | None = None,
                 vertex_stride: int = 4, max_scan_points: int = 2000, cap: float = 0.3,
                 local_steps: tuple[float, ...] = (0.25, 0.12, 0.06), polish: int = 4,
                 min_separation: float = 0.6, min_gain: float = 0.002, open_distance: float = 0.03,
                 twists: int = 0, seed: int = 0) -> tuple[BodyParams, dict]:
    """Greedy discrete search: for each limb in turn, the root/middle joint rotations under which the limb
    best explains the scan (N, 3), metres (``limb_score``; the limb's own term is measured against the scan
    points more than ``open_distance`` from the rest of the body). Candidates: the current ones, the grid
    (``limb_candidates``, at each of the limb's ``bends`` unless ``bends`` is given) and the bone aimed at the
    scan points the rest of the body leaves unexplained
    (``directions_to_unexplained``, ``aimed_candidates``), and with ``twists`` the bone where it is, twisted about
    itself that many ways (``twisted_candidates``; the best twist at each bend is polished). The ``polish`` best whose root rotations are at
    least ``min_separation`` radians apart (``distinct_best``) and the best of each aimed direction are
    polished by a pattern search; the best of those that lower the mean scan -> body distance by
    ``min_gain`` metres or more (where the direction uses it) is kept; a limb that cannot gain that much
    (``most_gain``) is not searched. Returns (params, info) with the score before and after, the limbs
    searched and the limbs that moved. Global orientation, shape and the other joints stay."""
    dev = params.device
    rng = np.random.default_rng(seed)
    scan = scan_points.detach().to(dev)
    if len(scan) > max_scan_points:
        scan = scan[torch.as_tensor(np.sort(rng.choice(len(scan), max_scan_points, replace=False)), device=dev)]
    tree = PointTree(scan.cpu().numpy())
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
            parts.append(np.minimum(PointTree(v).query(scan.cpu().numpy())[0], cap).mean())
        return float(sum(parts))

    before = whole(posed(best.body_pose))
    parents = body_model.smpl.parents.detach().cpu().numpy()
    moved, searched = [], []
    for limb in limbs:
        members = limb_vertices(body_model, limb.root, surface)
        rest = np.setdiff1d(np.arange(len(surface)), members)
        current = posed(best.body_pose)[0]
        rest_distance = PointTree(current[rest].cpu().numpy()).query(scan.cpu().numpy())[0]
        # the limb is scored against the scan the rest of the body leaves open: an arm laid along the torso
        # lies on scan points too, but on points the torso already explains (an arm raised in the scan)
        open_points = scan.cpu().numpy()[rest_distance > open_distance]
        open_tree = PointTree(open_points) if len(open_points) >= 10 else tree
        idx = torch.as_tensor(members, device=dev)
        r, m = (limb.root - 1) * 3, (limb.middle - 1) * 3
        axis = np.array(limb.bend_axis) / np.linalg.norm(limb.bend_axis)

        def scored(root: np.ndarray, middle: np.ndarray, pose0: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
            pose = pose0.repeat(len(root) + 1, 1)  # row 0: the pose it starts from
            pose[1:, r:r + 3] = torch.as_tensor(root, dtype=pose.dtype, device=dev)
            pose[1:, m:m + 3] = torch.as_tensor(middle, dtype=pose.dtype, device=dev)
            return pose, limb_score(posed(pose)[:, idx], scan, open_tree, rest_distance, direction, cap)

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

        with torch.no_grad():
            joints = skin(best.betas, best.body_pose, best.global_orient, best.transl, best.scale)[1][0]
        joints = joints.cpu().numpy().astype(np.float64)
        end = int(np.flatnonzero(parents == limb.middle)[0])  # the wrist or the ankle
        reach = 1.15 * (np.linalg.norm(joints[limb.middle] - joints[limb.root])
                        + np.linalg.norm(joints[end] - joints[limb.middle]))
        if direction in ("both", "scan_to_model") and most_gain(
                scan.cpu().numpy(), rest_distance, current[idx].cpu().numpy(), joints[limb.root],
                joints[limb.middle], cap) < min_gain:
            continue  # no placement of this limb can explain min_gain more of the scan: skip its search
        searched.append(limb.name)
        seen = directions_to_unexplained(joints[limb.root], reach, scan.cpu().numpy(), rest_distance)
        to_parent = parent_rotation(parents, best.global_orient[0].cpu().numpy(), best.body_pose[0].cpu().numpy(),
                                    limb.root).inv()
        rest_dir = _rest_direction(skin, best.betas, limb.root, limb.middle)
        limb_bends = limb.bends if bends is None else bends
        grid_root, grid_middle = limb_candidates(rest_dir, axis, directions, limb_bends)
        aimed_root, aimed_middle = aimed_candidates(rest_dir, axis, to_parent.apply(seen), limb_bends) if len(seen) \
            else (np.zeros((0, 3)), np.zeros((0, 3)))
        twist_root, twist_middle = twisted_candidates(best.body_pose[0, r:r + 3].cpu().numpy(), rest_dir, axis,
                                                      limb_bends, twists) if twists else (np.zeros((0, 3)),) * 2
        root_rv = np.concatenate([grid_root, twist_root, aimed_root])
        middle_rv = np.concatenate([grid_middle, twist_middle, aimed_middle])
        poses, scores = scored(root_rv, middle_rv, best.body_pose)
        start_score = float(scores[0])
        tops = distinct_best(scores[1:], root_rv, polish, min_separation) + 1  # row 0 of poses is the start
        # the best twist and bend of each direction towards the scan's unexplained points is polished too,
        # however it ranks: a limb there is what the scan shows
        per_aim = len(TWISTS) * len(limb_bends)
        first_aimed = 1 + len(grid_root) + len(twist_root)
        aimed = scores[first_aimed:].reshape(-1, per_aim)
        tops = np.union1d(tops, first_aimed + np.arange(len(aimed)) * per_aim + aimed.argmin(1))
        # and, at each bend, the best twist of the bone where it is
        if twists:
            twisted = scores[1 + len(grid_root):first_aimed].reshape(-1, len(limb_bends))
            tops = np.union1d(tops, 1 + len(grid_root) + twisted.argmin(0) * len(limb_bends)
                              + np.arange(len(limb_bends)))

        def gain(pose: torch.Tensor) -> float:
            # a limb moves to explain scan points the body leaves unexplained, not merely to sit nearer to the
            # scan: in a single-view scan a limb on the hidden side is far from every point and right there,
            # and an arm laid along the torso lies on the scan but leaves the scan's raised arm unexplained
            if direction not in ("both", "scan_to_model"):
                return np.inf
            explained = limb_score(posed(torch.cat([best.body_pose, pose]))[:, idx], scan, tree, rest_distance,
                                   "scan_to_model", cap)
            return float(explained[0] - explained[1])

        found = [(final, pose) for pose, final in (polished(poses[k:k + 1].clone()) for k in tops)
                 if final < start_score - 1e-6 and gain(pose) >= min_gain]
        if found:
            best.body_pose = min(found, key=lambda t: t[0])[1]
            moved.append(limb.name)
    after = whole(posed(best.body_pose))
    return best, {"before": before, "after": after, "moved": moved, "searched": searched}
