"""The polish stage (more refinement rounds, and the legs the other way round) and the legs' exchange it tries.
Synthetic bodies with known truth; the wrong leg assignment is put in by hand (realval 32: a leap whose legs
the limb search placed each on the other's points)."""

from __future__ import annotations

import numpy as np
import torch

from model.fitting import BodyParams
from model.limb_search import arms_exchanged, legs_exchanged
from model.pipeline import FitOutcome, RegistrationOptions, body_score, body_vertices, stage_polish
from model.synthetic import ScanOptions, SyntheticBody, make_scan

LEFT_ANKLE, RIGHT_ANKLE = 7, 8


def _stride(engine) -> BodyParams:
    """A long stride: the left leg forward, the right one back, both knees a little bent."""
    pose = torch.zeros(1, 69)
    pose[0, 0:3] = torch.tensor([-0.7, 0.0, 0.05])  # left hip (joint 1): forward
    pose[0, 3:6] = torch.tensor([0.45, 0.0, -0.05])  # right hip (joint 2): back
    pose[0, 9:12] = torch.tensor([0.3, 0.0, 0.0])  # left knee (joint 4)
    pose[0, 12:15] = torch.tensor([0.5, 0.0, 0.0])  # right knee (joint 5)
    return BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, 0.4, 0.0]]),
                      transl=torch.tensor([[0.05, 0.0, -0.1]]), scale=torch.ones(1, 1))


def _joints(engine, params: BodyParams) -> np.ndarray:
    with torch.no_grad():
        out = engine.body_model(params.betas, params.body_pose, torch.zeros(1, 3), torch.zeros(1, 3), params.scale)
    return out.joints[0].cpu().numpy()


def test_exchanged_legs_put_each_foot_where_the_other_was_mirrored_and_twice_is_no_change(engine):
    truth = _stride(engine)
    exchanged = truth.detach()
    exchanged.body_pose = legs_exchanged(truth.body_pose)
    assert torch.equal(legs_exchanged(exchanged.body_pose), truth.body_pose)
    assert torch.equal(exchanged.body_pose[:, 6 * 3:], truth.body_pose[:, 6 * 3:])  # spine, arms, head as they were
    mirror = np.array([-1.0, 1.0, 1.0])
    j0, j1 = _joints(engine, truth), _joints(engine, exchanged)
    # about the body's own frame (no global turn): the right ankle goes where the left one was, mirrored
    assert np.linalg.norm(j1[RIGHT_ANKLE] - j0[LEFT_ANKLE] * mirror) < 0.02
    assert np.linalg.norm(j1[LEFT_ANKLE] - j0[RIGHT_ANKLE] * mirror) < 0.02
    assert np.linalg.norm(j1[LEFT_ANKLE] - j0[LEFT_ANKLE]) > 0.3  # the stride is not symmetric: a real change


def _outcome(engine, params: BodyParams, points: np.ndarray) -> FitOutcome:
    judged = body_score(body_vertices(engine, params), points, "auto")
    return FitOutcome(fitted=params, params=params, displacements=None, template_metric=np.zeros((690, 3)),
                      info={}, surface_distance=judged.score, coverage=judged.coverage)


def _scan_and_error(engine, truth: BodyParams, joints: list[int], seed: int):
    """A scan of the ``truth`` body (2 mm noise) and the mean distance (m) of a body's vertices mostly skinned to
    ``joints`` from the truth's."""
    verts = body_vertices(engine, truth)
    body = SyntheticBody(np.zeros(10), truth.body_pose[0].numpy(), truth.global_orient[0].numpy(), verts,
                         engine.body_model.faces)
    points = make_scan(body, ScanOptions(num_points=6000, noise=0.002), np.random.default_rng(seed)).points
    w = engine.body_model.smpl.lbs_weights.detach().cpu().numpy()
    part = np.flatnonzero(w[:, joints].sum(1) > 0.5)
    return points, lambda params: float(np.linalg.norm(body_vertices(engine, params)[part] - verts[part],
                                                       axis=1).mean())


