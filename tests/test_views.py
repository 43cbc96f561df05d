"""Single-view scans told from whole ones by visibility alone (model.views), on synthetic bodies."""

import numpy as np
import trimesh

from model.synthetic import ScanOptions, make_bodies, make_scan
from model.views import SINGLE_VIEW_SHARE, single_view, visible_share


def _surface(body, rng, n=40000):
    mesh = trimesh.Trimesh(body.vertices, body.faces, process=False)
    return np.asarray(trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))[0], np.float64)


def _depth_image(pts, camera, pixel=0.01):
    """What a depth camera far along ``camera`` returns: per 1 cm pixel, the nearest surface point."""
    u = np.cross(camera, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(camera, u)
    ij = np.floor(np.stack([pts @ u, pts @ v], 1) / pixel).astype(np.int64)
    order = np.lexsort((-(pts @ camera), ij[:, 1], ij[:, 0]))
    first = np.ones(len(order), bool)
    first[1:] = (np.diff(ij[order], axis=0) != 0).any(1)
    return pts[order[first]]


def test_a_body_seen_by_one_depth_camera_is_one_view_and_the_camera_is_found(body_model, rng):
    for body in make_bodies(body_model, 3, rng, split="eval"):
        pts = _surface(body, rng)
        camera = rng.standard_normal(3)
        camera[1] *= 0.3
        camera /= np.linalg.norm(camera)
        view = single_view(_depth_image(pts, camera))
        assert view.single, view.share
        assert float(view.direction @ camera) > np.cos(np.radians(30)), (view.direction, camera)
        # the whole body is not: from any direction only the side facing it is visible
        whole = single_view(pts)
        assert not whole.single and whole.share < SINGLE_VIEW_SHARE - 0.08, whole.share


def test_whole_scans_with_holes_noise_and_uneven_density_stay_whole(body_model, rng):
    for body in make_bodies(body_model, 3, rng, split="eval"):
        scan = make_scan(body, ScanOptions(num_points=8000, noise=0.004, holes=4, density=0.8), rng)
        assert not single_view(scan.points.astype(np.float64)).single


def test_visible_share_counts_only_the_front_layer():
    rng = np.random.default_rng(0)
    front = np.column_stack([rng.uniform(0, 1, 2000), rng.uniform(0, 1, 2000), np.zeros(2000)])
    back = front[:1000] - [0, 0, 0.2]  # hidden 20 cm behind the front sheet
    pts = np.concatenate([front, back])
    assert abs(visible_share(pts, np.array([0.0, 0.0, 1.0])) - 2000 / 3000) < 0.02
    # from behind: the back sheet, and only the front points in cells the back sheet leaves open
    assert 1000 / 3000 + 0.1 < visible_share(pts, np.array([0.0, 0.0, -1.0])) < 2000 / 3000 - 0.1


def test_the_generator_s_partial_scans_are_single_views_and_hide_what_the_body_occludes(body_model, rng):
    for body in make_bodies(body_model, 3, rng, split="eval"):
        scan = make_scan(body, ScanOptions(num_points=6000, noise=0.0, partial=True), rng)
        view = single_view(scan.points.astype(np.float64))
        assert view.single, view.share
        # seen from its own camera, every point is (nearly) the front-most of its pixel
        assert visible_share(scan.points.astype(np.float64), view.direction) > 0.9


def test_the_pipeline_takes_a_single_view_as_partial_unless_told_otherwise(body_model, rng):
    from model.pipeline import KINDS, RegistrationOptions, stage_scan_kind

    body = make_bodies(body_model, 1, rng, split="eval")[0]
    pts = _surface(body, rng)
    view = _depth_image(pts, np.array([0.6, 0.0, 0.8]))
    metrics = {}
    assert stage_scan_kind(view, RegistrationOptions(), metrics) == "partial"
    assert metrics["scan_kind"] == "partial" and metrics["single_view_share"] > SINGLE_VIEW_SHARE
    assert KINDS["partial"] == "scan_to_model"  # the hidden side is left free
    assert stage_scan_kind(pts, RegistrationOptions()) == "full"
    assert stage_scan_kind(view, RegistrationOptions(kind="full")) == "full"  # what the caller says wins
    assert stage_scan_kind(pts, RegistrationOptions(kind="cluttered")) == "cluttered"
