"""GET /v1/jobs/{id}/mesh?format=ply|obj|glb on a real app and Redis, in a process of its own that must never
import torch (the API converts registered.ply with numpy and trimesh)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import trimesh

from svc_helpers import ROOT, blob_points, ply_bytes

SCRIPT = r"""
import json, sys, time
from pathlib import Path
import numpy as np
from fastapi.testclient import TestClient
from jobstore.settings import Settings
from model.scan_io import ply_bytes
from service.main import create_app

out = Path(sys.argv[1])
client = TestClient(create_app(Settings()))
job = client.post("/v1/jobs", files={"scan": ("scan.ply", out.joinpath("scan.ply").read_bytes())}).json()["id"]
model = np.load(out / "mesh.npz")
state = client.app.state.svc
state.artifacts.artifact_path(job, "mesh").write_bytes(ply_bytes(model["v"], model["f"]))
assert state.store.transition(job, "succeeded", allowed_from=("queued",), finished_at=time.time()) == 1
got = {}
for fmt in ("ply", "obj", "glb", "stl"):
    r = client.get(f"/v1/jobs/{job}/mesh", params={"format": fmt})
    got[fmt] = [r.status_code, r.headers.get("content-type"), r.headers.get("content-disposition")]
    if r.status_code == 200:
        out.joinpath(f"got.{fmt}").write_bytes(r.content)
got["default"] = client.get(f"/v1/jobs/{job}/mesh").content == out.joinpath("got.ply").read_bytes()
got["torch"] = "torch" in sys.modules
print(json.dumps(got))
"""


def test_mesh_in_three_formats_without_torch(env, tmp_path):
    rng = np.random.default_rng(0)
    vertices = rng.normal(0, 300.0, (500, 3))  # millimetres, as a job's input frame may be
    ring = rng.permutation(500)  # every vertex in some face (a registered mesh has no loose vertex)
    faces = np.concatenate([np.stack([ring, np.roll(ring, 1), np.roll(ring, 2)], 1),
                            np.stack([rng.choice(500, 3, replace=False) for _ in range(400)])])
    np.savez(tmp_path / "mesh.npz", v=vertices, f=faces)
    (tmp_path / "scan.ply").write_bytes(ply_bytes(blob_points(3000)))
    run = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path)], cwd=ROOT, env=env.env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["torch"] is False
    assert got["default"] is True
    assert got["ply"][0] == got["obj"][0] == got["glb"][0] == 200
    assert got["glb"][1] == "model/gltf-binary" and 'registered.glb' in got["glb"][2]
    assert got["stl"][0] == 422
    for fmt in ("ply", "obj", "glb"):
        mesh = trimesh.load(tmp_path / f"got.{fmt}", process=False, force="mesh")
        assert np.abs(np.asarray(mesh.vertices) - vertices).max() < 1e-3, fmt  # float32 at 1 m in mm
        assert np.array_equal(np.asarray(mesh.faces), faces), fmt
