"""Large scans (issue 9, item 7): the steps over every point of a scan of millions (the voxel filter, the
pre-fit clutter finder, the correspondences) give the answers they gave before, the cheap way."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import model.grid as grid
from model.clutter import clutter_mask, floor_mask
from model.correspond import scan_body_correspondences
from model.grid import first_in_cell, nearest_labels
from model.pipeline import stage_working_points
from model.synthetic import ScanOptions, make_bodies, make_scan


def _old_working_points(points, faces=None, max_points=10000, voxel=0.005, seed=0):
    """stage_working_points as it was (np.unique over rows), the reference."""
    import trimesh

    rng = np.random.default_rng(seed)
    pts = np.asarray(points, dtype=np.float64)
    if faces is not None and len(faces) > 0:
        mesh = trimesh.Trimesh(pts, faces, process=False)
        pts = np.concatenate([trimesh.sample.sample_surface(mesh, 3 * max_points, seed=seed)[0], pts])
    _, first = np.unique(np.floor(pts / voxel).astype(np.int64), axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) > max_points:
        pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
    return pts


@pytest.fixture(scope="module")
def big_body(body_model):
    rng = np.random.default_rng(11)
    body = make_bodies(body_model, 1, rng, split="eval")[0]
    return body, make_scan(body, ScanOptions(num_points=400_000, noise=0.002), rng).points.astype(np.float64)


def test_first_in_cell_is_the_row_unique_on_every_path(monkeypatch):
    rng = np.random.default_rng(0)
    for cells in (rng.integers(-30, 30, (50_000, 3)), rng.integers(0, 3, (1000, 3)),
                  np.c_[rng.integers(0, 2, 500), rng.integers(-10**6, 10**6, (500, 2))]):
        want = np.sort(np.unique(cells, axis=0, return_index=True)[1])
        assert np.array_equal(first_in_cell(cells), want)          # dense (or the sort for the wide one)
        monkeypatch.setattr(grid, "DENSE_CELLS", 0)
        assert np.array_equal(first_in_cell(cells), want)          # 1-D sort of packed keys
        monkeypatch.setattr(grid, "MAX_KEY", 1)
        assert np.array_equal(first_in_cell(cells), want)          # rows that cannot be packed
        monkeypatch.undo()
    assert len(first_in_cell(np.zeros((0, 3), np.int64))) == 0


def test_working_points_are_the_same_as_before(big_body):
    body, pts = big_body
    norm = (pts - (pts.max(0) + pts.min(0)) / 2) / np.ptp(pts, 0).max()
    new, old = stage_working_points(norm), _old_working_points(norm)
    assert len(new) == 10000 and np.array_equal(new, old)
    few = norm[::200]                                               # fewer cells than max_points
    assert np.array_equal(stage_working_points(few), _old_working_points(few))
    verts = (body.vertices - pts.min(0)) / np.ptp(pts, 0).max()     # a mesh: resampled, then filtered
    assert np.array_equal(stage_working_points(verts, body.faces), _old_working_points(verts, body.faces))


def test_nearest_labels_equal_the_tree_query_and_query_few_points(big_body, monkeypatch):
    _, person = big_body
    rng = np.random.default_rng(1)
    box = rng.uniform(0, 0.3, (20_000, 3)) + person.max(0) * [1, 0, 0] + [0.2, 0.0, 0.0]
    pts = np.concatenate([person, box])
    sub = pts[::20]
    labels = np.r_[np.zeros(len(person), np.int8), np.ones(len(box), np.int8)][::20]
    asked = []
    real = grid.cKDTree

    class Counting(real):
        def query(self, x, *a, **kw):
            asked.append(len(x))
            return super().query(x, *a, **kw)

    monkeypatch.setattr(grid, "cKDTree", Counting)
    got = nearest_labels(sub, labels, pts, cell=0.04)
    want = labels[cKDTree(sub).query(pts)[1]]
    assert np.array_equal(got, want) and got[len(person):].all() and not got[:len(person)].any()
    assert sum(asked) < 0.05 * len(pts), asked                      # the grid answered the rest
    assert np.array_equal(nearest_labels(sub, labels, pts, cell=1e-9), want)  # unpackable grid: all queried
    split = (sub[:, 0] > np.median(sub[:, 0])).astype(np.int8)       # two labels meeting along a plane
    assert np.array_equal(nearest_labels(sub, split, pts, cell=0.04), split[cKDTree(sub).query(pts)[1]])
    noise = rng.uniform(-1, 2, (5000, 3))                           # points far from any sample
    assert np.array_equal(nearest_labels(sub, labels, noise, cell=0.04), labels[cKDTree(sub).query(noise)[1]])
    assert (nearest_labels(sub, np.full(len(sub), 7), pts, 0.04) == 7).all()


def test_clutter_on_a_large_scene_matches_the_full_search(big_body):
    _, person = big_body
    rng = np.random.default_rng(2)
    lo, mid = person.min(0), person.mean(0)
    g = rng.uniform(-1, 1, (150_000, 2))
    floor = np.c_[g[:, 0] + mid[0], np.full(len(g), lo[1] - 0.01), g[:, 1] + mid[2]]
    box = rng.uniform(0, 0.35, (30_000, 3)) + [person[:, 0].max() + 0.3, lo[1], mid[2]]
    pts = np.concatenate([person, floor, box])
    mask = clutter_mask(pts)
    n = len(person)
    assert mask[n:n + len(floor)].mean() > 0.99 and mask[n + len(floor):].mean() > 0.95
    assert mask[:n].mean() < 0.02
    # the floor found on a subsample is the floor the whole scan gives
    full = floor_mask(pts, max_points=len(pts))
    assert (floor_mask(pts) != full).mean() < 0.001


def test_every_point_of_a_large_scan_gets_its_exact_correspondence(big_body):
    body, pts = big_body
    pts = np.concatenate([pts, pts[:1000] + [0.0, 0.0, 1.0]])      # some clutter too
    corr = scan_body_correspondences(pts, body.vertices)
    assert corr.scan_to_template.shape == (len(pts),)
    dist, vertex = cKDTree(body.vertices).query(pts)
    body_pts = dist <= corr.clutter_threshold
    assert np.array_equal(corr.scan_to_template[body_pts], vertex[body_pts])
    assert (corr.scan_to_template[~body_pts] == -1).all() and (~body_pts).sum() >= 900
    person = np.flatnonzero(body_pts)
    d_ref, near_ref = cKDTree(pts[person]).query(body.vertices, k=8)
    assert np.array_equal(corr.template_to_scan, person[near_ref[:, 0]])
    assert corr.vertex_confidence.shape == (len(body.vertices),) and np.isfinite(corr.vertex_confidence).all()
