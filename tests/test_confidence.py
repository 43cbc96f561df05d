"""Per-vertex and per-point confidence (model.correspond.confidences): low where the scan cannot vouch for
the registration, on synthetic scans whose truth is known."""

import numpy as np
import trimesh

from model.correspond import nearest, scan_body_correspondences
from model.synthetic import make_bodies


def _body(body_model, seed=3):
    return make_bodies(body_model, 1, np.random.default_rng(seed), split="eval")[0]


def test_the_side_a_partial_scan_did_not_see_gets_low_confidence(body_model):
    body = _body(body_model)
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False)
    pts, face = trimesh.sample.sample_surface(mesh, 30000, seed=1)
    view = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])
    seen_pts = pts[mesh.face_normals[face] @ view > 0.1]  # a single view from +z
    corr = scan_body_correspondences(seen_pts, body.vertices)
    facing = mesh.vertex_normals @ view
    seen, hidden = facing > 0.5, facing < -0.5
    conf = corr.vertex_confidence
    assert conf.shape == (body_model.num_vertices,) and conf.dtype == np.float32
    area = np.zeros(len(conf))
    np.add.at(area, body.faces.ravel(), np.repeat(mesh.area_faces, 3) / 3)

    def mean(m):
        return (conf[m] * area[m]).sum() / area[m].sum()

    # by area: the hidden half is far below the seen one (thin parts, fingers, stay confident: their seen
    # side is within the confidence scale); on the trunk and thighs the hidden side is mostly near 0
    assert mean(seen) > 0.95 and mean(hidden) < 0.6
    trunk = np.isin(body_model.smpl.lbs_weights.numpy().argmax(1), [0, 1, 2, 3, 4, 5, 6, 9, 13, 14])
    assert np.median(conf[seen & trunk]) > 0.95 and np.median(conf[hidden & trunk]) < 0.3
    assert (corr.scan_confidence > 0.9).mean() > 0.95  # the seen points lie on the body


def test_clutter_points_get_zero_and_vertices_in_clutter_get_low(body_model):
    rng = np.random.default_rng(0)
    body = _body(body_model)
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False)
    pts = trimesh.sample.sample_surface(mesh, 20000, seed=2)[0]
    hand = body.vertices[int(np.argmax(body.vertices[:, 0]))]  # the vertex furthest along +x (a hand)
    near_hand = np.linalg.norm(pts - hand, axis=1) < 0.08
    bag = hand + rng.normal(0, 0.05, (3000, 3))  # a blob the hand is in, and the hand not seen
    far = body.vertices.max(0) + [0.6, 0.0, 0.0] + rng.normal(0, 0.05, (2000, 3))  # an object on its own
    scan = np.concatenate([pts[~near_hand], bag, far])
    known = np.r_[np.zeros((~near_hand).sum(), bool), np.ones(len(bag) + len(far), bool)]
    corr = scan_body_correspondences(scan, body.vertices, known_clutter=known)
    clutter = corr.scan_to_template < 0
    assert clutter[-len(far):].all() and (corr.scan_confidence[clutter] == 0).all()
    body_pts = ~known
    assert np.median(corr.scan_confidence[body_pts]) > 0.95
    in_bag = np.linalg.norm(body.vertices - hand, axis=1) < 0.04
    elsewhere = np.linalg.norm(body.vertices - hand, axis=1) > 0.3
    assert corr.vertex_confidence[in_bag].mean() < 0.3 < 0.9 < np.median(corr.vertex_confidence[elsewhere])


def test_chunked_nearest_is_the_plain_query():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    ref, query = rng.random((500, 3)), rng.random((2100, 3))
    d, i = nearest(cKDTree(ref), query, chunk=256)
    d0, i0 = cKDTree(ref).query(query)
    assert np.array_equal(i, i0) and np.allclose(d, d0, atol=1e-6)
