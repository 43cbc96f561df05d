import numpy as np

from model.template import NUM_SEGMENTS, NUM_TEMPLATE_POINTS, build_template


def test_template_is_690_distinct_vertices_in_16_nonempty_segments(template, body_model):
    assert template.indices.shape == (NUM_TEMPLATE_POINTS,)
    assert len(np.unique(template.indices)) == NUM_TEMPLATE_POINTS
    assert template.indices.max() < body_model.num_vertices
    counts = np.bincount(template.segments, minlength=NUM_SEGMENTS)
    assert len(counts) == NUM_SEGMENTS and counts.min() >= 5


def test_template_covers_the_body_evenly(template, body_model):
    from scipy.spatial import cKDTree

    d, _ = cKDTree(template.points).query(body_model.v_template.numpy())
    assert d.max() < 0.08  # no body vertex is more than 8 cm from a template point


def test_segments_are_compact_regions(template):
    for s in range(NUM_SEGMENTS):
        pts = template.points[template.segments == s]
        assert np.linalg.norm(pts - pts.mean(0), axis=1).mean() < 0.2


def test_build_is_deterministic_and_matches_the_checkpoint(template, body_model):
    again = build_template(body_model.v_template.numpy(), body_model.faces)
    assert again.fingerprint == template.fingerprint
    from model.checkpoint import load_checkpoint

    assert load_checkpoint().template.fingerprint == template.fingerprint
