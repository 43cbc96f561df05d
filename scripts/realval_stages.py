"""Real-shape accuracy stage by stage: the reference scorer's scans, registered in-process.

    NFICP_THREADS=1 .venv/bin/python scripts/realval_stages.py [--realval ../shared/realval] [--variant clean]
        [--shapes 8,11] [--options '{"screen_yaws": 4}'] [--checkpoint PATH] [--json OUT]
        [--keep runs/rv/clean]   # each shape's scan and registration, for scripts/plot_registrations.py
    NFICP_THREADS=1 .venv/bin/python scripts/realval_stages.py --variant clean --from-kept runs/rv/a,runs/rv/b

Two halves of the shapes can run side by side (``--shapes`` with ``--keep`` into one or two folders each),
then ``--from-kept`` scores the union of the kept registrations exactly as one run would, without
registering anything again (the scans are drawn again from the same seed for the ground truth).

The scans are made exactly as ``score.py`` makes them (same seed, same order, its own ``make_scan``), and
registered by ``register_scan`` with the given options. Every ordered pair is scored as ``score.py`` does
(mean and median error in cm, Corr@2/5/10% of 1.8 m; a point labelled clutter counts 1 m) after each stage:

- ``template``: the 690 points the field gives (each scan point takes the nearest one);
- ``fit``: the body fitted to those points (before refinement);
- ``refine``: the final registration (what ``nficp register`` writes).

``--variant clothed`` (not one of ``score.py``'s) dresses each clean scan: the points the ground truth
places on the torso and upper arms, the hips and legs, and the feet move out along their normals by a
garment's thickness (a shirt 1-3 cm, trousers 1-2.5, shoes 1-2, drawn per shape) plus wrinkles (plane waves
of 8-20 cm, 4 mm sd), hands, forearms and head bare. Which body part a reference vertex lies on comes from
registrations kept by an earlier clean run (``--parts-from``: the part of the body-model vertex nearest each
ground-truth point, by majority over the shapes). The yaw and point order are the clean variant's.
``--variant loose`` is the same with a jacket and baggy trousers: shirt and trousers twice as thick (2-6 and
2-5 cm). ``--variant skirt`` is the clothed shirt and shoes with a skirt instead of trousers (``skirt``): the
hips and thighs from 5 cm above the hips' centre down to 35-50% of the way to the floor lie on the convex hull
round them at each height, flared 10 degrees, so the legs are hidden inside it and the gap between them is cloth.

    NFICP_THREADS=1 .venv/bin/python scripts/realval_stages.py --variant clothed --parts-from runs/rv/clean

``--capture`` (with a mesh variant: clean, noisy, clothed, loose) keeps the vertices of the variant's scan a
capture rig would return (``capture``): those 16 cameras round the person see (armpits, the crotch and under
the chin go missing where the body hides them), not the soles, thinned unevenly to 35-100% over ~40 cm, with
3 mm of noise; the faces between the kept vertices stay. The yaw is the variant's.

For validation only: the shapes stay outside the repository, and nothing here trains on them.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from model.body_model import body_model_path, load_body_model
from model.correspond import scan_body_correspondences
from model.pipeline import load_engine, register_scan
from model.scan_io import Scan

STAGES = ("template", "fit", "refine")

# Body-model joints (SMPL layout) whose skinned vertices each garment covers.
SHIRT = (3, 6, 9, 13, 14, 16, 17)  # spine, chest, collars, upper arms: short sleeves
TROUSERS = (0, 1, 2, 4, 5)  # pelvis, thighs, shins
SHOES = (7, 8, 10, 11)
GARMENT_THICKNESS_M = {
    "clothed": {SHIRT: (0.01, 0.03), TROUSERS: (0.01, 0.025), SHOES: (0.01, 0.02)},
    "loose": {SHIRT: (0.02, 0.06), TROUSERS: (0.02, 0.05), SHOES: (0.01, 0.02)},
    "skirt": {SHIRT: (0.01, 0.03), SHOES: (0.01, 0.02)},  # and the skirt (``skirt``) over the hips and thighs
}
SKIRTED = (0, 1, 2)  # pelvis and thighs


def load_scorer(realval: Path):
    spec = importlib.util.spec_from_file_location("realval_score", realval / "score.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def stage_correspondences(reg, scan_points: np.ndarray, template_indices: np.ndarray) -> dict:
    """(scan_to_template, template_to_scan) after each stage, as body-model vertex ids / scan point ids."""
    out = {}
    tp = reg.template_points
    s2t = template_indices[cKDTree(tp).query(scan_points)[1]]
    t2s = np.full(int(template_indices.max()) + 1, -1)
    t2s[template_indices] = cKDTree(scan_points).query(tp)[1]
    out["template"] = (s2t, t2s)
    c = scan_body_correspondences(scan_points, reg.fitted_vertices)
    out["fit"] = (c.scan_to_template, c.template_to_scan)
    c = reg.correspondences
    out["refine"] = (c.scan_to_template, c.template_to_scan)
    return out


def reference_parts(scorer, realval: Path, names: list[str], seed: int, kept: list[str],
                    lbs_weights: np.ndarray) -> np.ndarray:
    """(R,) the body part (argmax skinning joint) of each ground-truth reference vertex, voted over the
    shapes whose clean registrations ``kept`` holds: each reference point's scan point takes the part of
    the registered body's nearest vertex."""
    part_of_vertex = lbs_weights.argmax(1)
    files = {p.stem: p for folder in kept for p in Path(folder).glob("*.npz")}
    rng = np.random.default_rng(seed)
    votes = None
    for k in names:
        z = np.load(realval / f"{k}.npz")
        v, f, gt = z["vertices"].astype(np.float64), z["faces"].astype(np.int64), z["smpl_matches"].astype(np.int64)
        pts, _, idx = scorer.make_scan(v, f, "clean", rng)
        if k not in files:
            continue
        reg = np.load(files[k])
        scan_of_orig = np.full(len(v), -1)
        scan_of_orig[idx] = np.arange(len(idx))
        near = cKDTree(reg["vertices"]).query(pts[scan_of_orig[gt]])[1]
        if votes is None:
            votes = np.zeros((len(gt), lbs_weights.shape[1]), np.int64)
        votes[np.arange(len(gt)), part_of_vertex[near]] += 1
    if votes is None:
        raise SystemExit("--parts-from holds no kept clean registration")
    return votes.argmax(1)


