"""Build a free SMPL-format body model, deterministically, from Anny alone.

SMPL model files are licensed and cannot be shipped here; Anny (Apache-2.0 code, CC0 MakeHuman assets) can.
This module turns Anny into the arrays of an SMPL file (``v_template``, ``shapedirs``, ``posedirs``,
``J_regressor``, ``weights``, ``kintree_table``, ``f``) so that ``smplx.SMPL`` loads it and every stage can use
the SMPL parameter layout (10 betas, 69 body-pose, 3 global-orient, 3 transl):

- the mesh is Anny's default full body (13,718 vertices), turned from Anny's Z-up, -Y-facing frame into SMPL's
  Y-up, +Z-facing frame;
- the shape space is a PCA of Anny rest meshes for phenotypes (gender, age, muscle, weight, height,
  proportions) sampled uniformly, scaled so that ``betas ~ N(0, 1)`` covers the phenotype range;
- the 24 joints are the heads of Anny bones, regressed linearly from nearby vertices so they follow the shape;
- the skinning weights gather Anny's 104 bone weights into the 24 SMPL joints;
- there are no pose correctives (``posedirs`` is zero): Anny has none to transfer.

Run ``nficp build-body-model`` to rebuild ``model/assets/anny_smpl.npz``; the result is bit-for-bit the same
for the same Anny version and seed.
"""

from __future__ import annotations

import numpy as np

SMPL_JOINT_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
]
SMPL_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21], dtype=np.int64
)

# Anny is Z-up and faces -Y; SMPL is Y-up and faces +Z: (x, y, z) -> (x, z, -y).
ANNY_TO_SMPL_FRAME = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

PHENOTYPES = ["gender", "age", "muscle", "weight", "height", "proportions"]


def anny_bone_to_smpl_joint(bone: str) -> int:
    """The SMPL joint whose segment an Anny bone belongs to (its vertices move with that joint)."""
    side = bone.rsplit(".", 1)[-1] if bone.endswith((".L", ".R")) else None
    left = side == "L"

    def lr(left_joint: int) -> int:
        return left_joint if left else left_joint + 1

    if bone in ("root", "spine05") or bone.startswith("pelvis"):
        return 0
    if bone == "spine04":
        return 3
    if bone == "spine03":
        return 6
    if bone in ("spine02", "spine01"):
        return 9
    if bone.startswith("neck"):
        return 12
    if bone == "head" or bone.startswith("eye"):
        return 15
    for prefix, left_joint in (
        ("upperleg", 1), ("lowerleg", 4), ("foot", 7), ("toe", 10), ("clavicle", 13), ("shoulder", 13),
        ("upperarm", 16), ("lowerarm", 18), ("wrist", 20), ("metacarpal", 20), ("finger", 22),
    ):
        if bone.startswith(prefix):
            return lr(left_joint)
    raise KeyError(f"no SMPL joint for Anny bone {bone!r}")


def smpl_joint_sources(bone_labels: list[str]) -> list[list[int]]:
    """For each SMPL joint, the Anny bones whose heads (averaged) give its position."""
    idx = {name: i for i, name in enumerate(bone_labels)}
    sources: list[list[str]] = [
        ["root"], ["upperleg01.L"], ["upperleg01.R"], ["spine04"], ["lowerleg01.L"], ["lowerleg01.R"],
        ["spine03"], ["foot.L"], ["foot.R"], ["spine02"],
        [f"toe{k}-1.L" for k in range(1, 6)], [f"toe{k}-1.R" for k in range(1, 6)],
        ["neck01"], ["clavicle.L"], ["clavicle.R"], ["head"], ["upperarm01.L"], ["upperarm01.R"],
        ["lowerarm01.L"], ["lowerarm01.R"], ["wrist.L"], ["wrist.R"],
        [f"finger{k}-1.L" for k in range(2, 6)], [f"finger{k}-1.R" for k in range(2, 6)],
    ]
    return [[idx[name] for name in names] for names in sources]


def sample_phenotypes(n: int, seed: int) -> np.ndarray:
    """(n, 6) phenotype values in [0, 1]; a fixed seed gives the same samples."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, len(PHENOTYPES)))


def anny_rest_bodies(anny_model, phenotypes: np.ndarray, batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Rest vertices (n, V, 3) and rest bone heads (n, 104, 3) of Anny bodies, in the SMPL frame."""
    import torch

    verts, heads = [], []
    with torch.no_grad():
        for start in range(0, len(phenotypes), batch):
            chunk = torch.as_tensor(phenotypes[start:start + batch], dtype=anny_model.dtype)
            kwargs = {name: chunk[:, k] for k, name in enumerate(PHENOTYPES)}
            out = anny_model(phenotype_kwargs=kwargs)
            verts.append(out["rest_vertices"].cpu().numpy())
            heads.append(out["rest_bone_heads"].cpu().numpy())
    frame = ANNY_TO_SMPL_FRAME
    return np.concatenate(verts) @ frame.T, np.concatenate(heads) @ frame.T


