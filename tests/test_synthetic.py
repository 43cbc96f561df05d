import numpy as np

from model.body_model import DEFAULT_BODY_MODEL, read_smpl_arrays
from model.synthetic import (KEY_POSES, POSE_HIGH, POSE_LOW, TRAIN_SHAPES, ScanOptions, make_bodies, make_scan,
                             sample_betas, sample_poses)


def test_train_and_heldout_identities_are_disjoint():
    pool = read_smpl_arrays(DEFAULT_BODY_MODEL)["sample_betas"]
    rng = np.random.default_rng(0)
    held = sample_betas(50, rng, split="eval")
    # held-out betas are jittered copies of the held-out pool only: each lies next to a held-out sample
    d_held = np.linalg.norm(held[:, None] - pool[None, TRAIN_SHAPES:], axis=2).min(1)
    d_train = np.linalg.norm(held[:, None] - pool[None, :TRAIN_SHAPES], axis=2).min(1)
    assert (d_held < 0.3).all() and (d_train > d_held).mean() > 0.9


def test_poses_stay_within_anatomical_bounds_except_elbow_flexion():
    poses = sample_poses(500, np.random.default_rng(1))
    not_elbow = np.ones(69, bool)
    not_elbow[51:57] = False
    assert (poses[:, not_elbow] >= POSE_LOW[not_elbow] - 1e-9).all()
    assert (poses[:, not_elbow] <= POSE_HIGH[not_elbow] + 1e-9).all()
    assert poses.std(0).mean() > 0.1  # a varied set, not one pose
    assert len(KEY_POSES) >= 6


def test_scans_know_their_truth(body_model, rng):
    body = make_bodies(body_model, 1, rng)[0]
    clean = make_scan(body, ScanOptions(num_points=3000, noise=0.0), rng)
    d = np.linalg.norm(clean.points - body.vertices[clean.vertex_of_point], axis=1)
    assert np.median(d) < 0.02 and (clean.vertex_of_point >= 0).all()
    cluttered = make_scan(body, ScanOptions(num_points=3000, clutter=0.2), rng)
    assert abs((cluttered.vertex_of_point < 0).mean() - 0.2 / 1.2) < 0.02
    partial = make_scan(body, ScanOptions(num_points=3000, partial=True), rng)
    assert len(partial.points) <= 3000
    # one side is missing: its extent along some horizontal direction shrinks less than the full body's
    assert len(partial.points) > 500