def test_a_stride_registered_with_its_legs_the_wrong_way_round_is_polished_back_and_a_right_one_kept(engine):
    truth = _stride(engine)
    points, error = _scan_and_error(engine, truth, [1, 2, 4, 5, 7, 8, 10, 11], seed=11)
    swapped = truth.detach()
    swapped.body_pose = legs_exchanged(truth.body_pose)
    assert error(swapped) > 0.08  # each leg where the other one is

    opts = RegistrationOptions()
    out = stage_polish(engine, _outcome(engine, swapped, points), points, opts)
    assert out.info["polish"]["legs_exchanged"], out.info
    assert error(out.params) < 0.02, (error(out.params), out.info)
    off = stage_polish(engine, _outcome(engine, swapped, points), points, RegistrationOptions(polish_rounds=0))
    assert error(off.params) > 0.08 and "polish" not in off.info  # the option turns the stage off

    kept = stage_polish(engine, _outcome(engine, truth, points), points, opts)
    assert not kept.info["polish"]["legs_exchanged"], kept.info
    assert error(kept.params) < 0.02, (error(kept.params), kept.info)


def _one_arm_raised(engine) -> BodyParams:
    """The left arm raised to the side above the shoulder, the right one down along the body."""
    pose = torch.zeros(1, 69)
    pose[0, 15 * 3 + 2] = 1.3  # left shoulder (joint 16), z: up
    pose[0, 16 * 3 + 2] = 0.6  # right shoulder (joint 17), z: down from the rest A pose
    return BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, -0.5, 0.0]]),
                      transl=torch.tensor([[0.0, 0.0, 0.1]]), scale=torch.ones(1, 1))


def test_a_body_registered_with_its_arms_the_wrong_way_round_is_polished_back(engine):
    truth = _one_arm_raised(engine)
    assert torch.equal(arms_exchanged(arms_exchanged(truth.body_pose)), truth.body_pose)
    assert torch.equal(arms_exchanged(truth.body_pose)[:, :12 * 3], truth.body_pose[:, :12 * 3])  # legs, spine
    points, error = _scan_and_error(engine, truth, [16, 17, 18, 19, 20, 21, 22, 23], seed=12)
    swapped = truth.detach()
    swapped.body_pose = arms_exchanged(truth.body_pose)
    assert error(swapped) > 0.1  # the raised arm on the other side

    out = stage_polish(engine, _outcome(engine, swapped, points), points, RegistrationOptions())
    assert out.info["polish"]["arms_exchanged"] and not out.info["polish"]["legs_exchanged"], out.info
    assert error(out.params) < 0.02, (error(out.params), out.info)
    kept = stage_polish(engine, _outcome(engine, truth, points), points, RegistrationOptions())
    assert not kept.info["polish"]["arms_exchanged"] and error(kept.params) < 0.02, kept.info


def test_a_forearm_folded_the_wrong_way_is_searched_onto_the_scan_by_the_polish(engine):
    # realval noisy 34 (a boxer's guard): the registration settled with a forearm folded down onto the upper
    # arm where the scan's rises; no refinement reaches it from there, the polish's limb search does.
    from model.synthetic import _ELBOW_AXIS

    truth = _one_arm_raised(engine)
    truth.body_pose[0, 16 * 3:16 * 3 + 3] = torch.tensor([0.0, 0.0, -0.9])  # right upper arm out to the side
    truth.body_pose[0, 18 * 3:18 * 3 + 3] = torch.as_tensor(_ELBOW_AXIS[18] * 1.4, dtype=torch.float32)
    points, error = _scan_and_error(engine, truth, [19, 21, 23], seed=13)
    folded = truth.detach()
    folded.body_pose[0, 18 * 3:18 * 3 + 3] = torch.as_tensor(_ELBOW_AXIS[18] * 2.6, dtype=torch.float32)
    folded.body_pose[0, 16 * 3:16 * 3 + 3] = torch.tensor([1.2, 0.0, -0.9])  # the upper arm twisted
    assert error(folded) > 0.15

    out = stage_polish(engine, _outcome(engine, folded, points), points, RegistrationOptions())
    assert out.info["polish"]["limbs_searched"] and "right_arm" in out.info["polish"]["limbs_moved"], out.info
    assert error(out.params) < 0.03, (error(out.params), out.info)
    off = stage_polish(engine, _outcome(engine, folded, points), points, RegistrationOptions(polish_limb_search=False))
    assert error(off.params) > 0.1, (error(off.params), off.info)  # without it the refinement keeps the fold
