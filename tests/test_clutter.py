"""Clutter found before the fit: a floor under the person and objects beside them, on synthetic scans."""

import numpy as np

from scipy.spatial import cKDTree

from model.clutter import (MIN_SOLID_THICKNESS, clutter_mask, component_mask, find_clutter, floor_mask, solid_pieces,
                          thinnest_spread)
from model.synthetic import ScanOptions, make_bodies, make_scan


def _body_scan(body_model, rng, **kw):
    body = make_bodies(body_model, 1, rng, split="eval")[0]
    return make_scan(body, ScanOptions(num_points=6000, noise=0.002, **kw), rng).points.astype(np.float64)


def test_a_floor_and_a_box_are_found_and_the_person_is_kept(body_model, rng):
    person = _body_scan(body_model, rng)
    lo = person.min(0)
    g = rng.uniform(-1, 1, (3000, 2))
    floor = np.stack([g[:, 0], np.full(3000, lo[1] - 0.01), g[:, 1]], 1) + [person[:, 0].mean(), 0, person[:, 2].mean()]
    box = rng.uniform(0, 0.35, (1500, 3)) + [person[:, 0].max() + 0.3, lo[1], person[:, 2].mean()]
    pts = np.concatenate([person, floor, box])
    mask = clutter_mask(pts)
    n = len(person)
    assert mask[n:n + 3000].mean() > 0.95 and mask[n + 3000:].mean() > 0.95
    assert mask[:n].mean() < 0.02


def test_a_clean_person_has_no_clutter_even_sitting_or_partial(body_model, rng):
    for kw in ({}, {"partial": True}):
        pts = _body_scan(body_model, rng, **kw)
        assert clutter_mask(pts).mean() < 0.02
    assert not floor_mask(pts).any()


def test_small_pieces_next_to_the_body_stay_far_ones_go(rng):
    blob = rng.uniform(-0.2, 0.2, (4000, 3))
    near = rng.normal(0, 0.01, (100, 3)) + [0.3, 0, 0]  # ~8 cm from the blob's edge: a limb in a partial view
    far = rng.normal(0, 0.01, (100, 3)) + [1.5, 0, 0]
    mask = component_mask(np.concatenate([blob, near, far]), link=0.04)
    assert not mask[:4100].any() and mask[4100:].all()


def _posed(body_model, pose):
    import torch

    from model.fitting import BodyParams, posed_vertices

    params = BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.zeros(1, 3),
                        transl=torch.zeros(1, 3), scale=torch.ones(1, 1))
    return posed_vertices(body_model, params).numpy().astype(np.float64)


def _box_surface(rng, corner, side=0.35, n=1500):
    """Points on the five faces of a box that a scanner sees (not the one on the floor)."""
    face = rng.integers(5, size=n)
    uv = rng.uniform(0, side, (n, 2))
    pts = np.zeros((n, 3))
    axes = [(0, 1, 2, 0.0), (0, 1, 2, side), (2, 1, 0, 0.0), (2, 1, 0, side), (0, 2, 1, side)]
    for i, (a, b, c, at) in enumerate(axes):
        m = face == i
        pts[m, a], pts[m, b], pts[m, c] = uv[m, 0], uv[m, 1], at
    return pts + corner


def test_an_object_touching_the_foot_is_solid_and_the_person_is_not(body_model, rng):
    import torch

    body = _posed(body_model, torch.zeros(1, 69))
    person = body[::2]
    lo = person.min(0)
    foot = person[person[:, 1] < lo[1] + 0.05]
    box = _box_surface(rng, [foot[:, 0].max() - 0.02, lo[1], foot[:, 2].mean() - 0.17])  # against the foot
    pts = np.concatenate([person, box])
    assert clutter_mask(pts)[len(person):].mean() < 0.5  # it touches the person: the cues before the fit keep it
    found = solid_pieces(pts, body)
    assert found[len(person):].mean() > 0.8 and not found[:len(person)].any()


def test_a_limb_the_fit_left_elsewhere_is_not_taken_for_an_object(body_model):
    import torch

    raised = torch.zeros(1, 69)
    raised[0, 16 * 3 + 2] = -1.8  # the scan's right arm is raised; the registered body's hangs down
    raised[0, 1 * 3 + 0] = -1.2  # and its right leg kicks forward
    scan = _posed(body_model, raised)[::2]
    body = _posed(body_model, torch.zeros(1, 69))
    far = cKDTree(body).query(scan)[0] > 0.06
    assert far.mean() > 0.05  # much of the scan is left unexplained
    assert not solid_pieces(scan, body).any()


