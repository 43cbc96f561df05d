"""``refine_chamfer_batch``: B starts refined at once give what B calls of ``refine_chamfer`` give (up to float32
summation order), with part labels on some starts and plain nearest neighbours on others. Synthetic body with
known truth; the pipeline's coarse-pass settings."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.fitting import BodyParams, posed_vertices, refine_chamfer, refine_chamfer_batch
from model.pose_prior import load_pose_prior

COARSE = {"iters": 100, "sigma": (0.1, 0.03), "vertex_stride": 3, "max_scan_points": 3000}


def _truth() -> BodyParams:
    pose = torch.as_tensor(np.random.default_rng(0).normal(0.0, 0.15, (1, 69)), dtype=torch.float32)
    return BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, 0.9, 0.0]]),
                      transl=torch.tensor([[0.05, 0.0, 0.1]]), scale=torch.ones(1, 1))


def _start(truth: BodyParams, seed: int) -> BodyParams:
    """The truth with N(0, 0.1 rad) on every pose value, ~3 cm of translation and some shape."""
    g = np.random.default_rng(seed)
    out = truth.detach()
    out.body_pose += torch.as_tensor(g.normal(0.0, 0.1, (1, 69)), dtype=torch.float32)
    out.transl += torch.as_tensor(g.normal(0.0, 0.03, (1, 3)), dtype=torch.float32)
    out.betas += torch.as_tensor(g.normal(0.0, 0.5, (1, 10)), dtype=torch.float32)
    return out


@pytest.fixture(scope="module")
def case(body_model):
    """(scan (N, 3) with 3 mm noise, 4 starts, their labels: part-constrained, plain, part-constrained, plain)."""
    truth = _truth()
    verts = posed_vertices(body_model, truth)[::2]
    scan = verts + 0.003 * torch.randn(verts.shape, generator=torch.Generator().manual_seed(1))
    vertex_labels = body_model.smpl.lbs_weights.argmax(1).numpy()  # each vertex's main joint as its part
    scan_labels = vertex_labels[::2].copy()
    scan_labels[::7] = -1  # some unsure points
    starts = [_start(truth, k) for k in range(4)]
    labels = [(scan_labels, vertex_labels), (None, None)] * 2
    return scan, starts, labels


def _refine_both_ways(body_model, case, direction, **kw) -> list[tuple[torch.Tensor, dict, dict]]:
    """Per start: (per-vertex distance (V,) between the batched and the one-by-one result, both infos)."""
    scan, starts, labels = case
    prior = load_pose_prior()
    batched = refine_chamfer_batch(body_model, starts, scan, direction, prior, labels=labels, **kw)
    assert len(batched) == len(starts)
    out = []
    for start, (sl, vl), (params, info) in zip(starts, labels, batched):
        alone, alone_info = refine_chamfer(body_model, start, scan, direction, prior, scan_labels=sl,
                                           vertex_labels=vl, **kw)
        err = (posed_vertices(body_model, params) - posed_vertices(body_model, alone)).norm(dim=-1)
        out.append((err, info, alone_info))
    return out


def test_a_batched_step_is_the_single_step(body_model, case):
    """After 2 steps the results differ by float32 summation order only (~1e-7 m): the same maths."""
    for err, _, _ in _refine_both_ways(body_model, case, "both", **{**COARSE, "iters": 2}):
        assert float(err.max()) < 1e-6


@pytest.mark.parametrize("direction", ["both", "scan_to_model"])
def test_batched_starts_refine_as_one_by_one(body_model, case, direction):
    """Over 100 steps Adam (which normalises tiny gradients) and the nearest-neighbour updates amplify the
    summation-order differences to ~1e-4 m at the worst vertex, ~2e-5 m on average (measured)."""
    for err, info, alone_info in _refine_both_ways(body_model, case, direction, **COARSE):
        assert float(err.max()) < 5e-4 and float(err.mean()) < 1e-4
        for when in ("before", "after"):
            for key in ("s2m", "m2s"):
                assert info[when][key] == pytest.approx(alone_info[when][key], abs=1e-5)
        assert info["after"]["s2m"] < 0.5 * info["before"]["s2m"]  # it did refine
        assert info["loss"] == pytest.approx(alone_info["loss"], rel=1e-3)
        assert info["batch_size"] == len(case[1]) and alone_info["batch_size"] == 1
        assert info["num_model_vertices"] == alone_info["num_model_vertices"]


def test_a_batch_needs_one_labels_pair_per_start(body_model, case):
    scan, starts, labels = case
    with pytest.raises(ValueError, match="labels"):
        refine_chamfer_batch(body_model, starts, scan, labels=labels[:2], iters=1)
    with pytest.raises(ValueError, match="direction"):
        refine_chamfer_batch(body_model, starts, scan, "sideways", iters=1)  # type: ignore[arg-type]
