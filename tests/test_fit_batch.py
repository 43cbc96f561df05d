"""``fit_to_points_batch``: B targets fitted at once give what B calls of ``fit_to_points`` give (up to float32
summation order), with the orientation screening's schedule (``stage_orient``), with point weights, and with
the per-target L-BFGS. Three held-out synthetic bodies of different shape, pose and yaw, 1 cm of noise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.fitting import fit_to_points, fit_to_points_batch, posed_vertices
from model.pose_prior import load_pose_prior
from model.synthetic import make_bodies

SCREEN = {"iters": 60, "lbfgs_iters": 0, "global_iters": 20, "shape_solves": (0.5,)}  # as stage_orient
FIELDS = ("betas", "body_pose", "global_orient", "transl", "scale")


@pytest.fixture(scope="module")
def prior():
    return load_pose_prior()


@pytest.fixture(scope="module")
def targets(body_model, template):
    """(3, 690, 3) noisy template points of three different bodies, and (3, 690) uneven point weights."""
    rng = np.random.default_rng(31)
    bodies = make_bodies(body_model, 3, rng, split="test")
    pts = np.stack([b.vertices[template.indices] + rng.normal(0.0, 0.01, (690, 3)) for b in bodies])
    return torch.as_tensor(pts, dtype=torch.float32), torch.as_tensor(rng.uniform(0.1, 1.0, (3, 690)),
                                                                      dtype=torch.float32)


def _both_ways(body_model, template, prior, pts, weights=None, **kw):
    """Per target: (batched (params, info), one-by-one (params, info), max vertex distance between them (m))."""
    batched = fit_to_points_batch(body_model, template.indices, pts, prior, point_weights=weights, **kw)
    assert len(batched) == len(pts)
    out = []
    for i, (params, info) in enumerate(batched):
        alone, alone_info = fit_to_points(body_model, template.indices, pts[i], prior,
                                          point_weights=None if weights is None else weights[i], **kw)
        gap = float((posed_vertices(body_model, params) - posed_vertices(body_model, alone)).norm(dim=-1).max())
        out.append(((params, info), (alone, alone_info), gap))
    return out


def _assert_same_fit(batched, alone, gap, vertex_tol, param_tol, data_tol):
    (params, info), (ref, ref_info) = batched, alone
    assert gap < vertex_tol
    for name in FIELDS:
        assert torch.allclose(getattr(params, name), getattr(ref, name), atol=param_tol), name
    assert info["data"] == pytest.approx(ref_info["data"], abs=data_tol)
    assert info["loss"] == pytest.approx(ref_info["loss"], rel=1e-3)
    assert info["prior"] == pytest.approx(ref_info["prior"], rel=1e-4)


def test_the_screening_fits_batched_are_the_fits_one_by_one(body_model, template, prior, targets):
    """Measured: vertices ~5e-7 m apart at worst, betas ~5e-5 (Adam normalises the float32 summation-order
    differences of the batched skinning; betas are the loosest values), mean distances ~5e-9 m."""
    pts, _ = targets
    results = _both_ways(body_model, template, prior, pts, **SCREEN)
    for batched, alone, gap in results:
        _assert_same_fit(batched, alone, gap, vertex_tol=1e-5, param_tol=1e-3, data_tol=1e-6)
        assert np.allclose(batched[1]["hypothesis_losses"], alone[1]["hypothesis_losses"], atol=1e-6)
        assert batched[1]["batch_size"] == 3 and alone[1]["batch_size"] == 1
    # the three bodies are far apart, so a mix-up between targets could not pass the checks above
    verts = [posed_vertices(body_model, b[0]) for b, _, _ in results]
    assert min(float((verts[i] - verts[j]).norm(dim=-1).mean()) for i in range(3) for j in range(i)) > 0.05
    assert all(b[1]["data"] < 0.03 for b, _, _ in results)  # each fitted its own target (1 cm noise)


def test_weighted_targets_with_lbfgs_fit_as_one_by_one(body_model, template, prior, targets):
    """Each target's own point weights; L-BFGS runs per target after the batched Adam (measured: vertices
    ~1e-6 m apart after 5 evaluations; longer L-BFGS runs amplify the float32 differences, ~1e-3 m after
    20, so the tolerance leaves room)."""
    pts, weights = targets
    kw = {"iters": 40, "global_iters": 10, "shape_solves": (0.3, 0.6)}
    results = _both_ways(body_model, template, prior, pts, weights, lbfgs_iters=5, **kw)
    for batched, alone, gap in results:
        _assert_same_fit(batched, alone, gap, vertex_tol=1e-4, param_tol=1e-2, data_tol=1e-6)
    # both ways share the code after Adam: check L-BFGS did act on each body (measured: 2-7 mm moved, mean
    # distances 0.02-0.26 mm lower than Adam's)
    adam_only = fit_to_points_batch(body_model, template.indices, pts, prior, point_weights=weights,
                                    lbfgs_iters=0, **kw)
    for (batched, _, _), (adam, adam_info) in zip(results, adam_only):
        assert batched[1]["data"] < adam_info["data"]
        moved = (posed_vertices(body_model, batched[0]) - posed_vertices(body_model, adam)).norm(dim=-1)
        assert float(moved.max()) > 1e-3


def test_a_batch_with_starts_needs_one_per_target(body_model, template, prior, targets):
    pts, _ = targets
    starts = [p for p, _ in fit_to_points_batch(body_model, template.indices, pts[:2], prior, iters=0,
                                                global_iters=2, lbfgs_iters=0)]
    out = fit_to_points_batch(body_model, template.indices, pts[:2], prior, init=starts, iters=0, lbfgs_iters=0)
    assert all(info["hypothesis_losses"] is None for _, info in out)  # no alignment ran
    assert torch.equal(out[1][0].transl, starts[1].transl)  # zero steps: each target keeps its own start
    with pytest.raises(ValueError, match="init"):
        fit_to_points_batch(body_model, template.indices, pts, prior, init=starts, iters=1)
    with pytest.raises(ValueError, match="B, K, 3"):
        fit_to_points_batch(body_model, template.indices, pts[0], prior, iters=1)
