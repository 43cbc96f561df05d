"""Tests for model/fitting.py and model/pose_prior.py on synthetic bodies (CPU, one thread, ~40 s)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from model.fitting import (
    BodyParams,
    Skinner,
    _nearest,
    _nearest_cdist,
    fit_to_points,
    initial_alignment,
    mesh_laplacian,
    posed_vertices,
    refine_chamfer,
    refine_detail,
    umeyama,
)
from model.pose_prior import PosePrior, build_pose_prior, load_pose_prior
from model.synthetic import _ELBOW_AXIS, POSE_HIGH, POSE_LOW, ScanOptions, make_bodies, make_scan, sample_poses

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def bm(body_model):  # the session-wide body model of tests/conftest.py (``template`` comes from there too)
    return body_model


@pytest.fixture(scope="module")
def prior():
    return load_pose_prior()


@pytest.fixture(scope="module")
def bodies(bm):
    # held-out shapes, poses from sample_poses (key poses and bounded uniform), random yaw, scale 1
    return make_bodies(bm, 3, np.random.default_rng(2024), split="test")


@pytest.fixture(scope="module")
def fitted(bm, template, prior, bodies):
    """fit_to_points on the exact template points of bodies[0] (shared by the refinement tests)."""
    body = bodies[0]
    params, info = fit_to_points(bm, template.indices, torch.as_tensor(body.vertices[template.indices]), prior)
    return params, info


def _vertex_error(bm, params: BodyParams, body) -> float:
    return float(np.linalg.norm(posed_vertices(bm, params).numpy() - body.vertices, axis=1).mean())


def _orient_error_deg(params: BodyParams, body) -> float:
    r = Rotation.from_rotvec(params.global_orient[0].numpy()) * Rotation.from_rotvec(body.global_orient).inv()
    return float(np.degrees(r.magnitude()))


def _truth(body) -> BodyParams:
    return BodyParams(torch.as_tensor(body.betas)[None], torch.as_tensor(body.body_pose)[None],
                      torch.as_tensor(body.global_orient)[None], torch.zeros(1, 3), torch.ones(1, 1))


# ---------------------------------------------------------------------------------------------- building blocks


def test_skinner_matches_body_model_on_a_subset(bm, template):
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(2, 10, generator=g), 0.3 * torch.randn(2, 69, generator=g), torch.randn(2, 3, generator=g),
            torch.randn(2, 3, generator=g), 0.5 + torch.rand(2, 1, generator=g))
    ref = bm(*args)
    verts, joints = Skinner(bm, template.indices)(*args)
    assert verts.shape == (2, 690, 3)
    assert torch.allclose(verts, ref.vertices[:, template.indices], atol=1e-5)
    assert torch.allclose(joints, ref.joints, atol=1e-5)


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    rot = Rotation.random(random_state=1).as_matrix()
    dst = 1.7 * src @ rot.T + [0.3, -1.0, 2.0]
    s, r, t = umeyama(src, dst)
    assert s == pytest.approx(1.7, rel=1e-6)
    assert np.allclose(r, rot, atol=1e-6) and np.allclose(t, [0.3, -1.0, 2.0], atol=1e-6)


def test_body_params_round_trip_through_json(fitted):
    params, _ = fitted
    data = json.loads(json.dumps(params.to_dict()))
    assert [len(data[k]) for k in ("betas", "body_pose", "global_orient", "transl", "scale")] == [10, 69, 3, 3, 1]
    back = BodyParams.from_dict(data)
    assert torch.allclose(back.body_pose, params.body_pose) and back.scale.shape == (1, 1)
    assert not params.detach().betas.requires_grad


def test_nearest_neighbour_paths_agree():
    g = torch.Generator().manual_seed(3)
    q, r = torch.randn(3000, 3, generator=g), torch.randn(2000, 3, generator=g)
    assert torch.equal(_nearest(q, r), _nearest_cdist(q, r, chunk=700))


# ------------------------------------------------------------------------------------------------ (a) fit to points


def test_fit_to_exact_points_recovers_the_body(bm, template, prior, bodies, fitted):
    errors, orients = [], []
    for i, body in enumerate(bodies[:2]):
        if i == 0:
            params, info = fitted
        else:
            params, info = fit_to_points(bm, template.indices, torch.as_tensor(body.vertices[template.indices]),
                                         prior)
        errors.append(_vertex_error(bm, params, body))
        orients.append(_orient_error_deg(params, body))
        assert info["data"] < 0.01
    assert max(errors) < 0.015, errors  # mean over all 13,718 vertices, metres
    assert max(orients) < 5.0, orients  # degrees


def test_fit_to_noisy_points(bm, template, prior, bodies):
    body = bodies[1]
    rng = np.random.default_rng(5)
    pts = body.vertices[template.indices] + rng.normal(0.0, 0.01, (690, 3))
    params, _ = fit_to_points(bm, template.indices, torch.as_tensor(pts, dtype=torch.float32), prior)
    assert _vertex_error(bm, params, body) < 0.025


def test_initial_alignment_handles_an_upside_down_body(bm, template, bodies):
    body = bodies[2]
    flip = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix()
    pts = torch.as_tensor(body.vertices[template.indices] @ flip.T + [0.2, 1.0, -0.5], dtype=torch.float32)
    params, losses = initial_alignment(bm, template.indices, pts, return_all=True)
    assert losses.shape == (8,)
    want = Rotation.from_matrix(flip) * Rotation.from_rotvec(body.global_orient)
    got = Rotation.from_rotvec(params.global_orient[0].numpy())
    assert np.degrees((got * want.inv()).magnitude()) < 30.0  # rest pose vs posed: coarse, but not flipped


# --------------------------------------------------------------------------------------------- (b) Chamfer refine


def _perturbed(params: BodyParams, seed: int) -> BodyParams:
    rng = np.random.default_rng(seed)
    out = params.detach()
    out.body_pose += torch.as_tensor(rng.normal(0.0, 0.05, (1, 69)), dtype=torch.float32)
    out.transl += torch.tensor([[0.03, -0.02, 0.025]])
    return out


@pytest.mark.parametrize("case,direction,bound", [
    ("full", "both", 0.015),
    ("partial", "scan_to_model", 0.03),
    ("clutter", "model_to_scan", 0.03),
    ("clutter", "both", 0.015),  # only the robust kernel keeps the 20% clutter from dragging the body
])
def test_refine_chamfer(bm, prior, bodies, fitted, case, direction, bound):
    body = bodies[0]
    opts = {"full": ScanOptions(num_points=6000), "partial": ScanOptions(num_points=6000, partial=True),
            "clutter": ScanOptions(num_points=6000, clutter=0.2)}[case]
    scan = make_scan(body, opts, np.random.default_rng(7))
    start = _perturbed(fitted[0], seed=11)
    before = _vertex_error(bm, start, body)
    params, info = refine_chamfer(bm, start, torch.as_tensor(scan.points), direction, prior, iters=100)
    after = _vertex_error(bm, params, body)
    assert after < before, (before, after)
    assert after < bound, (before, after)
    if direction != "scan_to_model":
        assert info["after"]["m2s"] < info["before"]["m2s"]


def test_refine_chamfer_rejects_an_unknown_direction(bm, prior, fitted):
    with pytest.raises(ValueError):
        refine_chamfer(bm, fitted[0], torch.zeros(10, 3), "sideways", prior)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------------ (c) SMPL+D


def _scan_to_mesh(bm, verts: np.ndarray, points: np.ndarray) -> float:
    mesh = trimesh.Trimesh(verts, bm.faces, process=False)
    dense = trimesh.sample.sample_surface(mesh, 100000, seed=0)[0]
    return float(cKDTree(dense).query(points)[0].mean())


def _roughness(lap, disp: np.ndarray) -> float:
    return float(np.linalg.norm(lap @ disp, axis=1).mean() / np.linalg.norm(disp, axis=1).mean())


def test_refine_detail_follows_bumps_smoothly(bm, bodies):
    body = bodies[0]
    scan = make_scan(body, ScanOptions(num_points=6000, noise=0.002, cloth=0.02), np.random.default_rng(9))
    params = _truth(body)
    base = posed_vertices(bm, params).numpy()
    pts = torch.as_tensor(scan.points)
    disp = refine_detail(bm, params, pts, iters=100)
    assert disp.shape == (bm.num_vertices, 3) and torch.isfinite(disp).all()
    raw = refine_detail(bm, params, pts, iters=100, laplacian_weight=0.0).numpy()
    disp = disp.numpy()
    before, after = _scan_to_mesh(bm, base, scan.points), _scan_to_mesh(bm, base + disp, scan.points)
    assert after < 0.5 * before, (before, after)
    lap = mesh_laplacian(bm.faces, bm.num_vertices)
    smooth, rough = _roughness(lap, disp), _roughness(lap, raw)
    assert smooth < 0.25 and smooth < 0.4 * rough, (smooth, rough)


def test_cotangent_laplacian_rows_sum_to_zero(bm):
    lap = mesh_laplacian(bm.faces, bm.num_vertices, bm.v_template.numpy(), kind="cotangent")
    assert np.abs(np.asarray(lap.sum(1))).max() < 1e-9


# ------------------------------------------------------------------------------------------------ (d) pose prior


def test_pose_prior_prefers_sampled_poses(prior):
    rng = np.random.default_rng(1)
    inside = torch.as_tensor(sample_poses(500, rng), dtype=torch.float32)
    outside = torch.as_tensor(rng.uniform(POSE_LOW - 1.0, POSE_HIGH + 1.0, (500, 69)), dtype=torch.float32)
    e_in, e_out = prior(inside), prior(outside)
    assert e_in.shape == (500,)
    assert torch.quantile(e_in, 0.95) < torch.quantile(e_out, 0.05)
    assert float(prior.hinge_energy(inside).max()) == 0.0  # sampled poses lie within bounds + margin


def test_pose_prior_elbow_flexion_is_free_but_other_bends_are_not(prior):
    pose = torch.zeros(2, 69)
    axis = torch.as_tensor(_ELBOW_AXIS[17], dtype=torch.float32)
    pose[0, 51:54] = 1.8 * axis  # strong flexion about the forearm's swing axis: allowed
    pose[1, 51:54] = 1.8 * torch.tensor([0.0, 0.0, 1.0])  # same angle about another axis: outside the bounds
    hinge = prior.hinge_energy(pose)
    assert float(hinge[0]) == 0.0 and float(hinge[1]) > 0.5


def test_pose_prior_lets_an_arm_straighten_but_not_bend_backwards(prior, bm):
    # the rest elbow is bent 43 degrees; STRAIGHT_ELBOW straightens it (realval: arms held straight)
    from model.synthetic import STRAIGHT_ELBOW

    axis = torch.as_tensor(_ELBOW_AXIS[17], dtype=torch.float32)
    pose = torch.zeros(2, 69)
    pose[0, 51:54] = STRAIGHT_ELBOW * axis
    pose[1, 51:54] = (STRAIGHT_ELBOW - 0.8) * axis  # bent the wrong way
    hinge = prior.hinge_energy(pose)
    assert float(hinge[0]) == 0.0 and float(hinge[1]) > 0.05
    with torch.no_grad():
        joints = bm(torch.zeros(1, 10), pose[:1], torch.zeros(1, 3), torch.zeros(1, 3), torch.ones(1, 1)).joints[0]
    upper, fore = joints[18] - joints[16], joints[20] - joints[18]
    bend = torch.rad2deg(torch.arccos(torch.dot(upper, fore) / upper.norm() / fore.norm()))
    assert float(bend) < 8.0  # the arm is straight


def test_pose_prior_build_is_deterministic_and_round_trips(tmp_path, monkeypatch):
    import model.pose_prior as pp

    a = build_pose_prior(num_samples=600, seed=3, num_components=2)
    b = build_pose_prior(num_samples=600, seed=3, num_components=2)
    assert torch.equal(a.means, b.means) and a.num_components == 2
    path = tmp_path / "prior.npz"
    monkeypatch.setattr(pp, "build_pose_prior", lambda: build_pose_prior(num_samples=400, num_components=1))
    c = load_pose_prior(path)  # missing: built (small, patched) and written
    assert path.exists() and c.num_components == load_pose_prior(path).num_components == 1
    np.savez(path, **a.to_arrays())
    x = torch.as_tensor(sample_poses(20, np.random.default_rng(0)), dtype=torch.float32)
    assert torch.allclose(load_pose_prior(path)(x), a(x), atol=1e-3)
    assert isinstance(a, PosePrior)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_fit_runs_on_cuda(bm, template, prior, bodies):
    body = bodies[0]
    pts = torch.as_tensor(body.vertices[template.indices], device="cuda")
    params, _ = fit_to_points(bm, template.indices, pts, prior, iters=100)
    assert params.device.type == "cuda"
    scan = torch.as_tensor(make_scan(body, ScanOptions(num_points=3000), np.random.default_rng(0)).points,
                           device="cuda")
    params, _ = refine_chamfer(bm, params, scan, "both", prior, iters=20)
    disp = refine_detail(bm, params, scan, iters=10)
    assert disp.device.type == "cuda" and params.device.type == "cuda"