def _front_view(points: np.ndarray, cell: float = 0.015, depth: float = 0.03) -> np.ndarray:
    """The points an orthographic camera on +Z sees: within ``depth`` of the nearest in their pixel."""
    key = np.floor(points[:, :2] / cell).astype(np.int64) @ np.array([100003, 1])
    front = np.full(key.max() - key.min() + 1, -np.inf)
    np.maximum.at(front, key - key.min(), points[:, 2])
    return points[points[:, 2] >= front[key - key.min()] - depth]


def _hand_apart_scene(body_model, rng):
    """A person seen from the front with the left arm out, its forearm hidden (the hand a piece apart),
    and a solid box beside them: (points (N, 3), number of person points, hand mask over them)."""
    import torch
    import trimesh

    pose = torch.zeros(1, 69)
    pose[0, 15 * 3 + 2] = 0.8  # the left arm out to the side
    verts = _posed(body_model, pose)
    mesh = trimesh.Trimesh(verts, body_model.faces, process=False)
    surface, face = trimesh.sample.sample_surface(mesh, 40000, seed=1)
    w = body_model.smpl.lbs_weights.detach().numpy()[body_model.faces[face, 0]]
    hidden = w[:, 18] > 0.4  # the forearm, as if something in front of it hid it from the camera
    hand = (w[:, 20] + w[:, 22] > 0.5) & ~hidden
    person = _front_view(surface[~hidden])
    hand_pts = _front_view(surface[hand])
    box = rng.uniform(0, 0.35, (1500, 3)) + [verts[:, 0].min() - 0.6, verts[:, 1].min(), -0.2]
    pts = np.concatenate([person, box])
    is_hand = cKDTree(hand_pts).query(person)[0] < 1e-9
    return pts, len(person), is_hand


def test_a_hand_seen_apart_from_its_arm_is_a_thin_piece_and_a_box_is_not(body_model, rng):
    pts, n, is_hand = _hand_apart_scene(body_model, rng)
    person, box = pts[:n], pts[n:]
    found = find_clutter(pts)
    assert is_hand.mean() > 0.005
    # both are apart from the person's piece; the hand is thin (a patch of surface), the box solid
    assert found.clutter[:n][is_hand].all() and found.clutter[n:].all()
    assert found.thin[:n][is_hand].mean() > 0.95 and not found.thin[n:].any()
    assert not found.thin[:n][~is_hand].any() and found.clutter[:n][~is_hand].mean() < 0.01
    assert thinnest_spread(box) > MIN_SOLID_THICKNESS > thinnest_spread(person[is_hand])


def test_a_single_view_fits_a_hand_seen_apart_as_the_persons_and_keeps_the_box_as_clutter(engine, body_model, rng):
    from model.pipeline import RegistrationOptions, register_scan
    from model.scan_io import Scan

    pts, n, is_hand = _hand_apart_scene(body_model, rng)
    quick = dict(screen_yaws=4, max_retries=0, tilt_retry=False, limb_search=False)
    reg = register_scan(engine, Scan(points=pts, faces=None, normals=None, file_type="ply"),
                        RegistrationOptions(**quick))
    labels = reg.correspondences.scan_to_template
    assert reg.metrics["scan_kind"] == "partial"
    assert reg.metrics["person_apart_fraction"] >= 0.9 * is_hand.sum() / len(pts)
    assert (labels[:n][is_hand] >= 0).all() and (labels[:n] >= 0).mean() > 0.99  # before: the hand was -1
    assert (labels[n:] < 0).all()
    # the fit reaches the hand: it fits the pieces apart after the network (20 cm off when it did not)
    assert cKDTree(reg.vertices).query(pts[:n][is_hand])[0].mean() < 0.03


def test_a_floor_a_small_share_of_a_dense_scan_is_found_under_every_person(body_model):
    # 3000 floor points under a 60,000-point person (realval clutter 8 and 32: a dense mesh on a floor):
    # a plane a few degrees off through the feet and part of the floor outnumbers the level floor and fails
    # as a floor; the level plane must still be tried (it was not on 2 of these 12 people)
    missed = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        body = make_bodies(body_model, 1, rng, split="eval")[0]
        person = make_scan(body, ScanOptions(num_points=60000, noise=0.0), rng).points.astype(np.float64)
        lo = person.min(0)
        g = rng.uniform(-1, 1, (3000, 2))
        floor = np.stack([g[:, 0] + person[:, 0].mean(), np.full(3000, lo[1] - 0.01), g[:, 1] + person[:, 2].mean()], 1)
        mask = floor_mask(np.concatenate([person, floor]))
        if not (mask[len(person):].all() and mask[:len(person)].mean() < 0.01):
            missed.append(seed)
    assert not missed
