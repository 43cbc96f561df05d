"""Synthetic training and evaluation data: bodies from the body model, turned into scans.

Shapes: betas of Anny phenotype samples (stored with the body model), mixed pairwise and jittered; the first
``TRAIN_SHAPES`` samples feed training, the rest the held-out set, so the two never share an identity.
Poses: an anatomically bounded sampler (per-joint ranges) mixed with key poses (standing, walking, sitting,
crouching, arms raised, bending), any rotation about +Y.
Scans: points sampled on the posed surface, with noise, and optionally single-view partiality, clutter and
cloth-like offsets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from model.body_model import NUM_BODY_POSE, BodyModel, read_smpl_arrays, DEFAULT_BODY_MODEL
from model.views import visible_mask

TRAIN_SHAPES = 448  # of the 512 phenotype samples; the last 64 are held out
EVAL_SEED = 12345

# Per-joint (x, y, z) rotation-vector bounds in radians for the 23 body joints, in the model frame
# (Y up, facing +Z, +X on the body's left). x flexes legs and spine, z abducts, y twists.
_B = {
    "hip_l": ((-1.7, 0.5), (-0.5, 0.5), (-0.3, 0.9)), "hip_r": ((-1.7, 0.5), (-0.5, 0.5), (-0.9, 0.3)),
    "spine1": ((-0.3, 0.6), (-0.4, 0.4), (-0.3, 0.3)),
    "knee": ((0.0, 2.2), (-0.1, 0.1), (-0.1, 0.1)),
    "spine2": ((-0.2, 0.4), (-0.3, 0.3), (-0.2, 0.2)),
    "ankle": ((-0.5, 0.6), (-0.3, 0.3), (-0.3, 0.3)),
    "spine3": ((-0.2, 0.4), (-0.3, 0.3), (-0.2, 0.2)),
    "foot": ((-0.3, 0.3), (-0.1, 0.1), (-0.1, 0.1)),
    "neck": ((-0.4, 0.6), (-0.6, 0.6), (-0.3, 0.3)),
    "collar_l": ((-0.2, 0.2), (-0.2, 0.2), (-0.1, 0.4)), "collar_r": ((-0.2, 0.2), (-0.2, 0.2), (-0.4, 0.1)),
    "head": ((-0.3, 0.4), (-0.5, 0.5), (-0.2, 0.2)),
    "shoulder_l": ((-1.4, 0.8), (-0.8, 0.8), (-0.8, 1.8)), "shoulder_r": ((-1.4, 0.8), (-0.8, 0.8), (-1.8, 0.8)),
    "elbow": ((-0.2, 0.2), (-0.3, 0.3), (-0.2, 0.2)),  # plus a flexion about the arm's own axis, below
    "wrist": ((-0.5, 0.5), (-0.4, 0.4), (-0.5, 0.5)),
    "hand": ((-0.2, 0.2), (-0.2, 0.2), (-0.2, 0.2)),
}
_JOINT_BOUNDS = [  # SMPL joints 1..23
    _B["hip_l"], _B["hip_r"], _B["spine1"], _B["knee"], _B["knee"], _B["spine2"], _B["ankle"], _B["ankle"],
    _B["spine3"], _B["foot"], _B["foot"], _B["neck"], _B["collar_l"], _B["collar_r"], _B["head"],
    _B["shoulder_l"], _B["shoulder_r"], _B["elbow"], _B["elbow"], _B["wrist"], _B["wrist"], _B["hand"], _B["hand"],
]
POSE_LOW = np.array([[b[0] for b in j] for j in _JOINT_BOUNDS]).reshape(-1)
POSE_HIGH = np.array([[b[1] for b in j] for j in _JOINT_BOUNDS]).reshape(-1)
# Elbow flexion axes: the forearm, hanging down and out in the rest pose, swings forward (+Z).
_ELBOW_AXIS = {17: np.array([-1.0, -1.0, 0.0]) / np.sqrt(2), 18: np.array([-1.0, 1.0, 0.0]) / np.sqrt(2)}
# The rest pose's elbow is already bent (43 degrees between upper arm and forearm); this flexion about
# ``_ELBOW_AXIS`` straightens it (~1 degree left). Real people hold their arms straight (T and A poses, an arm
# raised straight up: realval shape 36), so the fit's prior and the limb search reach it (session 16).
STRAIGHT_ELBOW = -0.75


def _pose(**joints) -> np.ndarray:
    """A (69,) body pose from {joint_index (1..23): rotation vector}."""
    pose = np.zeros((23, 3))
    for name, vec in joints.items():
        pose[int(name[1:]) - 1] = vec
    return pose.reshape(-1)


def _elbow(j: int, angle: float) -> np.ndarray:
    return _ELBOW_AXIS[j - 1] * angle


KEY_POSES = {
    "standing": _pose(),
    "walking": _pose(j1=[-0.5, 0, 0], j2=[0.35, 0, 0], j4=[0.5, 0, 0], j5=[0.2, 0, 0],
                     j16=[0.4, 0, 0.2], j17=[-0.4, 0, -0.2], j18=_elbow(18, 0.4), j19=_elbow(19, 0.4)),
    "sitting": _pose(j1=[-1.5, 0, 0.1], j2=[-1.5, 0, -0.1], j4=[1.5, 0, 0], j5=[1.5, 0, 0],
                     j18=_elbow(18, 1.0), j19=_elbow(19, 1.0)),
    "crouching": _pose(j1=[-1.6, 0, 0.3], j2=[-1.6, 0, -0.3], j4=[2.1, 0, 0], j5=[2.1, 0, 0],
                       j7=[0.5, 0, 0], j8=[0.5, 0, 0], j3=[0.4, 0, 0], j16=[-0.6, 0, 0], j17=[-0.6, 0, 0]),
    "arms_raised": _pose(j16=[0, 0, 1.7], j17=[0, 0, -1.7], j13=[0, 0, 0.3], j14=[0, 0, -0.3]),
    "t_pose": _pose(j16=[0, 0, 0.8], j17=[0, 0, -0.8]),
    "bending": _pose(j1=[-0.6, 0, 0], j2=[-0.6, 0, 0], j3=[0.5, 0, 0], j6=[0.3, 0, 0], j9=[0.2, 0, 0],
                     j16=[-0.6, 0, 0], j17=[-0.6, 0, 0]),
    # What capture rigs and real collections see (measured gap on real shapes, issue 7): arms along the body,
    # one arm up, reaching, wide stances, lunges, kneeling, kicking, sitting on the floor, throwing.
    "arms_down": _pose(j16=[0, 0, -0.7], j17=[0, 0, 0.7]),
    "a_pose_wide": _pose(j16=[0, 0, 0.4], j17=[0, 0, -0.4], j1=[0, 0, 0.15], j2=[0, 0, -0.15]),
    "one_arm_up": _pose(j16=[0, 0, 1.7], j17=[0, 0, -0.3], j13=[0, 0, 0.3]),
    "reaching": _pose(j16=[-1.3, 0, 0.3], j17=[-1.3, 0, -0.3], j3=[0.2, 0, 0]),
    "wide_stance": _pose(j1=[0, 0, 0.5], j2=[0, 0, -0.5], j16=[0, 0, 0.3], j17=[0, 0, -0.3]),
    "star": _pose(j1=[0, 0, 0.6], j2=[0, 0, -0.6], j16=[0, 0, 1.3], j17=[0, 0, -1.3]),
    "lunge": _pose(j1=[-1.1, 0, 0.1], j4=[1.2, 0, 0], j2=[0.4, 0, -0.1], j5=[0.4, 0, 0], j16=[0, 0, 0.6],
                   j17=[0, 0, -0.6]),
    "kneeling": _pose(j1=[-0.1, 0, 0.1], j4=[2.0, 0, 0], j2=[-1.5, 0, -0.1], j5=[1.6, 0, 0], j7=[0.4, 0, 0]),
    "kick": _pose(j1=[-1.5, 0, 0.1], j4=[0.3, 0, 0], j16=[0, 0, 0.9], j17=[-0.5, 0, -0.6], j3=[-0.2, 0, 0]),
    "sitting_floor": _pose(j1=[-1.6, 0, 0.4], j2=[-1.6, 0, -0.4], j4=[1.0, 0, 0], j5=[1.0, 0, 0],
                           j16=[-0.8, 0, 0.2], j17=[-0.8, 0, -0.2], j3=[0.3, 0, 0]),
    "throwing": _pose(j16=[-0.4, 0.3, 1.4], j17=[-1.0, 0, -0.4], j3=[0, 0.4, 0], j6=[0, 0.2, 0],
                      j1=[-0.4, 0, 0.2], j2=[0.3, 0, -0.2], j4=[0.5, 0, 0]),
}

# Training-only key poses (``sample_poses(train_extras=True)``), added after the realval failures of session 12
# (a leap, a bent-over kick, sitting on the floor leaning back, arms overhead); kept out of KEY_POSES so the
# held-out sets and the pose prior's samples stay as they were.
TRAIN_EXTRA_POSES = {
    "leap": _pose(j1=[-1.5, 0, 0.2], j2=[0.5, 0, -0.1], j4=[0.3, 0, 0], j5=[0.8, 0, 0], j16=[-0.3, 0, 1.5],
                  j17=[-0.3, 0, -1.5], j3=[-0.2, 0, 0]),
    "bent_over": _pose(j1=[-1.2, 0, 0.1], j2=[-1.2, 0, -0.1], j3=[0.6, 0, 0], j6=[0.4, 0, 0], j9=[0.4, 0, 0],
                       j12=[0.3, 0, 0], j16=[-0.8, 0, 0.2], j17=[-0.8, 0, -0.2]),
    "bent_over_kick": _pose(j1=[-1.0, 0, 0.1], j2=[0.5, 0, -0.1], j5=[1.2, 0, 0], j3=[0.6, 0, 0], j6=[0.3, 0, 0],
                            j16=[-1.0, 0, 0.4], j17=[-1.0, 0, -0.4]),
    "floor_lean_back": _pose(j1=[-1.6, 0, 0.2], j2=[-1.6, 0, -0.2], j4=[0.2, 0, 0], j5=[0.2, 0, 0],
                             j16=[0.7, 0, 0.4], j17=[0.7, 0, -0.4], j3=[-0.2, 0, 0]),
    "arms_overhead": _pose(j16=[0, 0, 1.8], j17=[0, 0, -1.8], j13=[0, 0, 0.4], j14=[0, 0, -0.4]),
    # Session 16: no key pose above had an arm straight up (at most 66 deg above horizontal) or a hand within
    # 37 cm of the head, and on realval the field takes such a hand for the head (shapes 10, 36, 39). An arm
    # points straight up by flexion and abduction together (85 deg here), within the joint bounds.
    "arm_straight_up": _pose(j16=[-1.1, 0.1, 1.65], j13=[0, 0, 0.3], j17=[0, 0, -0.3]),
    "arms_straight_up": _pose(j16=[-1.1, 0.1, 1.65], j17=[-1.1, -0.1, -1.65], j13=[0, 0, 0.3], j14=[0, 0, -0.3]),
    "fist_above_head": _pose(j16=[-1.0, 0, 1.6], j13=[0, 0, 0.3], j18=_elbow(18, 1.0), j17=[0, 0, -0.5]),
    "hand_beside_head": _pose(j16=[-0.5, 0, 1.3], j18=_elbow(18, 1.8), j1=[-0.3, 0, 0.1], j4=[0.4, 0, 0]),
    "hands_on_head": _pose(j16=[-0.2, 0, 1.6], j17=[-0.2, 0, -1.6], j13=[0, 0, 0.3], j14=[0, 0, -0.3],
                           j18=_elbow(18, 2.0), j19=_elbow(19, 2.0)),
    # Session 18: on realval the field votes no template point onto a shin lying on the floor behind a kneeling
    # person, nor onto folded legs; KEY_POSES had one kneeling pose (its shin rising off the floor) and no hands
    # held before the chest. These are ground-level poses capture rigs see (issue 7's list), within the joint
    # bounds. Kneeling: the thigh upright and the knee bent 1.6 rad lay the shin flat behind, the ankle extended
    # lays the foot flat too. The shoulders' twist about the upper arm (a rotation vector along its rest
    # direction, (1, -1, 0) on the left) brings the forearms together in front of the chest.
    "kneeling_both": _pose(j1=[0.0, 0, 0.1], j2=[0.0, 0, -0.1], j4=[1.6, 0, 0], j5=[1.6, 0, 0], j7=[0.6, 0, 0],
                           j8=[0.6, 0, 0]),
    "kneeling_low": _pose(j1=[-0.9, 0, 0.1], j2=[-0.9, 0, -0.1], j4=[2.2, 0, 0], j5=[2.2, 0, 0], j7=[0.6, 0, 0],
                          j8=[0.6, 0, 0], j3=[0.2, 0, 0]),
    "kneeling_reach": _pose(j1=[0.0, 0, 0.1], j4=[1.6, 0, 0], j7=[0.6, 0, 0], j2=[-1.5, 0, -0.1], j5=[1.6, 0, 0],
                            j16=[-1.3, 0, 0.3], j17=[0, 0, -1.2]),
    "hugging_knees": _pose(j1=[-1.7, 0, 0.15], j2=[-1.7, 0, -0.15], j4=[2.2, 0, 0], j5=[2.2, 0, 0], j3=[0.4, 0, 0],
                           j6=[0.2, 0, 0], j16=[-1.0, 0, 0.2], j17=[-1.0, 0, -0.2]),
    "legs_crossed": _pose(j1=[-1.4, 0.5, 0.9], j2=[-1.4, -0.5, -0.9], j4=[2.2, 0, 0], j5=[2.2, 0, 0]),
    "hands_at_chest": _pose(j16=[0.28, -0.78, -0.6], j17=[0.28, 0.78, 0.6], j18=_elbow(18, 1.8),
                            j19=_elbow(19, 1.8)),
}

# Left/right joint pairs (SMPL indices 1..23) for mirroring a pose across the body's sagittal plane.
_MIRROR_PAIRS = [(1, 2), (4, 5), (7, 8), (10, 11), (13, 14), (16, 17), (18, 19), (20, 21), (22, 23)]


def mirror_pose(pose: np.ndarray) -> np.ndarray:
    """The (69,) pose mirrored left <-> right: the joints of each pair swap, and a rotation vector (x, y, z)
    becomes (x, -y, -z) (reflection across the body's x = 0 plane)."""
    p = np.asarray(pose, dtype=np.float64).reshape(23, 3).copy()
    for a, b in _MIRROR_PAIRS:
        p[[a - 1, b - 1]] = p[[b - 1, a - 1]]
    p[:, 1:] *= -1
    return p.reshape(-1)


def sample_poses(n: int, rng: np.random.Generator, train_extras: bool = False) -> np.ndarray:
    """(n, 69) body poses: 45% key poses with jitter, 20% blends of two key poses, 35% uniform within the
    anatomical bounds (shrunk); half of them mirrored left <-> right, so asymmetric key poses come both ways.
    ``train_extras`` adds ``TRAIN_EXTRA_POSES`` to the key poses and lets the elbows straighten (flexion from
    ``STRAIGHT_ELBOW``, not from the rest pose's 43-degree bend) (training data only; the same draws, so the
    held-out sets stay as they were)."""
    keys = np.stack(list(KEY_POSES.values()) + (list(TRAIN_EXTRA_POSES.values()) if train_extras else []))
    poses = np.empty((n, NUM_BODY_POSE))
    for i in range(n):
        uniform = rng.uniform(POSE_LOW, POSE_HIGH)
        r = rng.random()
        if r < 0.65:
            base = keys[rng.integers(len(keys))]
            if r >= 0.45:
                base = base + rng.uniform(0, 1) * (keys[rng.integers(len(keys))] - base)
            pose = base + rng.uniform(0.0, 0.35) * (uniform - base) * rng.uniform(0, 1, NUM_BODY_POSE)
        else:
            pose = uniform * rng.uniform(0.3, 0.9)
        if rng.random() < 0.5:
            pose = mirror_pose(pose)
        pose = np.clip(pose, POSE_LOW, POSE_HIGH)
        for j in (18, 19):  # elbow flexion about the forearm's swing axis (outside the per-axis box)
            pose[(j - 1) * 3:j * 3] += _elbow(j, rng.uniform(STRAIGHT_ELBOW if train_extras else 0.0, 2.0))
        poses[i] = pose
    return poses


def sample_betas(n: int, rng: np.random.Generator, split: str = "train") -> np.ndarray:
    """(n, 10) betas from Anny phenotype samples of one split, mixed pairwise and jittered."""
    pool = read_smpl_arrays(DEFAULT_BODY_MODEL)["sample_betas"]
    pool = pool[:TRAIN_SHAPES] if split == "train" else pool[TRAIN_SHAPES:]
    a, b = pool[rng.integers(len(pool), size=n)], pool[rng.integers(len(pool), size=n)]
    mix = rng.uniform(0.0, 1.0, size=(n, 1)) if split == "train" else np.zeros((n, 1))
    return (a + mix * (b - a) + 0.05 * rng.standard_normal(a.shape)).astype(np.float32)


def yaw_matrix(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclass
class SyntheticBody:
    betas: np.ndarray  # (10,)
    body_pose: np.ndarray  # (69,)
    global_orient: np.ndarray  # (3,) the yaw, as a rotation vector about +Y
    vertices: np.ndarray  # (V, 3) posed mesh, metres
    faces: np.ndarray  # (F, 3)


def tilted_orient(yaw: float, tilt: np.ndarray) -> np.ndarray:
    """(3,) rotation vector of a yaw about +Y applied after a tilt (rotation vector (tx, 0, tz), about the
    horizontal axes of the body's own frame): a person leaning or a scanner not levelled."""
    return (Rotation.from_rotvec([0.0, yaw, 0.0]) * Rotation.from_rotvec(tilt)).as_rotvec()


def make_bodies(body_model: BodyModel, n: int, rng: np.random.Generator, split: str = "train",
                tilt_sd: float = 0.0) -> list[SyntheticBody]:
    """Posed bodies standing on their feet, with a random yaw; with ``tilt_sd`` > 0 (radians), each body is
    also tilted about the horizontal axes by a Gaussian angle of that sd (no random draw when 0, so the
    held-out sets stay the same)."""
    betas = sample_betas(n, rng, split)
    poses = sample_poses(n, rng, train_extras=split == "train")
    yaws = rng.uniform(-np.pi, np.pi, size=n)
    orient = np.zeros((n, 3))
    orient[:, 1] = yaws
    if tilt_sd > 0:
        tilts = rng.normal(0.0, tilt_sd, (n, 2))
        orient = np.stack([tilted_orient(yaws[i], np.array([tilts[i, 0], 0.0, tilts[i, 1]])) for i in range(n)])
    with torch.no_grad():
        out = body_model(torch.as_tensor(betas), torch.as_tensor(poses, dtype=torch.float32),
                         torch.as_tensor(orient, dtype=torch.float32))
    verts = out.vertices.numpy()
    return [SyntheticBody(betas[i], poses[i].astype(np.float32), orient[i].astype(np.float32), verts[i],
                          body_model.faces) for i in range(n)]


def warp_body(body: SyntheticBody, rng: np.random.Generator, proportions: float = 0.06,
              bumps: int = 8, amplitude: float = 0.015) -> SyntheticBody:
    """The same body with other proportions and a different surface: real people are not Anny's shape space.

    Per-axis scales of the body's own frame (log-normal, sd ``proportions``: wider, slimmer, deeper), then a
    smooth displacement field, a sum of ``bumps`` Gaussian blobs (radius 8-25 cm) each moving the surface by a
    random vector (sd ``amplitude`` metres). The field moves the body, so the template targets follow it."""
    v = body.vertices.astype(np.float64)
    yaw = Rotation.from_rotvec(body.global_orient).as_matrix()  # the body's own frame (yaw, and any tilt)
    centre = v.mean(0)
    local = (v - centre) @ yaw  # into the body's own frame (facing +Z)
    local = local * np.exp(rng.normal(0.0, proportions, 3))
    centres = local[rng.integers(len(local), size=bumps)]
    radius = rng.uniform(0.08, 0.25, bumps)
    w = np.exp(-((local[:, None] - centres[None]) ** 2).sum(-1) / (2 * radius ** 2))  # (V, bumps)
    local = local + w @ rng.normal(0.0, amplitude, (bumps, 3))
    warped = local @ yaw.T + centre
    return SyntheticBody(body.betas, body.body_pose, body.global_orient, warped.astype(np.float32), body.faces)


@dataclass
class ScanOptions:
    num_points: int = 6000
    noise: float = 0.003  # metres, Gaussian
    partial: bool = False  # single-view: keep the points a random camera sees (facing it, not hidden)
    clutter: float = 0.0  # fraction of extra clutter points (floor patch and blobs)
    cloth: float = 0.0  # metres, amplitude of smooth outward offsets
    holes: int = 0  # spherical holes (radius 3-10 cm) cut out of the surface, as real scanners leave
    density: float = 0.0  # sd of the log sampling density over the body (0: area-uniform), like mesh vertices


@dataclass
class SyntheticScan:
    points: np.ndarray  # (N, 3)
    vertex_of_point: np.ndarray  # (N,) body vertex nearest to each point, -1 for clutter


def make_scan(body: SyntheticBody, opts: ScanOptions, rng: np.random.Generator) -> SyntheticScan:
    """Points on the body's surface (face-area uniform) with the chosen corruptions."""
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False)
    count = opts.num_points * (3 if opts.partial else 1)
    if opts.density > 0:
        count *= 3
    pts, face_idx = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2**31)))
    if opts.density > 0:
        # Real meshes are denser in some places than others (faces, hands, scanner overlap): keep a third
        # of the points, with a smoothly varying log density of sd ``density``.
        keep = rng.choice(count, count // 3, replace=False, p=_density_weights(pts, opts.density, rng))
        pts, face_idx = pts[keep], face_idx[keep]
    normals = mesh.face_normals[face_idx]
    tri = body.faces[face_idx]
    nearest = tri[np.arange(len(tri)), np.argmin(
        np.linalg.norm(body.vertices[tri] - pts[:, None], axis=2), axis=1)]
    if opts.cloth > 0:
        # Smooth bumps pushed outwards: a few random Gaussian blobs on the body.
        centers = pts[rng.integers(len(pts), size=12)]
        amp = np.exp(-np.linalg.norm(pts[:, None] - centers[None], axis=2) ** 2 / 0.02).sum(1)
        pts = pts + normals * (opts.cloth * np.clip(amp, 0, 1.5))[:, None]
    if opts.partial:
        view = rng.standard_normal(3)
        view[1] *= 0.3
        view /= np.linalg.norm(view)
        # what a depth camera along ``view`` returns: the surface facing it, less what the body hides of it
        # (an arm in front of the chest, the far leg behind the near one), as real single views have it
        keep = normals @ view > 0.1
        keep[keep] = visible_mask(pts[keep].astype(np.float64), view)
        pts, nearest = pts[keep], nearest[keep]
        sel = rng.permutation(len(pts))[:opts.num_points]
        pts, nearest = pts[sel], nearest[sel]
    if opts.holes > 0:
        centres = pts[rng.integers(len(pts), size=opts.holes)]
        radius = rng.uniform(0.03, 0.10, opts.holes)
        keep = (np.linalg.norm(pts[:, None] - centres[None], axis=2) > radius).all(1)
        if keep.sum() > 0.5 * len(pts):
            pts, nearest = pts[keep], nearest[keep]
    pts = pts + rng.normal(0.0, opts.noise, pts.shape)
    if opts.clutter > 0:
        k = int(opts.clutter * len(pts))
        lo, hi = body.vertices.min(0), body.vertices.max(0)
        floor = np.column_stack([rng.uniform(lo[0] - 0.3, hi[0] + 0.3, k // 2), np.full(k // 2, lo[1]),
                                 rng.uniform(lo[2] - 0.3, hi[2] + 0.3, k // 2)])
        blob = rng.normal(0, 0.08, (k - k // 2, 3)) + [hi[0] + 0.15, (lo[1] + hi[1]) / 2, 0.0]
        pts = np.concatenate([pts, floor, blob])
        nearest = np.concatenate([nearest, -np.ones(k, dtype=nearest.dtype)])
    order = rng.permutation(len(pts))
    return SyntheticScan(pts[order].astype(np.float32), nearest[order].astype(np.int64))


def _density_weights(pts: np.ndarray, sd: float, rng: np.random.Generator, blobs: int = 6) -> np.ndarray:
    """(N,) sampling probabilities exp(f) / sum, f a smooth field of ``blobs`` Gaussian blobs (radius
    10-40 cm) scaled to standard deviation ``sd`` over the points."""
    centres = pts[rng.integers(len(pts), size=blobs)]
    radius = rng.uniform(0.10, 0.40, blobs)
    field = (np.exp(-((pts[:, None] - centres[None]) ** 2).sum(-1) / (2 * radius ** 2))
             * rng.standard_normal(blobs)).sum(1)
    field = sd * (field - field.mean()) / (field.std() + 1e-9)
    w = np.exp(field - field.max())
    return w / w.sum()


def random_scan_options(rng: np.random.Generator) -> ScanOptions:
    """The corruption mix used in training: mostly clean full scans, some partial, cluttered, clothed."""
    r = rng.random()
    return ScanOptions(
        num_points=int(rng.integers(3000, 8000)),
        noise=float(rng.uniform(0.0, 0.01)),
        partial=bool(0.6 < r < 0.75),
        clutter=float(rng.uniform(0.05, 0.2)) if 0.75 < r < 0.87 else 0.0,
        cloth=float(rng.uniform(0.01, 0.03)) if r > 0.87 else 0.0,
        holes=int(rng.integers(0, 5)) if rng.random() < 0.4 else 0,
        density=float(rng.uniform(0.3, 1.0)) if rng.random() < 0.4 else 0.0,
    )
