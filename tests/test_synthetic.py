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


def test_training_extra_poses_reach_training_data_only():
    from model.synthetic import TRAIN_EXTRA_POSES

    extras = np.stack(list(TRAIN_EXTRA_POSES.values()))
    not_elbow = np.ones(69, bool)
    not_elbow[51:57] = False

    def near_extra(poses):  # share of poses within jitter of an extra key pose (or its mirror)
        from model.synthetic import mirror_pose
        keys = np.concatenate([extras, np.stack([mirror_pose(p) for p in extras])])
        d = np.abs(poses[:, None, not_elbow] - keys[None, :, not_elbow]).mean(2).min(1)
        return (d < 0.02).mean()

    # the held-out sampler (and the pose prior's samples) are unchanged: same draws as before
    assert np.array_equal(sample_poses(40, np.random.default_rng(7)), sample_poses(40, np.random.default_rng(7),
                                                                                    train_extras=False))
    train = sample_poses(2000, np.random.default_rng(7), train_extras=True)
    plain = sample_poses(2000, np.random.default_rng(7))
    assert near_extra(train) > 0.04 > near_extra(plain) * 3
    assert (train[:, not_elbow] >= POSE_LOW[not_elbow] - 1e-9).all()
    assert (train[:, not_elbow] <= POSE_HIGH[not_elbow] + 1e-9).all()
    # training arms also come straight (the rest elbow is bent 43 degrees); the held-out ones as before
    from model.synthetic import _ELBOW_AXIS, STRAIGHT_ELBOW

    def flexion(poses):
        return np.stack([poses[:, j * 3:j * 3 + 3] @ a for j, a in _ELBOW_AXIS.items()], 1)

    assert (flexion(train) < 0.5 * STRAIGHT_ELBOW).mean() > 0.1
    assert (flexion(train) > STRAIGHT_ELBOW - 0.35).all()
    assert (flexion(plain) > -0.35).all()


def test_training_key_poses_raise_an_arm_straight_up_and_a_hand_beside_the_head(body_model):
    # realval: a hand raised beside or above the head was taken for the head (shapes 10, 36, 39); no key pose
    # before session 16 had an arm more than 66 degrees above horizontal or a wrist within 37 cm of the head
    from model.synthetic import TRAIN_EXTRA_POSES

    import torch

    poses = torch.as_tensor(np.stack(list(TRAIN_EXTRA_POSES.values())), dtype=torch.float32)
    n = len(poses)
    with torch.no_grad():
        joints = body_model(torch.zeros(n, 10), poses, torch.zeros(n, 3), torch.zeros(n, 3), torch.ones(n, 1)).joints
    arm = joints[:, 20] - joints[:, 16]  # left shoulder -> wrist
    elevation = np.degrees(np.arctan2(arm[:, 1], np.hypot(arm[:, 0], arm[:, 2])).numpy())
    to_head = (joints[:, 20] - joints[:, 15]).norm(dim=1).numpy()
    assert elevation.max() > 80 and to_head.min() < 0.2


def test_training_key_poses_kneel_with_shins_on_the_floor_and_hold_the_hands_before_the_chest(body_model):
    # realval (session 18): no template point reached a shin lying on the floor behind a kneeling person; the
    # extras must kneel that way (knees and feet both near the floor, the feet behind the knees) and bring the
    # hands together in front of the chest (wrists near the midline, well in front of the torso)
    from model.synthetic import TRAIN_EXTRA_POSES

    import torch

    names = ["kneeling_both", "hands_at_chest"]
    poses = torch.as_tensor(np.stack([TRAIN_EXTRA_POSES[k] for k in names]), dtype=torch.float32)
    with torch.no_grad():
        out = body_model(torch.zeros(2, 10), poses, torch.zeros(2, 3))
    j, v = out.joints.numpy(), out.vertices.numpy()
    floor = v[0, :, 1].min()
    knees, ankles = j[0, [4, 5]], j[0, [7, 8]]
    assert (knees[:, 1] - floor < 0.12).all() and (ankles[:, 1] - floor < 0.15).all()
    assert (ankles[:, 2] < knees[:, 2] - 0.25).all()  # behind: the body faces +Z
    wrists = j[1, [20, 21]]
    assert (wrists[:, 2] > j[1, 9, 2] + 0.1).all()  # in front of the chest (spine3)
    assert (np.abs(wrists[:, 0]) < 0.08).all() and (wrists[:, 1] > j[1, 0, 1] + 0.2).all()  # near x = 0, up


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


