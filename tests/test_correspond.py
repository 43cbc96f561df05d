import numpy as np

from model.correspond import scan_body_correspondences, scan_to_scan
from model.synthetic import ScanOptions, make_bodies, make_scan


def test_scan_body_correspondences_match_truth_and_flag_clutter(body_model, rng):
    body = make_bodies(body_model, 1, rng)[0]
    scan = make_scan(body, ScanOptions(num_points=4000, noise=0.0, clutter=0.2), rng)
    corr = scan_body_correspondences(scan.points, body.vertices)
    body_pts = scan.vertex_of_point >= 0
    # clutter far from the body is refused; body points find a vertex within 2 cm of their true one
    assert 0.2 < corr.clutter_threshold < 0.35  # 16% of an adult's height
    far = ~body_pts & (np.linalg.norm(scan.points[:, None] - body.vertices[None, ::50], axis=2).min(1) > 0.4)
    assert far.sum() > 50 and (corr.scan_to_template[far] == -1).all()
    assert (corr.scan_to_template[body_pts] >= 0).mean() > 0.99
    d = np.linalg.norm(body.vertices[corr.scan_to_template[body_pts]] - body.vertices[scan.vertex_of_point[body_pts]], axis=1)
    assert np.median(d) < 0.02
    assert corr.template_to_scan.shape == (body_model.num_vertices,) and corr.template_to_scan.dtype == np.int32


def test_scan_to_scan_through_the_body(body_model, rng):
    a_body, b_body = make_bodies(body_model, 2, rng)
    a = make_scan(a_body, ScanOptions(num_points=3000, noise=0.0), rng)
    b = make_scan(b_body, ScanOptions(num_points=3000, noise=0.0), rng)
    ca = scan_body_correspondences(a.points, a_body.vertices)
    cb = scan_body_correspondences(b.points, b_body.vertices)
    a_to_b, b_to_a = scan_to_scan(ca, cb)
    assert a_to_b.shape == (3000,) and b_to_a.shape == (3000,)
    truth = b_body.vertices[a.vertex_of_point]
    err = np.linalg.norm(b.points[a_to_b] - truth, axis=1)
    assert np.mean(err) < 0.03


def test_known_clutter_is_refused_unless_it_touches_the_body(body_model, rng):
    body = make_bodies(body_model, 1, rng)[0]
    scan = make_scan(body, ScanOptions(num_points=3000, noise=0.0), rng)
    known = np.zeros(len(scan.points), bool)
    moved = scan.points.copy()
    moved[:100] = body.vertices[rng.choice(len(body.vertices), 100, replace=False)]
    known[:100] = True  # flagged before the fit but on the body (a foot on the floor): kept
    moved[100:200] += [0.0, 0.0, 0.06]  # 6 cm off, within the distance threshold, flagged before the fit
    known[100:200] = True
    corr = scan_body_correspondences(moved, body.vertices, known_clutter=known)
    assert (corr.scan_to_template[:100] >= 0).all()
    from scipy.spatial import cKDTree
    off = 100 + np.flatnonzero(cKDTree(body.vertices).query(moved[100:200])[0] > 0.03)  # not moved onto a part
    assert len(off) > 30 and (corr.scan_to_template[off] == -1).all()
    # body vertices never match a point labelled clutter
    assert not np.isin(corr.template_to_scan, off).any()


def test_quality_flags_a_bad_registration(body_model, rng):
    from model.correspond import registration_quality

    a, b = make_bodies(body_model, 2, rng)
    scan = make_scan(a, ScanOptions(num_points=4000, noise=0.002), rng)
    good = registration_quality(scan.points, a.vertices, scan_body_correspondences(scan.points, a.vertices))
    wrong = b.vertices - b.vertices.mean(0) + a.vertices.mean(0)  # another pose and shape in the same place
    bad = registration_quality(scan.points, wrong, scan_body_correspondences(scan.points, wrong))
    assert good["ok"] and good["scan_within_2cm"] > 0.95 and good["labelled_clutter"] < 0.01
    assert not bad["ok"] and bad["scan_within_2cm"] < good["scan_within_2cm"] - 0.3


def test_a_limb_the_fit_left_off_the_scan_keeps_its_points_and_lowers_the_coverage(body_model, rng):
    # the fitted body's forearm and hand 20 cm off the scan's: their scan points are a fit error, not clutter,
    # so they keep a correspondence (labelled -1 they would lose it), and the quality shows the miss
    import torch
    from scipy.spatial import cKDTree

    from model.correspond import registration_quality
    from model.synthetic import KEY_POSES, SyntheticBody

    pose = torch.as_tensor(KEY_POSES["t_pose"], dtype=torch.float32)[None]
    with torch.no_grad():
        v = body_model(torch.zeros(1, 10), pose, torch.zeros(1, 3)).vertices[0].numpy().astype(np.float64)
    body = SyntheticBody(np.zeros(10), pose[0].numpy(), np.zeros(3), v, body_model.faces)
    scan = make_scan(body, ScanOptions(num_points=4000, noise=0.0), rng)
    verts = body.vertices.copy()
    hand = verts[:, 0] > 0.6 * verts[:, 0].max()  # one forearm and hand, held out to the side
    verts[hand] += [0.0, 0.2, 0.0]
    corr = scan_body_correspondences(scan.points, verts)
    on_hand = np.isin(scan.vertex_of_point, np.flatnonzero(hand))
    off = on_hand & (cKDTree(verts).query(scan.points)[0] > 0.15)
    assert off.sum() > 10 and (corr.scan_to_template[off] >= 0).all()
    quality = registration_quality(scan.points, verts, corr)
    assert quality["labelled_clutter"] < 0.005 and quality["scan_within_2cm"] < 1.0 - 0.5 * off.mean()


def test_points_known_to_be_the_person_take_their_nearest_vertex_however_far(body_model, rng):
    body = make_bodies(body_model, 1, rng)[0]
    scan = make_scan(body, ScanOptions(num_points=3000, noise=0.0), rng)
    moved = scan.points.copy()
    moved[:150] += [0.0, 2.5, 0.0]  # far above the head: past the distance threshold
    person = np.zeros(len(moved), bool)
    person[:150] = True
    assert (scan_body_correspondences(moved, body.vertices).scan_to_template[:150] == -1).all()
    corr = scan_body_correspondences(moved, body.vertices, known_clutter=np.zeros(len(moved), bool),
                                     known_person=person)
    from scipy.spatial import cKDTree
    assert (corr.scan_to_template[:150] == cKDTree(body.vertices).query(moved[:150])[1]).all()
    assert (corr.scan_to_template[150:] >= 0).mean() > 0.99
