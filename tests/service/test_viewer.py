"""The result viewer (issue 9, item 1): the page's numbers, the page in real headless Chromium (drawn, in
the mesh's colours, no JavaScript error), ``nficp view`` and ``GET /v1/jobs/{id}/view`` with the job
routes' auth and tenant rules."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from jobstore import RUNNING, SUCCEEDED, ArtifactStore
from svc_helpers import ROOT, error_of, ply_bytes
from viewer.page import ViewInputs, build_html, page_data, surface_distance_mm

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)),
                None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (Debian: apt-get install "
                                    "chromium; .ci/run installs it)")
BACKGROUND = np.array([32, 36, 43])  # the canvas clear colour of viewer.js
PANEL_PX = 320  # the panel's width (viewer.css); the canvas is what lies left of it
STOPS = np.array([[44, 123, 182], [171, 217, 233], [255, 255, 191], [253, 174, 97], [215, 25, 28]], float)


# --- a small synthetic result: an ellipsoid "body" and a scan of it, part of it 2-3 cm off -------------
def synthetic_result(d: Path, *, confidence: bool = False, units_mm: bool = False) -> Path:
    mesh = trimesh.creation.icosphere(subdivisions=4)
    verts = mesh.vertices * np.array([0.25, 0.85, 0.15]) + np.array([0.0, 0.85, 0.0])
    rng = np.random.default_rng(0)
    pts, face_idx = trimesh.sample.sample_surface(trimesh.Trimesh(verts, mesh.faces), 6000, seed=1)
    normals = trimesh.Trimesh(verts, mesh.faces).face_normals[face_idx]
    off = np.where(pts[:, 1] > 1.3, 0.025, 0.0) + rng.normal(0, 0.001, len(pts))  # the head 2.5 cm off
    scan = pts + normals * off[:, None]
    scale = 1000.0 if units_mm else 1.0
    d.mkdir(parents=True, exist_ok=True)
    (d / "scan.ply").write_bytes(ply_bytes(scan * scale))
    trimesh.Trimesh(verts * scale, mesh.faces, process=False).export(d / "registered.ply")
    corr = {"scan_to_template": np.zeros(len(scan), np.int32), "template_to_scan": np.zeros(len(verts), np.int32)}
    if confidence:
        corr["template_confidence"] = np.clip(verts[:, 1] / 1.7, 0, 1).astype(np.float32)
    np.savez(d / "correspondences.npz", **corr)
    frame = {"up": "+y", "units": "mm" if units_mm else "m", "rotation": np.eye(3).tolist(),
             "unit_scale": 0.001 if units_mm else 1.0}
    (d / "result.json").write_text(json.dumps({
        "input": {"file": "scan.ply"}, "checkpoint_id": "lvd16-test", "body_model": {"name": "anny-smpl"},
        "options": {"refinement": "chamfer"}, "frame": frame,
        "metrics": {"quality": {"scan_within_2cm": 0.81, "labelled_clutter": 0.0, "mean_distance_m": 0.009,
                                "ok": True}},
        "timings_s": {"load": 0.01, "orient": 3.2, "fit": 1.5, "refine": 6.1, "total": 11.0}}))
    return d


def test_distance_is_point_to_plane_on_the_scan_and_straight_where_there_is_none():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 41), np.linspace(0, 1, 41)), -1).reshape(-1, 2)
    # a 1 m x 1 m grid mesh (z = 0) and a sparse scan 4 mm above its left half only
    ij = np.arange(41)
    faces = np.array([[i * 41 + j, i * 41 + j + 1, (i + 1) * 41 + j] for i in ij[:-1] for j in ij[:-1]] +
                     [[i * 41 + j + 1, (i + 1) * 41 + j + 1, (i + 1) * 41 + j] for i in ij[:-1] for j in ij[:-1]])
    verts = np.c_[g, np.zeros(len(g))]
    rng = np.random.default_rng(0)
    sx, sy = np.meshgrid(np.arange(0, 0.5, 0.011), np.arange(0, 1.001, 0.011))  # sparser than the mesh
    scan = np.c_[sx.ravel(), sy.ravel(), np.full(sx.size, 0.004)] + rng.normal(0, 0.002, (sx.size, 3)) * [1, 1, 0]
    d = surface_distance_mm(verts, faces, scan)
    left, right = verts[:, 0] < 0.45, verts[:, 0] > 0.7
    assert np.allclose(d[left], 4.0, atol=0.05)          # gaps between samples do not count
    assert d[right].min() > 150                          # no scan there: the straight distance


def test_page_data_reads_the_result_in_millimetres_whatever_the_units(tmp_path):
    from viewer.page import render_result

    for units_mm in (False, True):
        d = synthetic_result(tmp_path / f"mm{units_mm}", units_mm=units_mm)
        page = render_result(d / "result.json", d / "registered.ply", d / "scan.ply", d / "correspondences.npz")
        data = json.loads(re.search(r'id="nficp-data">(.*?)</script>', page, re.S).group(1))
        col = data["colour"]
        assert col["by"] == "distance" and col["unit"] == "mm"
        assert 0 <= col["stats"]["median_mm"] < 3 and 20 < col["stats"]["max_mm"] < 45, col  # the head, 25 mm off
        assert data["quality"]["scan_within_2cm"] == 0.81 and data["timings"]["refine"] == 6.1
        assert data["mesh"]["triangles"] == 5120 and data["scan"]["points"] == 6000
    d = synthetic_result(tmp_path / "conf", confidence=True)
    page = render_result(d / "result.json", d / "registered.ply", d / "scan.ply", d / "correspondences.npz")
    assert '"by":"confidence"' in page
    assert "https://" not in page and "http://" not in page and "<link" not in page  # nothing fetched


# --- headless Chromium ------------------------------------------------------------------------------
def chromium(url: str, tmp: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--ignore-gpu-blocklist", "--disable-extensions", "--no-first-run", f"--user-data-dir={tmp / 'profile'}",
           "--window-size=1100,760", "--hide-scrollbars", "--virtual-time-budget=8000",
           "--enable-logging=stderr", "--v=0", *args, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp)


def load_page(page: Path, tmp: Path, fragment: str = "") -> tuple[np.ndarray, str]:
    """Screenshot (RGB array) and the DOM after the scripts ran; fails on any console error."""
    from PIL import Image

    url = page.resolve().as_uri() + fragment
    dom = chromium(url, tmp, "--dump-dom")
    assert dom.returncode == 0, dom.stderr[-3000:]
    errors = [ln for ln in dom.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert not errors, errors
    shot = tmp / "shot.png"
    shot.unlink(missing_ok=True)
    r = chromium(url, tmp, f"--screenshot={shot}")
    assert r.returncode == 0 and shot.is_file(), r.stderr[-3000:]
    return np.asarray(Image.open(shot).convert("RGB")).astype(float), dom.stdout


def palette(n: int = 64) -> np.ndarray:
    """Every colour the mesh can take: the colour map at n points times the shading (0.35..1)."""
    t = np.linspace(0, 1, n) * (len(STOPS) - 1)
    i = np.minimum(t.astype(int), len(STOPS) - 2)
    cmap = STOPS[i] + (t - i)[:, None] * (STOPS[i + 1] - STOPS[i])
    return (cmap[:, None, :] * np.linspace(0.35, 1.0, 27)[None, :, None]).reshape(-1, 3)


def mesh_pixels(img: np.ndarray) -> tuple[np.ndarray, float]:
    """The canvas's non-background pixels, and the share of them that lie on the mesh's colours."""
    from scipy.spatial import cKDTree

    canvas = img[:, : img.shape[1] - PANEL_PX].reshape(-1, 3)
    drawn = canvas[np.abs(canvas - BACKGROUND).max(axis=1) > 12]
    if not len(drawn):
        return drawn, 0.0
    near = cKDTree(palette()).query(drawn, k=1)[0]
    return drawn, float((near < 14).mean())


@needs_chromium
def test_the_page_draws_the_mesh_in_its_colours_with_no_js_error(tmp_path):
    d = synthetic_result(tmp_path / "res")
    page = d / "view.html"
    page.write_text(render(d))
    img, dom = load_page(page, tmp_path, "#scan=0")
    assert 'data-status="drawn"' in dom and 'data-triangles="5120"' in dom, dom[:500]
    assert re.search(r'<p id="status" hidden="">\s*</p>', dom), "the page reported an error"
    drawn, on_palette = mesh_pixels(img)
    canvas_px = img.shape[0] * (img.shape[1] - PANEL_PX)
    assert len(drawn) > 0.03 * canvas_px, f"only {len(drawn)} of {canvas_px} canvas pixels drawn"
    assert on_palette > 0.9, f"{on_palette:.0%} of the drawn pixels are in the mesh's colours"
    # the colouring varies: the head (25 mm off) is red-ish, the rest blue-ish
    reds = (drawn[:, 0] > drawn[:, 2] + 40).mean()
    blues = (drawn[:, 2] > drawn[:, 0] + 40).mean()
    assert reds > 0.03 and blues > 0.3, (reds, blues)
    # with the scan shown (default), its grey points are drawn over the mesh
    img2, _ = load_page(page, tmp_path)
    canvas2 = img2[:, : img2.shape[1] - PANEL_PX].reshape(-1, 3)
    grey = (np.abs(canvas2 - np.array([184, 189, 196])).max(axis=1) < 10).sum()
    assert grey > 500, grey


@needs_chromium
def test_a_broken_page_is_caught(tmp_path):
    """The checks above can fail: a script error shows in the DOM status and the console."""
    d = synthetic_result(tmp_path / "res")
    page = d / "view.html"
    page.write_text(render(d).replace("  draw();\n})();", "  draw(); undefinedCall();\n})();"))
    dom = chromium(page.resolve().as_uri(), tmp_path, "--dump-dom")
    assert 'data-status="error"' in dom.stdout and "undefinedCall" in dom.stdout
    assert "Uncaught" in dom.stderr


def render(d: Path) -> str:
    from viewer.page import render_result

    return render_result(d / "result.json", d / "registered.ply", d / "scan.ply", d / "correspondences.npz")


def test_nficp_view_writes_one_self_contained_file(tmp_path):
    d = synthetic_result(tmp_path / "res")
    env = {**os.environ, "NFICP_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "nficp.cli", "view", str(d), "--out", str(tmp_path / "v.html")],
                       capture_output=True, text=True, cwd=d, env=env, timeout=120)  # scan.ply found in DIR
    assert r.returncode == 0, r.stderr
    html = (tmp_path / "v.html").read_text()
    assert html.startswith("<!doctype html>") and "<script src" not in html and "viewer.js" not in html
    (d / "scan.ply").rename(d / "moved.ply")
    r = subprocess.run([sys.executable, "-m", "nficp.cli", "view", str(d)], capture_output=True, text=True,
                       cwd=tmp_path, env=env, timeout=120)
    assert r.returncode == 2 and "--scan" in r.stderr


def test_the_view_route_follows_the_job_rules(env, make_client, tmp_path, monkeypatch):
    client = make_client(api_keys="key-a,key-b")
    a, b = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
    d = synthetic_result(tmp_path / "res", confidence=True)
    r = client.post("/v1/jobs", files={"scan": ("person.ply", (d / "scan.ply").read_bytes())}, headers=a)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["links"]["view"] == f"/v1/jobs/{job['id']}/view"
    assert error_of(client.get(job["links"]["view"], headers=a))["code"] == "not_ready"   # 409
    assert client.get(job["links"]["view"], headers=b).status_code == 404                 # another key's job
    assert client.get(job["links"]["view"]).status_code == 401
    # the job succeeds with the synthetic result's files, as a worker would publish them
    store = client.app.state.svc.store
    jd = ArtifactStore(env.data_dir).job_dir(job["id"])
    for name in ("result.json", "registered.ply", "correspondences.npz"):
        shutil.copy(d / name, jd / name)
    assert store.transition(job["id"], RUNNING) == 1 and store.transition(job["id"], SUCCEEDED) == 1
    r = client.get(job["links"]["view"], headers=a)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in r.headers["content-security-policy"]
    assert '"by":"confidence"' in r.text and "person.ply" in r.text
    assert client.get(job["links"]["view"], headers=b).status_code == 404
    # built once: kept in the job's folder, and the next request reads it back without building it
    import service.result_page as result_page
    from viewer.page import page_version

    kept = jd / f"view-{page_version()}.html"
    assert kept.read_text(encoding="utf-8") == r.text
    assert sorted(p.name for p in jd.iterdir() if p.name.startswith((".view", "view"))) == [kept.name]
    builds = []
    monkeypatch.setattr(result_page, "render_result", lambda *a, **kw: builds.append(a) or "rebuilt")
    again = client.get(job["links"]["view"], headers=a)
    assert again.status_code == 200 and again.text == r.text and builds == []
    assert again.headers["content-security-policy"] == r.headers["content-security-policy"]
    assert client.get(job["links"]["view"], headers=b).status_code == 404   # the rules still come first
    kept.unlink()                                                           # gone: built again
    assert client.get(job["links"]["view"], headers=a).text == "rebuilt" and len(builds) == 1
    kept.write_text(r.text, encoding="utf-8")
    if CHROMIUM:
        page = tmp_path / "job.html"
        page.write_text(again.text)
        img, dom = load_page(page, tmp_path, "#scan=0")
        assert 'data-status="drawn"' in dom
        drawn, on_palette = mesh_pixels(img)
        assert len(drawn) > 10000 and on_palette > 0.9, (len(drawn), on_palette)
    client.delete(f"/v1/jobs/{job['id']}", headers=a)
    assert error_of(client.get(job["links"]["view"], headers=a))["code"] == "gone"
    assert not kept.exists()