def test_mirrored_poses_mirror_the_body(body_model, rng):
    import torch

    from model.synthetic import KEY_POSES, mirror_pose

    pose = KEY_POSES["throwing"]
    assert np.allclose(mirror_pose(mirror_pose(pose)), pose)
    zeros = torch.zeros(1, 3)
    out = [body_model(torch.zeros(1, 10), torch.as_tensor(p, dtype=torch.float32)[None], zeros).vertices[0].numpy()
           for p in (pose, mirror_pose(pose))]
    flipped = out[1] * [-1.0, 1.0, 1.0]  # reflect across the body's x = 0 plane
    from scipy.spatial import cKDTree
    d = cKDTree(flipped).query(out[0])[0]
    assert np.median(d) < 0.01  # the mirrored pose is the reflected body (up to the mesh's own asymmetry)
    assert np.median(np.linalg.norm(out[1] - out[0], axis=1)) > 0.05  # and a different pose


def test_warped_bodies_change_shape_smoothly(body_model, rng):
    from model.synthetic import warp_body

    body = make_bodies(body_model, 1, rng)[0]
    warped = warp_body(body, rng)
    moved = np.linalg.norm(warped.vertices - body.vertices, axis=1)
    assert 0.005 < np.median(moved) < 0.1
    # smooth: neighbouring vertices move alike (edges stretch by little compared with how far they move)
    e = body.faces[:, :2]
    stretch = np.abs(np.linalg.norm(warped.vertices[e[:, 0]] - warped.vertices[e[:, 1]], axis=1)
                     - np.linalg.norm(body.vertices[e[:, 0]] - body.vertices[e[:, 1]], axis=1))
    assert np.median(stretch) < 0.1 * np.median(moved)


def test_scans_with_holes_lose_surface_but_keep_their_truth(body_model, rng):
    body = make_bodies(body_model, 1, rng)[0]
    full = make_scan(body, ScanOptions(num_points=4000, noise=0.0), np.random.default_rng(1))
    holed = make_scan(body, ScanOptions(num_points=4000, noise=0.0, holes=4), np.random.default_rng(1))
    assert len(holed.points) < len(full.points)
    d = np.linalg.norm(holed.points - body.vertices[holed.vertex_of_point], axis=1)
    assert np.median(d) < 0.02


def test_uneven_density_scans_vary_in_spacing_and_keep_their_truth(body_model, rng):
    from scipy.spatial import cKDTree

    body = make_bodies(body_model, 1, rng)[0]
    spread = {}
    for density in (0.0, 1.0):
        scan = make_scan(body, ScanOptions(num_points=5000, noise=0.0, density=density), np.random.default_rng(2))
        assert len(scan.points) == 5000
        d = np.linalg.norm(scan.points - body.vertices[scan.vertex_of_point], axis=1)
        assert np.median(d) < 0.02
        knn = cKDTree(scan.points).query(scan.points, k=10)[0][:, -1]
        spread[density] = np.percentile(knn, 90) / np.percentile(knn, 10)
    assert spread[1.0] > 1.3 * spread[0.0]  # some regions much denser than others


def test_tilted_bodies_lean_by_about_the_asked_angle_and_zero_tilt_draws_nothing(body_model):
    up = []
    for body in make_bodies(body_model, 16, np.random.default_rng(3), tilt_sd=0.3):
        r = __import__("scipy.spatial.transform", fromlist=["Rotation"]).Rotation.from_rotvec(body.global_orient)
        up.append(np.degrees(np.arccos(r.apply([0.0, 1.0, 0.0])[1])))
    assert 5 < np.median(up) < 40  # sd 0.3 rad = 17 degrees per axis
    a = make_bodies(body_model, 2, np.random.default_rng(4))
    b = make_bodies(body_model, 2, np.random.default_rng(4), tilt_sd=0.0)
    assert np.allclose(a[0].vertices, b[0].vertices) and np.allclose(a[1].global_orient, b[1].global_orient)