def dress(points: np.ndarray, faces: np.ndarray, parts: np.ndarray, rng: np.random.Generator,
          garments: str = "clothed") -> np.ndarray:
    """(N, 3) a mesh scan's points moved out along their vertex normals as garments would put them.

    points (N, 3), faces (F, 3), parts (N,): each point's body part (skinning joint), -1 where unknown."""
    import trimesh

    normals = trimesh.Trimesh(points, faces, process=False).vertex_normals
    thickness = np.zeros(len(points))
    for joints, (lo, hi) in GARMENT_THICKNESS_M[garments].items():
        thickness[np.isin(parts, joints)] = rng.uniform(lo, hi)
    waves = 12
    k = rng.standard_normal((waves, 3))
    k *= (2 * np.pi / rng.uniform(0.08, 0.20, waves) / np.linalg.norm(k, axis=1))[:, None]
    wrinkles = np.sin(points @ k.T + rng.uniform(0, 2 * np.pi, waves)).sum(1) * (0.004 / np.sqrt(waves / 2))
    offset = np.where(thickness > 0, np.maximum(thickness + wrinkles, 0.0), 0.0)
    return points + normals * offset[:, None]


# What a capture rig sees: cameras round the person at two heights (yaw every 45 degrees, looking level and
# from 35 degrees above); the soles stand on the floor and are never seen.
CAPTURE_CAMERAS = np.array([[np.sin(y) * np.cos(e), np.sin(e), np.cos(y) * np.cos(e)]
                            for e in (0.0, np.radians(35.0)) for y in np.radians(np.arange(0, 360, 45))])


