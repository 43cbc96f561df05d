import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from model.anny_smpl import SMPL_PARENTS, anny_bone_to_smpl_joint
from model.body_model import DEFAULT_BODY_MODEL, UnsafePickle, load_body_model, read_smpl_arrays
from model.checkpoint import CheckpointMismatch, load_checkpoint


def test_default_model_loads_through_smplx_with_smpl_layout(body_model):
    p = body_model.zero_params(2)
    out = body_model(**p)
    assert out.vertices.shape == (2, 13718, 3) and out.joints.shape == (2, 24, 3)
    assert torch.allclose(out.vertices[0], body_model.v_template, atol=1e-5)
    assert body_model.num_betas == 10 and p["body_pose"].shape == (2, 69)


def test_rest_body_is_y_up_facing_z_and_left_right_symmetric(body_model):
    v = body_model.v_template.numpy()
    extent = v.max(0) - v.min(0)
    assert extent[1] == extent.max() and 1.4 < extent[1] < 2.0  # an adult standing along +Y
    joints = body_model(**body_model.zero_params(1)).joints[0].detach().numpy()
    left, right = joints[[1, 4, 7, 16, 18, 20]], joints[[2, 5, 8, 17, 19, 21]]
    assert np.all(left[:, 0] > 0.05) and np.allclose(left[:, 0], -right[:, 0], atol=0.01)
    assert joints[15, 1] > joints[12, 1] > joints[9, 1] > joints[0, 1] > joints[4, 1] > joints[7, 1]
    toes = joints[10]
    assert toes[2] > joints[7, 2]  # the feet point forward, +Z


def test_scale_and_translation_semantics(body_model):
    p = body_model.zero_params(1)
    base = body_model(**p).vertices
    p["scale"] = torch.tensor([[1.5]])
    p["transl"] = torch.tensor([[0.1, -0.2, 0.3]])
    moved = body_model(**p).vertices
    assert torch.allclose(moved, base * 1.5 + p["transl"][:, None], atol=1e-5)


def test_shape_space_changes_height_and_joints_follow(body_model):
    p = body_model.zero_params(2)
    p["betas"][1, 0] = 2.0
    out = body_model(**p)
    heights = out.vertices[..., 1].amax(1) - out.vertices[..., 1].amin(1)
    assert abs(float(heights[1] - heights[0])) > 0.02
    # joints stay inside the body's bounding box whatever the shape
    for b in range(2):
        lo, hi = out.vertices[b].amin(0), out.vertices[b].amax(0)
        assert bool(((out.joints[b] > lo) & (out.joints[b] < hi)).all())


def test_every_anny_bone_maps_to_a_joint_and_weights_are_convex():
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    w = arrays["weights"]
    assert w.shape == (13718, 24) and np.allclose(w.sum(1), 1, atol=1e-5) and (w >= 0).all()
    assert (w.max(0) > 0.4).all()  # every joint drives some vertices
    assert anny_bone_to_smpl_joint("finger3-2.R") == 23 and anny_bone_to_smpl_joint("upperleg02.L") == 1
    assert list(arrays["kintree_table"][0][1:]) == list(SMPL_PARENTS[1:])


def _write_fake_smpl_pkl(path, arrays, protocol=2):
    """An SMPL-format pickle as the original files are: chumpy arrays and a scipy-sparse J_regressor."""
    ch = types.ModuleType("chumpy.ch")

    class Ch:  # stands for chumpy.ch.Ch; pickled by reference to its module
        def __init__(self, x):
            self.x = x

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    ch.Ch = Ch
    sys.modules["chumpy"] = types.ModuleType("chumpy")
    sys.modules["chumpy.ch"] = ch
    try:
        data = {
            "v_template": Ch(arrays["v_template"].astype(np.float64)),
            "shapedirs": Ch(arrays["shapedirs"].astype(np.float64)),
            "posedirs": np.zeros((len(arrays["v_template"]), 3, 207)),
            "J_regressor": sp.csc_matrix(arrays["J_regressor"].astype(np.float64)),
            "weights": arrays["weights"].astype(np.float64),
            "kintree_table": arrays["kintree_table"],
            "f": arrays["f"].astype(np.uint32),
        }
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=protocol)
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def test_real_smpl_format_pickle_path(tmp_path):
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    rng = np.random.default_rng(0)
    arrays = dict(arrays, v_template=arrays["v_template"] * 0.9 + rng.normal(0, 1e-3, arrays["v_template"].shape))
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    _write_fake_smpl_pkl(path, arrays)
    model = load_body_model(path)
    assert model.name == "smpl" and model.source.endswith("SMPL_NEUTRAL.pkl")
    out = model(**model.zero_params(1))
    assert np.allclose(out.vertices[0].numpy(), arrays["v_template"], atol=1e-5)


