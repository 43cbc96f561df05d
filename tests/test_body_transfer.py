"""The template map between the shipped model and another SMPL-format model (model.body_transfer) when the
other model rests in a T pose, as real SMPL does: the map's T-pose start is what makes the map right."""

import numpy as np
import pytest

from model import body_transfer
from model.body_model import load_body_model
from model.body_transfer import compute_template_map, load_template_map
from model.pose_prior import load_pose_prior
from smpl_format import merged_model_arrays, write_t_pose_smpl_format_model

ABDUCTION = 0.95  # the target's arms at rest: 0.15 rad above where the T-pose start puts the shipped model's
ARM_JOINTS = [16, 17, 18, 19, 20, 21, 22, 23]  # shoulders to hands


@pytest.fixture(scope="module")
def t_pose_target(tmp_path_factory):
    path = tmp_path_factory.mktemp("tpose") / "SMPL_TPOSE.pkl"
    arrays = write_t_pose_smpl_format_model(path, ABDUCTION)
    return load_body_model(path), arrays


def map_errors(body_model, tmap) -> np.ndarray:
    """(S,) metres between where the map puts each target vertex on the shipped model's rest template and
    where it truly is there: the target's vertices are the shipped model's merged on a grid (tests/
    smpl_format.py), so each one's true place is the mean of the vertices merged into it (before the 5%
    shrink)."""
    truth = merged_model_arrays()["v_template"] / 0.95
    rest = body_model.v_template.detach().cpu().numpy().astype(np.float64)
    return np.linalg.norm(tmap.points_on(body_model.faces, rest) - truth, axis=1)


def test_a_t_pose_model_maps_onto_the_right_parts(body_model, t_pose_target, tmp_path, monkeypatch):
    target, arrays = t_pose_target
    prior = load_pose_prior()
    assert np.ptp(arrays["v_template"][:, 0]) > 1.2 * np.ptp(merged_model_arrays()["v_template"][:, 0])  # arms out
    arm = arrays["weights"][:, ARM_JOINTS].sum(1) > 0.5
    tmap = load_template_map(body_model, target, prior, directory=tmp_path)
    err = map_errors(body_model, tmap)
    assert tmap.rest_distance_m < 0.001, tmap.rest_distance_m
    assert np.percentile(err, 95) < 0.005 and np.median(err[arm]) < 0.0015, (np.percentile(err, 95),
                                                                          np.median(err[arm]))
    again = load_template_map(body_model, target, prior, directory=tmp_path)  # from the cache
    assert np.array_equal(again.triangles, tmap.triangles) and np.array_equal(again.barycentric, tmap.barycentric)
    # without the T-pose start (both starts from the rest A pose) the arms land off their place
    monkeypatch.setattr(body_transfer, "T_POSE_ABDUCTION", 0.0)
    a_only = map_errors(body_model, compute_template_map(body_model, target, prior))
    assert np.percentile(a_only, 95) > 0.008 and np.median(a_only[arm]) > 2 * np.median(err[arm]), (
        np.percentile(a_only, 95), np.median(a_only[arm]))
