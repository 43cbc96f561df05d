"""End to end through the command line, with the shipped checkpoint and the real stages."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
NFICP = [sys.executable, "-m", "nficp.cli"]


def run(*args, timeout=600):
    # one torch thread, as the tests themselves use: CI has two cores and pytest holds one of them
    env = {**os.environ, "NFICP_THREADS": os.environ.get("NFICP_THREADS", "1")}
    return subprocess.run([*NFICP, *map(str, args)], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          env=env)


@pytest.fixture(scope="module")
def registered(tmp_path_factory):
    out = tmp_path_factory.mktemp("reg")
    proc = run("register", ROOT / "examples" / "scan.ply", "--out", out, "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    return out


def test_register_writes_the_contracted_files(registered):
    import trimesh

    result = json.loads((registered / "result.json").read_text())
    assert result["body_model"]["name"] == "anny-smpl" and result["checkpoint_id"].startswith("lvd16-")
    p = result["parameters"]
    assert len(p["betas"]) == 10 and len(p["body_pose"]) == 69 and len(p["global_orient"]) == 3
    assert len(p["transl"]) == 3 and np.isfinite(p["scale"])
    for stage in ("load", "normalize", "orient", "nficp", "fit", "refine", "correspond", "write", "total"):
        assert result["timings_s"][stage] >= 0
    q = result["metrics"]["quality"]  # the quality score users and the service read
    assert q["ok"] and q["scan_within_2cm"] > 0.9 and q["labelled_clutter"] < 0.02
    mesh = trimesh.load(registered / "registered.ply", process=False)
    assert mesh.vertices.shape == (13718, 3)
    corr = np.load(registered / "correspondences.npz")
    assert corr["scan_to_template"].dtype == np.int32 and corr["scan_to_template"].shape == (10000,)
    assert corr["template_to_scan"].dtype == np.int32 and corr["template_to_scan"].shape == (13718,)


def test_register_recovers_the_example_body(registered):
    import trimesh

    truth = np.load(ROOT / "examples" / "scan_truth.npz")
    verts = trimesh.load(registered / "registered.ply", process=False).vertices
    err = np.linalg.norm(verts - truth["vertices"], axis=1).mean()
    assert err < 0.04, f"mean vertex error {err * 100:.1f} cm"
    corr = np.load(registered / "correspondences.npz")["scan_to_template"]
    ok = corr >= 0
    assert ok.mean() > 0.98
    d = np.linalg.norm(truth["vertices"][corr[ok]] - truth["vertices"][truth["vertex_of_point"][ok]], axis=1)
    assert np.mean(d) < 0.05


def test_register_in_other_units_and_up_axis_gives_the_same_body(tmp_path, registered):
    """A scan in millimetres with +Z up is registered in its own frame and units."""
    import trimesh

    from model.scan_io import load_scan, save_ply

    pts = load_scan(ROOT / "examples" / "scan.ply").points
    rot = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # +Y -> +Z
    save_ply(tmp_path / "mm.ply", (pts @ rot.T) * 1000.0)
    out = tmp_path / "out"
    proc = run("register", tmp_path / "mm.ply", "--out", out, "--up", "+z", "--units", "mm", "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    verts_mm = trimesh.load(out / "registered.ply", process=False).vertices
    verts_m = trimesh.load(registered / "registered.ply", process=False).vertices
    back = (verts_mm / 1000.0) @ rot  # undo: to metres, +Z up -> +Y up
    assert np.linalg.norm(back - verts_m, axis=1).mean() < 0.01


@pytest.mark.parametrize("name,content,code", [
    ("scan.abc", b"1 2 3\n", "unsupported_type"),
    ("empty.ply", b"", "empty"),
    ("nan.xyz", b"nan 0 0\n" * 200, "non_finite"),
    ("few.xyz", b"0 0 0\n1 1 1\n", "too_few_points"),
    ("text.obj", b"hello, this is not a mesh\n" * 20, "unparsable"),
])
def test_bad_input_gives_a_clear_error_and_no_traceback(tmp_path, name, content, code):
    path = tmp_path / name
    path.write_bytes(content)
    proc = run("register", path, "--out", tmp_path / "o", "--device", "cpu", timeout=120)
    assert proc.returncode == 2
    assert code in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "o" / "result.json").exists()


def test_missing_file_is_a_clear_error(tmp_path):
    proc = run("register", tmp_path / "nope.ply", "--out", tmp_path / "o", timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_correspond_two_scans(tmp_path):
    from model.body_model import load_body_model
    from model.scan_io import save_ply
    from model.synthetic import ScanOptions, make_bodies, make_scan

    rng = np.random.default_rng(11)
    bodies = make_bodies(load_body_model(), 2, rng, split="eval")
    scans = [make_scan(b, ScanOptions(num_points=3000, noise=0.002), rng) for b in bodies]
    for name, s in zip("ab", scans):
        save_ply(tmp_path / f"{name}.ply", s.points)
    proc = run("correspond", tmp_path / "a.ply", tmp_path / "b.ply", "--out", tmp_path / "m", "--device", "cpu")
    assert proc.returncode == 0, proc.stderr
    m = np.load(tmp_path / "m" / "matches.npz")
    assert m["a_to_b"].shape == (3000,) and m["a_to_b"].dtype == np.int32 and m["b_to_a"].shape == (3000,)
    valid = m["a_to_b"] >= 0
    truth = bodies[1].vertices[scans[0].vertex_of_point[valid]]
    err = np.linalg.norm(scans[1].points[m["a_to_b"][valid]] - truth, axis=1).mean()
    assert err < 0.08, f"pairwise error {err * 100:.1f} cm"


def test_evaluate_prints_the_ablation_as_json():
    proc = run("evaluate", "--scans", "2", "--kinds", "clean", "--device", "cpu", "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    row = report["kinds"]["clean"]
    assert set(row["vertex_error_cm"]) == {"backbone", "nficp", "fit", "refine"}
    assert row["vertex_error_cm"]["refine"] < row["vertex_error_cm"]["backbone"]
    assert 0 <= row["corr_pct"]["5%"] <= 100 and row["pairwise_error_cm"] > 0
