"""The discrete limb search (model/limb_search.py): limbs the fit left where the scan has none are turned to
where it has them. Synthetic bodies with known truth; the wrong start is put in by hand."""

from __future__ import annotations

import numpy as np
import torch

from model.fitting import BodyParams, posed_vertices
from model.limb_search import LIMBS, directions_to_unexplained, limb_candidates, search_limbs, sphere_directions
from model.synthetic import _ELBOW_AXIS, STRAIGHT_ELBOW


def _params(pose: torch.Tensor) -> BodyParams:
    return BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, 0.9, 0.0]]),
                      transl=torch.tensor([[0.05, 0.0, 0.1]]), scale=torch.ones(1, 1))


def _chain_vertices(body_model, joints: tuple[int, ...]) -> np.ndarray:
    w = body_model.smpl.lbs_weights.detach().cpu().numpy()
    return np.flatnonzero(w[:, list(joints)].sum(1) > 0.5)


def test_candidates_point_the_bone_everywhere_and_include_the_bends():
    d0 = np.array([0.3, -0.9, 0.1])
    root, middle = limb_candidates(d0, np.array([1.0, 0.0, 0.0]), directions=24, bends=(0.0, 1.5))
    assert root.shape == middle.shape == (48, 3)
    from scipy.spatial.transform import Rotation

    turned = Rotation.from_rotvec(root[::2]).apply(d0 / np.linalg.norm(d0))
    assert np.allclose(turned, sphere_directions(24), atol=1e-6)  # each candidate points the bone that way
    assert np.allclose(np.linalg.norm(middle, axis=1), np.tile([0.0, 1.5], 24))


def test_a_leg_kicked_back_and_an_arm_raised_are_found_from_a_body_standing_at_rest(body_model):
    truth = torch.zeros(1, 69)
    truth[0, 0:3] = torch.tensor([1.3, 0.0, 0.1])  # left hip: leg kicked back, near horizontal
    truth[0, 9:12] = torch.tensor([0.8, 0.0, 0.0])  # left knee bent
    truth[0, 16 * 3:16 * 3 + 3] = torch.tensor([0.0, 0.0, -1.8])  # right shoulder: arm raised
    scan = posed_vertices(body_model, _params(truth))[::3]
    start = _params(torch.zeros(1, 69))
    found, info = search_limbs(body_model, start, scan, "both")
    assert {"left_leg", "right_arm"} <= set(info["moved"])
    assert info["after"] < 0.5 * info["before"]
    leg = _chain_vertices(body_model, (4, 7, 10))  # below the left knee
    arm = _chain_vertices(body_model, (19, 21, 23))  # right forearm and hand
    want, got, was = (posed_vertices(body_model, p).numpy() for p in (_params(truth), found, start))
    for idx in (leg, arm):
        err = np.linalg.norm(got[idx] - want[idx], axis=1).mean()
        assert err < 0.12 and err < 0.3 * np.linalg.norm(was[idx] - want[idx], axis=1).mean()


def test_a_body_already_on_the_scan_keeps_its_limbs(body_model):
    pose = torch.zeros(1, 69)
    pose[0, 15 * 3 + 2], pose[0, 16 * 3 + 2] = 0.4, -0.4
    params = _params(pose)
    scan = posed_vertices(body_model, params)[::3]
    found, info = search_limbs(body_model, params, scan, "both")
    assert info["moved"] == [] and torch.equal(found.body_pose, params.body_pose)
    assert len(LIMBS) == 4


def test_a_limb_the_scan_does_not_show_is_not_pulled_onto_the_scan(body_model):
    # a single-view scan: the raised arm is on the hidden side. It is far from every scan point, so moving
    # it onto the torso lowers the body -> scan distance, but it explains no scan point: it must stay.
    pose = torch.zeros(1, 69)
    pose[0, 16 * 3:16 * 3 + 3] = torch.tensor([0.0, 0.0, -1.8])  # right arm raised
    params = _params(pose)
    verts = posed_vertices(body_model, params)
    arm = _chain_vertices(body_model, (17, 19, 21, 23))
    seen = np.setdiff1d(np.arange(len(verts)), arm)[::3]
    found, info = search_limbs(body_model, params, verts[seen], "both")
    assert "right_arm" not in info["moved"]
    assert torch.equal(found.body_pose[0, 48:51], pose[0, 48:51])
    _, ungated = search_limbs(body_model, params, verts[seen], "both", min_gain=-np.inf)
    assert "right_arm" in ungated["moved"]  # without the rule the arm would be pulled in