def capture(points: np.ndarray, faces: np.ndarray, rng: np.random.Generator, cell: float = 0.02,
            depth: float = 0.015, noise: float = 0.003, wavelength: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    """(kept (N,) bool, noisy points (N, 3)): a mesh scan's vertices as a capture rig would return them. A vertex
    is kept where some camera of ``CAPTURE_CAMERAS`` sees it (within ``depth`` of the front-most of 30,000
    points sampled on the surface in its ``cell`` of that camera's image; orthographic), and not on a sole
    (facing down within 3 cm of the lowest point); then thinned unevenly (kept with a probability of 0.35-1 that
    varies over ``wavelength``, as coverage and range do) and given ``noise`` (m, Gaussian).

    points (N, 3) metres, +Y up; faces (F, 3). Armpits, the crotch, between the legs and under the chin go
    missing where the body hides them, as on real captures."""
    import trimesh

    from model.views import visible_mask

    mesh = trimesh.Trimesh(points, faces, process=False)
    dense = np.asarray(trimesh.sample.sample_surface(mesh, 30000, seed=int(rng.integers(2**31)))[0], np.float64)
    seen = np.zeros(len(points), bool)
    for cam in CAPTURE_CAMERAS:
        seen |= visible_mask(points, cam, cell, depth, occluders=dense)
    normals = mesh.vertex_normals
    sole = (normals[:, 1] < -0.5) & (points[:, 1] < points[:, 1].min() + 0.03)
    k = rng.standard_normal((3, 3))
    k *= (2 * np.pi / wavelength / np.linalg.norm(k, axis=1))[:, None]
    density = 0.35 + 0.65 * (0.5 + 0.5 * np.sin(points @ k.T + rng.uniform(0, 2 * np.pi, 3)).mean(1))
    kept = seen & ~sole & (rng.uniform(size=len(points)) < density)
    return kept, points + rng.normal(0.0, noise, points.shape)


def skirt(points: np.ndarray, parts: np.ndarray, rng: np.random.Generator, slice_m: float = 0.02,
          window: float = 0.03) -> np.ndarray:
    """(N, 3) the points of the hips and thighs (``SKIRTED`` parts) between the waist and the hem moved onto a
    skirt: at each height (``slice_m`` slices, the points within ``window`` of it), the convex hull round them
    on the floor plane, pushed out 1 cm and flared 10 degrees below the waist. The legs vanish inside it, the
    gap between them is cloth. The waist is 5 cm above the hips' centre, the hem 35-50% of the way from it to
    the floor (drawn per shape). points (N, 3) metres, +Y up; parts (N,) as ``dress`` takes them."""
    from scipy.spatial import ConvexHull, QhullError

    out = np.array(points, np.float64)
    hips = np.isin(parts, SKIRTED)
    if hips.sum() < 50:
        return out
    waist = float(points[parts == 0, 1].mean()) + 0.05 if (parts == 0).any() else float(points[hips, 1].max())
    hem = waist - rng.uniform(0.35, 0.5) * (waist - float(points[:, 1].min()))
    under = hips & (points[:, 1] < waist) & (points[:, 1] > hem)
    for y in np.arange(hem, waist, slice_m):
        ring = points[hips & (np.abs(points[:, 1] - y) < window)][:, [0, 2]]
        moved = np.flatnonzero(under & (np.abs(points[:, 1] - y) <= slice_m / 2))
        if len(ring) < 10 or not len(moved):
            continue
        try:
            hull = ConvexHull(ring)
        except QhullError:
            continue
        centre = ring[hull.vertices].mean(0)
        normal, offset = hull.equations[:, :2], hull.equations[:, 2]
        reach = -(offset + normal @ centre)  # each edge's distance from the centre (> 0 inside)
        away = points[moved][:, [0, 2]] - centre
        direction = away / np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        dots = direction @ normal.T
        radius = np.where(dots > 1e-9, reach / np.maximum(dots, 1e-9), np.inf).min(1)
        radius += 0.01 + np.tan(np.radians(10.0)) * (waist - y)
        out[moved, 0], out[moved, 2] = (centre + direction * radius[:, None]).T
    return out


def pair_errors(a: dict, b: dict, stage: str) -> np.ndarray:
    """Errors (m) of the reference points of A mapped into B, as score.py computes them."""
    s2t, _ = a["corr"][stage]
    _, t2s = b["corr"][stage]
    ja = a["scan_of_orig"][a["gt"]]
    ok = ja >= 0
    t = np.where(ok, s2t[np.maximum(ja, 0)], -1)
    ok &= t >= 0
    jb = np.where(ok, t2s[np.maximum(t, 0)], -1)
    ok &= jb >= 0
    ob = np.where(ok, b["orig_of_scan"][np.maximum(jb, 0)], -1)
    ok &= ob >= 0
    e = np.where(ok, np.linalg.norm(b["v"][np.maximum(ob, 0)] - b["v"][b["gt"]], axis=1), 1.0)
    return e[ja >= 0]


def summarise(e: np.ndarray) -> dict:
    d = 1.8
    return {"mean_cm": round(float(e.mean() * 100), 2), "median_cm": round(float(np.median(e) * 100), 2),
            "corr_2pct": round(float((e <= 0.02 * d).mean() * 100), 1),
            "corr_5pct": round(float((e <= 0.05 * d).mean() * 100), 1),
            "corr_10pct": round(float((e <= 0.10 * d).mean() * 100), 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realval", default="../shared/realval")
    ap.add_argument("--variant", default="clean")
    ap.add_argument("--shapes", default="")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--options", default="{}", help="registration options, JSON")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--keep", default=None, help="write each shape's scan and registration to DIR/NAME.npz")
    ap.add_argument("--from-kept", default=None, help="score the registrations kept in these folders (comma list)")
    ap.add_argument("--parts-from", default=None,
                    help="--variant clothed or loose: kept clean registrations (comma list) that place the garments")
    ap.add_argument("--capture", action="store_true",
                    help="a mesh variant's scan as a capture rig would return it (holes, uneven density, noise)")
    a = ap.parse_args()
    realval = Path(a.realval)
    if a.capture and a.variant not in ("clean", "noisy", *GARMENT_THICKNESS_M):
        raise SystemExit("--capture needs a mesh variant: clean, noisy, clothed or loose")
    scorer = load_scorer(realval)
    names = sorted((p.stem for p in realval.glob("*.npz")), key=int)
    if a.shapes:  # the scans must come from the same random stream as score.py: draw all, keep some
        keep = set(a.shapes.split(","))
    else:
        keep = set(names)
    kept = {}
    for folder in (a.from_kept.split(",") if a.from_kept else []):
        kept.update({p.stem: p for p in Path(folder).glob("*.npz") if p.stem in keep})
    engine = None if a.from_kept else load_engine(a.checkpoint)
    options = json.loads(a.options)
    clothed = a.variant in GARMENT_THICKNESS_M
    if clothed:
        if not a.parts_from:
            raise SystemExit(f"--variant {a.variant} needs --parts-from (kept clean registrations)")
        body = engine.body_model if engine is not None else load_body_model(body_model_path(None))
        lbs = body.smpl.lbs_weights.detach().cpu().numpy()
        ref_parts = reference_parts(scorer, realval, names, a.seed, a.parts_from.split(","), lbs)
    rng = np.random.default_rng(a.seed)
    shapes, rows = {}, []
    for k in names:
        z = np.load(realval / f"{k}.npz")
        v, f, gt = z["vertices"].astype(np.float64), z["faces"].astype(np.int64), z["smpl_matches"].astype(np.int64)
        pts, faces, idx = scorer.make_scan(v, f, "clean" if clothed else a.variant, rng)
        if k not in keep or (a.from_kept and k not in kept):
            continue
        if clothed:  # each point's part: that of the nearest ground-truth vertex of the shape
            parts = ref_parts[cKDTree(v[gt]).query(v[idx])[1]]
            pts = dress(pts, faces, parts, np.random.default_rng([a.seed, int(k)]), a.variant)
            if a.variant == "skirt":
                pts = skirt(pts, parts, np.random.default_rng([a.seed, int(k), 2]))
        if a.capture:  # the scan's vertices a capture rig would return, the mesh between them
            seen, noisy = capture(pts, faces, np.random.default_rng([a.seed, int(k), 1]))
            new_of_old = np.cumsum(seen) - 1
            faces = new_of_old[faces[seen[faces].all(1)]]
            pts, idx = noisy[seen], idx[seen]
        pts = pts.astype(np.float32).astype(np.float64)  # score.py writes float32 PLY files
        orig_of_scan = np.full(len(pts), -1)
        orig_of_scan[: len(idx)] = idx
        scan_of_orig = np.full(len(v), -1)
        scan_of_orig[idx] = np.arange(len(idx))
        shapes[k] = {"v": v, "gt": gt, "orig_of_scan": orig_of_scan, "scan_of_orig": scan_of_orig}
        if a.from_kept:
            z = np.load(kept[k])
            shapes[k]["corr"] = {st: (z[f"{st}_s2t"], z[f"{st}_t2s"]) for st in STAGES}
            rows.append(json.loads(str(z["row"])))
            continue
        scan = Scan(points=pts, faces=faces, normals=None, file_type="ply")
        t0 = time.perf_counter()
        reg = register_scan(engine, scan, options)
        dt = time.perf_counter() - t0
        shapes[k]["corr"] = stage_correspondences(reg, pts, engine.checkpoint.template.indices)
        s2t = reg.correspondences.scan_to_template
        near = cKDTree(reg.vertices).query(pts[: len(idx)])[0]
        row = {"shape": k, "seconds": round(dt, 1), "stage_seconds": reg.timings_s, "yaw": reg.metrics.get("yaw"),
               "tilt": reg.metrics.get("tilt"), "scan_kind": reg.metrics.get("scan_kind"),
               "retries": reg.metrics.get("retries"),
               "scan_within_2cm_pct": round(float((near <= 0.02).mean() * 100), 1),
               "body_points_labelled_clutter_pct": round(float((s2t[: len(idx)] < 0).mean() * 100), 1)}
        if len(pts) > len(idx):
            row["clutter_labelled_pct"] = round(float((s2t[len(idx):] < 0).mean() * 100), 1)
        rows.append(row)
        if a.keep:
            Path(a.keep).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(Path(a.keep) / f"{k}.npz", scan=pts, vertices=reg.vertices,
                                fitted=reg.fitted_vertices, template_points=reg.template_points,
                                scan_to_template=s2t, metrics=json.dumps(reg.metrics, default=str),
                                row=json.dumps(row, default=str), checkpoint_id=engine.checkpoint_id,
                                **{f"{st}_{d}": c for st, pair in shapes[k]["corr"].items()
                                   for d, c in zip(("s2t", "t2s"), pair)})
        print(json.dumps(row), flush=True)
    ks = list(shapes)
    checkpoint_id = (str(np.load(next(iter(kept.values())))["checkpoint_id"]) if a.from_kept
                     else engine.checkpoint_id)
    summary = {"variant": a.variant, "shapes": len(ks), "checkpoint_id": checkpoint_id,
               "options": options, "seconds_per_scan_median": float(np.median([r["seconds"] for r in rows])),
               "stage_seconds_median": {st: float(np.median([r["stage_seconds"].get(st, 0.0) for r in rows]))
                                        for st in rows[0]["stage_seconds"]}}
    for stage in (STAGES if len(ks) > 1 else ()):  # one shape has no pairs (its registration is still kept)
        e = np.concatenate([pair_errors(shapes[x], shapes[y], stage) for x in ks for y in ks if x != y])
        summary[stage] = summarise(e)
    per_shape = {x: round(float(np.median([pair_errors(shapes[x], shapes[y], "refine").mean()
                                           for y in ks if y != x])) * 100, 1) for x in ks if len(ks) > 1}
    summary["refine_mean_cm_by_shape"] = per_shape
    if a.json:
        Path(a.json).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
