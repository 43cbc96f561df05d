"""The registration folder users plug into their tools (model.outputs): params.npz through smplx rebuilds
registered.ply, the mesh as OBJ and GLB, the SMPL+D displacements apart from the base mesh, confidence.

One real registration (a synthetic scan in millimetres with +Z up, so the frame conversion is exercised) is
shared by the module; the real-SMPL path (model.body_transfer) re-expresses that same registration."""

import dataclasses
import json
from unittest import mock

import numpy as np
import pytest
import smplx
import torch
import trimesh
from scipy.spatial import cKDTree
from smplx.utils import Struct

from model import outputs
from model.body_model import DEFAULT_BODY_MODEL, load_body_model
from model.body_transfer import OutputModel, load_template_map
from model.scan_io import UP_AXES, save_ply
from model.synthetic import ScanOptions, make_bodies, make_scan
from smpl_format import write_smpl_format_model

# no "units": the scan is in millimetres and "auto" (the default) must read that off its size
FAST = {"refinement": "detail", "up": "+z", "screen_yaws": 2, "arm_restarts": False,
        "chamfer_iters": 60, "part_refine_iters": 0}


@pytest.fixture(scope="module")
def registered(engine, tmp_path_factory):
    """(out dir, the Registration, the options) of one register_file run with OBJ and GLB asked for."""
    rng = np.random.default_rng(11)
    body = make_bodies(engine.body_model, 1, rng, split="eval")[0]
    metric = make_scan(body, ScanOptions(num_points=5000, noise=0.002), rng).points.astype(np.float64)
    root = tmp_path_factory.mktemp("reg")
    save_ply(root / "scan.ply", (metric / 0.001) @ UP_AXES["+z"])  # metric = (input @ R.T) * unit_scale
    seen = {}

    def keep(*args, **kwargs):
        seen["reg"] = outputs_register_scan(*args, **kwargs)
        return seen["reg"]

    outputs_register_scan = outputs.register_scan
    with mock.patch.object(outputs, "register_scan", keep):
        outputs.register_file(engine, root / "scan.ply", root / "out", FAST, mesh_formats=("obj", "glb"))
    return root / "out", seen["reg"], outputs.RegistrationOptions.from_dict(FAST)


def _ply_vertices(path):
    return np.asarray(trimesh.load(path, process=False).vertices, np.float64)


def test_params_npz_through_smplx_rebuilds_registered_ply(registered):
    out, _, _ = registered
    p = np.load(out / "params.npz")
    assert {"betas", "body_pose", "global_orient", "transl", "scale", "joints", "rotation", "unit_scale",
            "displacements"} <= set(p.files)
    # what the README's snippet does, with smplx alone
    arrays = dict(np.load(DEFAULT_BODY_MODEL))  # the shipped model has no pose blend shapes: zeros for smplx
    arrays.setdefault("posedirs", np.zeros((len(arrays["v_template"]), 3, 207)))
    smpl = smplx.SMPL(model_path=None, data_struct=Struct(**arrays), num_betas=10)
    t = {k: torch.as_tensor(p[k]) for k in ("betas", "body_pose", "global_orient")}
    body = smpl(**t)
    base = body.vertices[0].detach().numpy() * p["scale"][0, 0] + p["transl"][0]
    to_input = lambda m: (m / p["unit_scale"]) @ p["rotation"]  # noqa: E731
    registered_ply = _ply_vertices(out / "registered.ply")
    assert np.abs(to_input(base + p["displacements"]) - registered_ply).max() < 1.0  # mm: the input's units
    assert np.abs(to_input(base) - _ply_vertices(out / "registered_base.ply")).max() < 1.0
    assert np.abs(p["displacements"]).max() > 1e-4  # SMPL+D ran: the detail is kept apart from the body
    joints = body.joints[0, :24].detach().numpy() * p["scale"][0, 0] + p["transl"][0]
    assert np.abs(joints - p["joints"]).max() < 1e-4
    doc = json.loads((out / "result.json").read_text())
    assert doc["options"]["units"] == doc["frame"]["units"] == "mm" and float(p["unit_scale"]) == 0.001
    assert np.allclose(doc["joints"], p["joints"], atol=1e-5) and np.allclose(doc["parameters"]["betas"],
                                                                              p["betas"].ravel())


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_obj_and_glb_reload_to_the_same_vertices(registered, fmt):
    out, _, _ = registered
    ply = trimesh.load(out / "registered.ply", process=False)
    other = trimesh.load(out / f"registered.{fmt}", process=False, force="mesh")
    assert other.vertices.shape == ply.vertices.shape
    assert np.abs(np.asarray(other.vertices) - ply.vertices).max() < 1e-3  # mm
    assert np.array_equal(np.asarray(other.faces), np.asarray(ply.faces))