def test_an_arm_raised_straight_up_is_found_though_an_arm_along_the_torso_lies_on_the_scan_too(body_model):
    # realval shape 36 (one arm straight up): on the 48-direction grid the nearest candidate is 12 degrees
    # off and scores worse than the arm laid along the torso, which lies on scan points as well. The
    # candidates aimed at the scan points the rest of the body leaves open, scored on those points, find it.
    truth = torch.zeros(1, 69)
    truth[0, 15 * 3 + 2], truth[0, 12 * 3 + 2], truth[0, 16 * 3 + 2] = 2.3, 0.3, -0.4  # left arm up
    truth[0, 0:3], truth[0, 3:6] = torch.tensor([0.0, 0.0, 0.25]), torch.tensor([0.0, 0.0, -0.25])
    scan = posed_vertices(body_model, _params(truth))[::3]
    arm = _chain_vertices(body_model, (18, 20, 22))  # left forearm and hand
    want = posed_vertices(body_model, _params(truth)).numpy()
    for lowered in (0.0, -0.5):  # the rest A pose; the arm down along the body
        start_pose = truth.clone()
        start_pose[0, 45:48] = torch.tensor([0.0, 0.0, lowered])
        found, info = search_limbs(body_model, _params(start_pose), scan, "both")
        assert "left_arm" in info["moved"], info
        err = np.linalg.norm(posed_vertices(body_model, found).numpy()[arm] - want[arm], axis=1).mean()
        assert err < 0.08, (lowered, err)


def test_an_arm_held_straight_up_beside_another_open_limb_is_found(body_model):
    # realval shape 36: one arm straight up (elbow straight), the other forearm held out in front, both arms
    # of the start hanging at rest. The rest elbow is bent 43 degrees, so a straight arm needs the search's
    # straight bend, and the two open pieces of scan each need their own aimed direction (their one mean
    # direction points between them).
    truth = torch.zeros(1, 69)
    truth[0, 45:48] = torch.tensor([-1.1, 0.1, 1.65])  # left shoulder: arm straight up
    truth[0, 51:54] = torch.as_tensor(_ELBOW_AXIS[17] * STRAIGHT_ELBOW, dtype=torch.float32)
    truth[0, 48:51] = torch.tensor([-0.9, 0.0, 0.0])  # right arm forward
    truth[0, 54:57] = torch.as_tensor(_ELBOW_AXIS[18] * 1.2, dtype=torch.float32)  # forearm bent up
    scan = posed_vertices(body_model, _params(truth))[::3]
    found, info = search_limbs(body_model, _params(torch.zeros(1, 69)), scan, "both")
    assert "left_arm" in info["moved"], info
    want, got = (posed_vertices(body_model, p).numpy() for p in (_params(truth), found))
    arm = _chain_vertices(body_model, (18, 20, 22))  # left forearm and hand
    # 1.6 cm; without the straight bend the forearm stays bent off the scan's (4.8 cm), and with one mean
    # direction for both open pieces it came to 3.3 cm (session 16)
    assert np.linalg.norm(got[arm] - want[arm], axis=1).mean() < 0.025


def test_each_open_piece_of_scan_gets_its_own_direction():
    rng = np.random.default_rng(0)
    root = np.zeros(3)
    up, side = np.array([0.0, 1.0, 0.0]), np.array([0.6, -0.8, 0.0])
    pieces = [0.4 * d + 0.02 * rng.standard_normal((60, 3)) for d in (up, side)]
    scan = np.concatenate(pieces + [np.array([[2.0, 0.0, 0.0]])])  # one point out of reach
    rest_distance = np.full(len(scan), 0.2)
    dirs = directions_to_unexplained(root, 0.6, scan, rest_distance)
    assert len(dirs) == 3
    for d in (up, side):
        assert (dirs @ d).max() > np.cos(np.deg2rad(8))  # some direction points at each piece
    assert (dirs @ ((up + side) / np.linalg.norm(up + side))).max() < np.cos(np.deg2rad(15))
    rest_distance[:] = 0.0  # the body explains everything: nothing to aim at
    assert len(directions_to_unexplained(root, 0.6, scan, rest_distance)) == 0


def test_parent_rotation_turns_a_rest_bone_as_the_posed_skeleton_does(body_model):
    from scipy.spatial.transform import Rotation

    from model.fitting import Skinner
    from model.limb_search import parent_rotation

    rng = np.random.default_rng(2)
    pose = torch.as_tensor(rng.uniform(-0.5, 0.5, (1, 69)), dtype=torch.float32)
    params = _params(pose)
    skin = Skinner(body_model)
    with torch.no_grad():
        rest = skin(params.betas, torch.zeros(1, 69), torch.zeros(1, 3), torch.zeros(1, 3), torch.ones(1, 1))[1][0]
        posed = skin(**params.as_kwargs())[1][0]
    parents = body_model.smpl.parents.numpy()
    for root, middle in ((16, 18), (2, 5)):  # left shoulder -> elbow, right hip -> knee
        world = parent_rotation(parents, params.global_orient[0].numpy(), pose[0].numpy(), root)
        own = Rotation.from_rotvec(pose[0, (root - 1) * 3:root * 3].numpy())
        bone = (world * own).apply((rest[middle] - rest[root]).numpy())
        np.testing.assert_allclose(bone, (posed[middle] - posed[root]).numpy(), atol=1e-4)


