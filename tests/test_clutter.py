"""Clutter found before the fit: a floor under the person and objects beside them, on synthetic scans."""

import numpy as np

from model.clutter import clutter_mask, component_mask, floor_mask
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