def test_python2_style_pickle_loads(tmp_path):
    """Protocol 1 writes the Python 2 names (copy_reg._reconstructor, __builtin__.object) of the original files."""
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    _write_fake_smpl_pkl(path, arrays, protocol=1)
    assert b"copy_reg" in path.read_bytes()
    got = read_smpl_arrays(path)
    assert np.allclose(got["J_regressor"], arrays["J_regressor"]) and np.allclose(got["v_template"],
                                                                                 arrays["v_template"])


class _Runs:
    """Unpickling this calls ``call(*args)``: what a crafted model file does."""

    def __init__(self, call, *args):
        self.call, self.args = call, args

    def __reduce__(self):
        return self.call, self.args


@pytest.mark.parametrize("make", [
    lambda marker: _Runs(__import__("os").system, f"touch {marker}"),
    lambda marker: _Runs(eval, f"open({str(marker)!r}, 'w')"),
    lambda marker: _Runs(__import__("subprocess").Popen, ["touch", str(marker)]),
    lambda marker: _Runs(sp.load_npz, str(marker)),  # a scipy.sparse name that is not a matrix class
    lambda marker: _Runs(np.load, str(marker)),
], ids=["os.system", "eval", "Popen", "scipy.sparse.load_npz", "numpy.load"])
def test_pickle_that_runs_code_is_refused(tmp_path, make):
    marker = tmp_path / "pwned"
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    path.write_bytes(pickle.dumps({"v_template": arrays["v_template"], "evil": make(marker)}, protocol=2))
    with pytest.raises(UnsafePickle, match="refusing to load .* SMPL files hold only"):
        read_smpl_arrays(path)
    with pytest.raises(UnsafePickle):
        load_body_model(path)
    assert not marker.exists()


def test_checkpoint_refuses_another_body_model(tmp_path):
    from model.checkpoint import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.exists():
        pytest.fail("the shipped checkpoint is missing")
    arrays = read_smpl_arrays(DEFAULT_BODY_MODEL)
    path = tmp_path / "other.pkl"
    _write_fake_smpl_pkl(path, dict(arrays, v_template=arrays["v_template"] * 1.1))
    with pytest.raises(CheckpointMismatch, match="fingerprint"):
        load_checkpoint(body_model=load_body_model(path))


def test_shipped_body_model_is_rebuilt_from_anny():
    """The free model is deterministic: rebuilding it from Anny gives the shipped arrays (first build ~1 min).

    The one machine-dependent part is Anny's own triangulation: it splits each quad along its shorter
    diagonal, and a quad whose diagonals tie to the last bit is split either way depending on the CPU's float
    rounding (seen: 6 quads of 13,710 on one machine). Such a quad must still be the same quad."""
    from model.anny_smpl import build_anny_smpl

    rebuilt = build_anny_smpl()
    shipped = read_smpl_arrays(DEFAULT_BODY_MODEL)
    for key in ("v_template", "shapedirs", "J_regressor", "weights"):
        assert np.allclose(rebuilt[key], shipped[key], atol=1e-6), key
    a, b = rebuilt["f"], shipped["f"]
    assert a.shape == b.shape
    rows = np.flatnonzero((a != b).any(axis=1))
    assert len(rows) < 0.01 * len(a)
    # differing triangles come in consecutive pairs, each pair one quad split along the other diagonal
    first, second = rows[0::2], rows[1::2]
    assert len(first) == len(second) and (second == first + 1).all()
    for i in first:
        quad = set(a[i]) | set(a[i + 1])
        assert len(quad) == 4 and quad == set(b[i]) | set(b[i + 1]), i