def test_correspondences_carry_confidence(registered, engine):
    out, reg, _ = registered
    c = np.load(out / "correspondences.npz")
    assert c["scan_confidence"].shape == c["scan_to_template"].shape
    assert c["template_confidence"].shape == (engine.body_model.num_vertices,)
    for k in ("scan_confidence", "template_confidence"):
        assert c[k].dtype == np.float32 and 0 <= c[k].min() and c[k].max() <= 1
    assert (c["scan_confidence"][c["scan_to_template"] < 0] == 0).all()
    assert np.median(c["scan_confidence"]) > 0.5


def test_real_smpl_path_gives_that_models_parameters_on_the_registered_surface(registered, engine, tmp_path,
                                                                             tmp_path_factory):
    """A synthetic SMPL-format .pkl of another topology: the result is in its parameters and mesh, within
    1 cm of the registered surface, and its params rebuild its registered.ply."""
    out, reg, opts = registered
    write_smpl_format_model(tmp_path / "SMPL_TEST.pkl")
    target = load_body_model(tmp_path / "SMPL_TEST.pkl")
    tmap = load_template_map(engine.body_model, target, engine.prior,
                             directory=tmp_path_factory.getbasetemp() / "nficp-cache")
    smpl_engine = dataclasses.replace(engine, output=OutputModel(target, tmap))
    body = outputs.body_result(smpl_engine, reg, opts)
    assert body.model is target and body.vertices.shape == (target.num_vertices, 3)
    registered_mesh = trimesh.Trimesh(reg.normalization.to_metres_frame(reg.vertices), engine.body_model.faces,
                                      process=False)
    dense = np.concatenate([registered_mesh.sample(300000, seed=0), registered_mesh.vertices])
    dist = cKDTree(dense).query(body.vertices)[0]
    assert dist.mean() < 0.005 and np.percentile(dist, 99) < 0.01, (dist.mean(), np.percentile(dist, 99))
    # the parameters alone (no +D) against the registered body's parameters alone
    base = trimesh.Trimesh(outputs._posed(engine.body_model, reg.params)[0], engine.body_model.faces,
                           process=False)
    base_dist = cKDTree(np.concatenate([base.sample(300000, seed=0), base.vertices])).query(body.base_vertices)[0]
    assert base_dist.mean() < 0.005 and np.percentile(base_dist, 99) < 0.01, (base_dist.mean(),
                                                                             np.percentile(base_dist, 99))
    smpl_out = tmp_path / "smpl_out"
    smpl_out.mkdir()
    outputs.write_registration(smpl_out, reg, body)
    p = np.load(smpl_out / "params.npz")
    assert p["body_model"].item().startswith("smpl:") and p["joints"].shape == (24, 3)
    with torch.no_grad():
        rebuilt = target(**{k: torch.as_tensor(p[k]) for k in ("betas", "body_pose", "global_orient", "transl",
                                                              "scale")}).vertices[0].numpy()
    ply = _ply_vertices(smpl_out / "registered.ply")
    assert np.abs((rebuilt + p["displacements"]) / p["unit_scale"] @ p["rotation"] - ply).max() < 1.0
    c = np.load(smpl_out / "correspondences.npz")
    assert c["template_to_scan"].shape == (target.num_vertices,)
    assert c["scan_to_template"].max() < target.num_vertices
