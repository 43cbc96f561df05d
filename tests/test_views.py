"""Single-view scans told from whole ones by visibility alone (model.views), on synthetic bodies."""

from types import SimpleNamespace

import numpy as np
import trimesh

from model.synthetic import ScanOptions, make_bodies, make_scan
from model.views import SINGLE_VIEW_SHARE, silhouette_overshoot, single_view, visible_mask, visible_share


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
    kind, axis = stage_scan_kind(view, RegistrationOptions(), metrics)
    assert kind == "partial" and abs(float(axis @ [0.6, 0.0, 0.8])) > np.cos(np.radians(30))
    assert metrics["scan_kind"] == "partial" and metrics["single_view_share"] > SINGLE_VIEW_SHARE
    assert KINDS["partial"] == "scan_to_model"  # the hidden side is left free
    assert stage_scan_kind(pts, RegistrationOptions()) == ("full", None)
    assert stage_scan_kind(view, RegistrationOptions(kind="full")) == ("full", None)  # what the caller says wins
    assert stage_scan_kind(pts, RegistrationOptions(kind="cluttered")) == ("cluttered", None)
    assert stage_scan_kind(view, RegistrationOptions(kind="partial"))[1] is not None


def _arms_down_view_and_t_pose(body_model, rng):
    """A body with its arms down, one view of it (camera axis, depth-image points) and the same body in T pose."""
    import torch

    from model.synthetic import KEY_POSES

    poses = torch.as_tensor(np.stack([KEY_POSES["arms_down"], KEY_POSES["t_pose"]]), dtype=torch.float32)
    with torch.no_grad():
        seen, other = body_model(torch.zeros(2, 10), poses, torch.zeros(2, 3)).vertices.numpy().astype(np.float64)
    camera = np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    view = _depth_image(_surface(SimpleNamespace(vertices=seen, faces=body_model.faces), rng, 20000), camera)
    return seen, other, camera, view


def test_a_body_that_sticks_out_of_a_single_view_s_silhouette_is_told_from_one_inside_it(body_model, rng):
    # a body posed as seen stays inside the view's silhouette; one with its arms out to the side reaches where
    # the camera saw nothing; either way along the view axis
    seen, other, camera, view = _arms_down_view_and_t_pose(body_model, rng)
    for axis in (camera, -camera):
        inside, outside = silhouette_overshoot(seen, view, axis), silhouette_overshoot(other, view, axis)
        assert inside < 0.008 and outside > 0.03, (inside, outside)


def test_body_score_counts_the_silhouette_overshoot_only_for_a_single_view(body_model, rng):
    # the score that compares orientations: for a single view a body reaching out of the silhouette pays for it
    from model.pipeline import body_score

    seen, other, camera, view = _arms_down_view_and_t_pose(body_model, rng)
    inside, outside = body_score(seen, view, "partial", camera), body_score(other, view, "partial", camera)
    assert inside.score < outside.score and inside.coverage > 0.9 > outside.coverage, (inside, outside)
    assert outside.overshoot > 0.03
    plain = body_score(other, view, "partial")
    assert plain.overshoot is None and abs(outside.score - plain.score - outside.overshoot) < 1e-9


def test_sparse_points_are_hidden_by_the_surface_they_sample_not_by_each_other():
    # two parallel sheets seen face on, 10 cm apart: vertices too sparse (one per 5 cm) to hide each other in a
    # 2 cm z-buffer are all "seen" on their own, and the far sheet's are hidden once the near sheet's dense
    # surface stands in front of them
    grid = np.stack(np.meshgrid(np.arange(0, 1, 0.05), np.arange(0, 1, 0.05)), -1).reshape(-1, 2)
    near = np.column_stack([grid, np.full(len(grid), 0.1)])
    far = np.column_stack([grid + 0.025, np.zeros(len(grid))])  # never in a near vertex's square
    fine = np.stack(np.meshgrid(np.arange(0, 1.05, 0.005), np.arange(0, 1.05, 0.005)), -1).reshape(-1, 2)
    surface = np.column_stack([fine, np.full(len(fine), 0.1)])
    camera = np.array([0.0, 0.0, 1.0])
    vertices = np.concatenate([near, far])
    assert visible_mask(vertices, camera).all()  # sparse: no square holds both sheets
    seen = visible_mask(vertices, camera, occluders=surface)
    assert seen[: len(near)].all() and not seen[len(near):].any()
    # without occluders the points hide each other as before
    assert np.array_equal(visible_mask(vertices, camera), visible_mask(vertices, camera, occluders=vertices))