def regress_joints(verts: np.ndarray, joints: np.ndarray, k: int = 48, ridge: float = 1e-3) -> np.ndarray:
    """A sparse (24, V) joint regressor that reproduces ``joints`` from ``verts`` over the samples.

    verts: (n, V, 3), joints: (n, J, 3). Each joint uses the ``k`` mesh vertices nearest to it on the mean body,
    with weights summing to one (so a translated body gives a translated joint), fitted by ridge-regularised
    least squares towards uniform weights.
    """
    n, v_count, _ = verts.shape
    mean_v, mean_j = verts.mean(0), joints.mean(0)
    regressor = np.zeros((joints.shape[1], v_count))
    for j in range(joints.shape[1]):
        near = np.argsort(np.linalg.norm(mean_v - mean_j[j], axis=1))[:k]
        a = verts[:, near, :].transpose(0, 2, 1).reshape(n * 3, k)  # rows: (sample, axis)
        b = joints[:, j, :].reshape(n * 3)
        # min |a w - b|^2 + ridge*n |w - 1/k|^2  s.t. sum(w) = 1, solved through its KKT system.
        lam = ridge * n
        kkt = np.zeros((k + 1, k + 1))
        kkt[:k, :k] = a.T @ a + lam * np.eye(k)
        kkt[:k, k] = kkt[k, :k] = 1.0
        rhs = np.concatenate([a.T @ b + lam / k, [1.0]])
        regressor[j, near] = np.linalg.solve(kkt, rhs)[:k]
    return regressor


def gather_skinning_weights(bone_weights: np.ndarray, bone_indices: np.ndarray, bone_labels: list[str]) -> np.ndarray:
    """(V, 24) SMPL weights from Anny's (V, K) per-vertex bone weights and indices."""
    bone_to_joint = np.array([anny_bone_to_smpl_joint(b) for b in bone_labels])
    weights = np.zeros((bone_weights.shape[0], len(SMPL_PARENTS)))
    rows = np.repeat(np.arange(bone_weights.shape[0]), bone_weights.shape[1])
    np.add.at(weights, (rows, bone_to_joint[bone_indices.reshape(-1)]), bone_weights.reshape(-1))
    return weights / weights.sum(1, keepdims=True)


def build_anny_smpl(num_samples: int = 512, num_betas: int = 10, seed: int = 0) -> dict[str, np.ndarray]:
    """The arrays of a free SMPL-format model built from Anny (see the module docstring)."""
    import anny
    import torch

    torch.manual_seed(seed)
    anny_model = anny.Anny()
    anny_model = anny_model.to(torch.float64)
    phenotypes = sample_phenotypes(num_samples, seed)
    verts, heads = anny_rest_bodies(anny_model, phenotypes)
    sources = smpl_joint_sources(anny_model.bone_labels)
    joints = np.stack([heads[:, src].mean(1) for src in sources], axis=1)

    v_template = verts.mean(0)
    flat = (verts - v_template).reshape(num_samples, -1)
    _, sing, vt = np.linalg.svd(flat, full_matrices=False)
    std = sing[:num_betas] / np.sqrt(num_samples - 1)
    # Fix the sign of each component (SVD leaves it free) so that the build is deterministic.
    signs = np.sign(vt[:num_betas, np.argmax(np.abs(vt[:num_betas]), axis=1)].diagonal())
    comps = vt[:num_betas] * signs[:, None]
    shapedirs = (comps * std[:, None]).T.reshape(v_template.shape[0], 3, num_betas)
    explained = float((sing[:num_betas] ** 2).sum() / (sing ** 2).sum())

    regressor = regress_joints(verts, joints)
    weights = gather_skinning_weights(
        anny_model.vertex_bone_weights.cpu().numpy(),
        anny_model.vertex_bone_indices.cpu().numpy(),
        anny_model.bone_labels,
    )
    faces = anny_model.get_triangular_faces().cpu().numpy().astype(np.int64)
    kintree = np.stack([SMPL_PARENTS, np.arange(len(SMPL_PARENTS))]).astype(np.int64)
    kintree[0, 0] = -1
    # Betas of the sampled phenotypes, so that phenotype -> betas can be used by the data generator.
    sample_betas = flat @ comps.T / std
    return {
        "v_template": v_template.astype(np.float32),
        "shapedirs": shapedirs.astype(np.float32),
        "J_regressor": regressor.astype(np.float32),
        "weights": weights.astype(np.float32),
        "kintree_table": kintree,
        "f": faces,
        "shape_explained_variance": np.array(explained),
        "sample_phenotypes": phenotypes.astype(np.float32),
        "sample_betas": sample_betas.astype(np.float32),
        "anny_version": np.array(anny.__version__),
    }