def test_most_gain_bounds_what_any_placement_of_the_limb_explains(body_model):
    # the bound lets search_limbs skip a limb that cannot gain: no placement may beat it (with settled=0, the
    # exact bound; by default distances under 3 cm are left to the refinement)
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from model.fitting import Skinner, _surface_indices
    from model.limb_search import limb_vertices, most_gain

    truth = torch.zeros(1, 69)
    truth[0, 16 * 3:16 * 3 + 3] = torch.tensor([0.0, 0.0, -1.8])  # right arm raised
    scan = posed_vertices(body_model, _params(truth))[::3].numpy()
    start = _params(torch.zeros(1, 69))
    surface = _surface_indices(body_model)[::4]
    skin = Skinner(body_model, surface)
    limb = LIMBS[3]  # right arm: root 17, middle 19
    members = limb_vertices(body_model, limb.root, surface)
    rest = np.setdiff1d(np.arange(len(surface)), members)
    rng = np.random.default_rng(0)
    n = 300
    pose = start.body_pose.repeat(n + 1, 1)
    pose[1:, (limb.root - 1) * 3:limb.root * 3] = torch.as_tensor(Rotation.random(n, random_state=1).as_rotvec(),
                                                                  dtype=torch.float32)
    pose[1:, (limb.middle - 1) * 3:limb.middle * 3] = torch.as_tensor(rng.uniform(-2.5, 2.5, (n, 3)),
                                                                      dtype=torch.float32)
    rep = lambda t: t.expand(n + 1, -1)
    with torch.no_grad():
        verts, joints = skin(rep(start.betas), pose, rep(start.global_orient), rep(start.transl), rep(start.scale))
    verts, joints = verts.numpy(), joints[0].numpy()
    rest_distance = cKDTree(verts[0][rest]).query(scan)[0]
    cap = 0.3
    explained = [np.minimum(np.minimum(rest_distance, cKDTree(v[members]).query(scan)[0]), cap).mean() for v in verts]
    bound = most_gain(scan, rest_distance, verts[0][members], joints[limb.root], joints[limb.middle], cap,
                      settled=0.0)
    gains = explained[0] - np.array(explained[1:])
    assert gains.max() > 0.01  # some placements do explain the raised arm
    assert gains.max() <= bound + 1e-9
    # a body already on the scan (within 3 cm everywhere): no limb is searched, nothing moves
    on_scan = posed_vertices(body_model, _params(truth))[::3]
    _, info = search_limbs(body_model, _params(truth), on_scan, "both")
    assert info["searched"] == [] and info["moved"] == []
    _, info = search_limbs(body_model, start, on_scan, "both")
    assert "right_arm" in info["searched"] and "right_arm" in info["moved"]


def test_a_forearm_folded_the_wrong_way_round_its_upper_arm_is_swung_onto_the_scan(body_model):
    # realval noisy 34, a boxer's guard: the upper arm held out where the scan has it, the forearm folded
    # down onto it where the scan's rises to a fist by the head. No candidate of the grid or aimed at the open
    # scan keeps that upper arm; the bone twisted where it is (``twisted_candidates``) swings the forearm up.
    from scipy.spatial.transform import Rotation

    from model.fitting import Skinner

    truth = torch.zeros(1, 69)
    truth[0, 48:51] = torch.tensor([0.0, 0.0, -0.9])  # right shoulder: upper arm out to the side
    truth[0, 54:57] = torch.as_tensor(_ELBOW_AXIS[18] * 1.4, dtype=torch.float32)  # forearm bent
    skin = Skinner(body_model, np.arange(body_model.smpl.lbs_weights.shape[0]))
    with torch.no_grad():
        rest = skin(torch.zeros(1, 10), torch.zeros(1, 69), torch.zeros(1, 3), torch.zeros(1, 3), torch.ones(1, 1))[1]
    bone = (rest[0, 19] - rest[0, 17]).numpy().astype(np.float64)
    root = Rotation.from_rotvec(truth[0, 48:51].numpy().astype(np.float64))
    d = root.apply(bone / np.linalg.norm(bone))
    start_pose = truth.clone()
    start_pose[0, 48:51] = torch.as_tensor((Rotation.from_rotvec(np.pi * d) * root).as_rotvec(),
                                           dtype=torch.float32)  # the same upper arm, the forearm swung half a turn round it
    params = _params(truth)
    scan = posed_vertices(body_model, params)[::3]
    forearm = _chain_vertices(body_model, (19, 21, 23))
    want = posed_vertices(body_model, params).numpy()[forearm]
    errors = {}
    for twists in (16, 0):
        found, info = search_limbs(body_model, _params(start_pose), scan, "both", twists=twists)
        errors[twists] = float(np.linalg.norm(posed_vertices(body_model, found).numpy()[forearm] - want, axis=1).mean())
    start_err = np.linalg.norm(posed_vertices(body_model, _params(start_pose)).numpy()[forearm] - want, axis=1).mean()
    # 0.9 cm with the twisted candidates; 5.1 without (the best aimed candidate moves the upper arm too)
    assert errors[16] < 0.02 and errors[16] < 0.5 * errors[0] and errors[0] < start_err, (errors, start_err)
