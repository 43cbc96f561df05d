"""The registration pipeline: typed stages composed into ``register_file`` and ``correspond_files``.

Stages (each a function that can be run, timed and tested on its own):
load -> normalize -> nficp -> descent -> fit -> refine -> correspond -> write.

Frames: the network works in the *normalised* frame (Y up, bounding box centred, largest side 1); the body
model is fitted in the *metric* frame (the scan rotated to Y up and converted to metres, not centred), so its
parameters are physical; outputs are written in the input's own frame and units.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from model.body_model import BodyModel, load_body_model
from model.checkpoint import Checkpoint, load_checkpoint
from model.correspond import Correspondences, scan_body_correspondences, scan_to_scan
from model.errors import ScanError
from model.fitting import BodyParams, fit_to_points, refine_chamfer, refine_detail
from model.nficp import DescentResult, NFICPResult, nficp_refine, vertex_descent
from model.pose_prior import PosePrior, load_pose_prior
from model.scan_io import Normalization, Scan, load_scan, normalize, save_ply
from model.train import resolve_device, start_points

Progress = Callable[[str, float], None]
REFINEMENTS = ("none", "chamfer", "detail")
KINDS = {"full": "both", "partial": "scan_to_model", "cluttered": "model_to_scan"}


@dataclass
class Engine:
    """What a worker loads once: the body model, the checkpoint, the pose prior, on one device."""

    body_model: BodyModel
    checkpoint: Checkpoint
    prior: PosePrior
    device: torch.device

    @property
    def checkpoint_id(self) -> str:
        return self.checkpoint.id


def load_engine(checkpoint: str | None = None, device: str = "auto", body_model: str | None = None) -> Engine:
    """Load everything a registration needs. ``NFICP_THREADS`` caps torch's CPU threads: on a machine that
    also runs other work, fewer threads than cores avoid OpenMP contention (measured: 10x slower at 2 threads
    on 2 busy cores, see docs/BENCHMARKS.md)."""
    if os.environ.get("NFICP_THREADS"):
        torch.set_num_threads(max(1, int(os.environ["NFICP_THREADS"])))
    dev = resolve_device(device)
    bm = load_body_model(body_model).to(dev)
    ckpt = load_checkpoint(checkpoint, body_model=bm, device=dev)
    return Engine(body_model=bm, checkpoint=ckpt, prior=load_pose_prior().to(dev), device=dev)


@dataclass
class RegistrationOptions:
    refinement: str = "chamfer"  # none | chamfer | detail
    up: str = "+y"
    units: str = "m"
    kind: str = "full"  # full | partial | cluttered: picks the Chamfer direction
    nficp_steps: int = 20
    nficp_lr: float = 1e-4
    descent_steps: int = 30
    start_yaws: tuple[float, ...] = (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)
    fit_hypotheses: int = 2
    max_refine_points: int = 8000

    @classmethod
    def from_dict(cls, d: dict | None) -> "RegistrationOptions":
        d = {k: v for k, v in (d or {}).items() if v is not None and k != "device"}
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ScanError("bad_option", f"unknown option(s): {', '.join(sorted(unknown))}", 422)
        opts = cls(**d)
        if opts.refinement not in REFINEMENTS:
            raise ScanError("bad_option", f"refinement must be one of {REFINEMENTS}, not {opts.refinement!r}")
        if opts.kind not in KINDS:
            raise ScanError("bad_option", f"kind must be one of {tuple(KINDS)}, not {opts.kind!r}")
        if not (isinstance(opts.nficp_steps, int) and 0 <= opts.nficp_steps <= 200):
            raise ScanError("bad_option", "nficp_steps must be an integer in [0, 200]")
        return opts


@dataclass
class Registration:
    params: BodyParams  # metric frame
    vertices: np.ndarray  # (V, 3) registered mesh, input frame and units
    template_points: np.ndarray  # (690, 3) after descent, input frame and units
    correspondences: Correspondences
    normalization: Normalization
    metrics: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)


def _metric_to_input(norm: Normalization, pts: np.ndarray) -> np.ndarray:
    return norm.invert((np.asarray(pts, np.float64) - norm.center) * norm.scale)


def stage_working_points(points: np.ndarray, faces: np.ndarray | None = None, max_points: int = 10000,
                         voxel: float = 0.005, seed: int = 0) -> np.ndarray:
    """(M, 3) normalised points of even density that the network and the refinement work on, from a scan's
    (N, 3) normalised points and, for a mesh, its (F, 3) faces.

    Scans come with any density: a mesh's vertices can crowd its detailed parts, a capture rig's cloud its
    front. Meshes are resampled uniformly by area; then a voxel filter (0.5% of the largest side, ~0.9 cm on
    an adult) keeps one point per cell, and at most ``max_points`` remain. Correspondences still use every
    input vertex.
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, dtype=np.float64)
    if faces is not None and len(faces) > 0:
        mesh = trimesh.Trimesh(pts, faces, process=False)
        if mesh.area > 0:
            pts = np.concatenate([trimesh.sample.sample_surface(mesh, 3 * max_points, seed=seed)[0], pts])
    cells = np.floor(pts / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    pts = pts[np.sort(first)]
    if len(pts) > max_points:
        pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
    return pts


def stage_nficp(engine: Engine, points: np.ndarray, opts: RegistrationOptions) -> NFICPResult:
    return nficp_refine(engine.checkpoint.network, points, steps=opts.nficp_steps, lr=opts.nficp_lr)


def stage_descent(engine: Engine, refined: NFICPResult, points: np.ndarray,
                  opts: RegistrationOptions) -> list[tuple[float, DescentResult, float]]:
    """Vertex descent from the rest template turned to each of ``opts.start_yaws``; returns
    ``(score, result, yaw)`` for each start, best first. The score is the symmetric Chamfer distance between
    the 690 points and the scan (normalised frame): how well the result lies on the scan.

    A field trained for a few thousand steps does not pull every start to the same place; trying a few
    starting yaws and checking them against the scan costs about a second each."""
    tree = cKDTree(points)
    sub = points[:: max(1, len(points) // 4000)]
    hypotheses = []
    for yaw in opts.start_yaws:
        result = vertex_descent(refined.network, refined.feats,
                                start_points(engine.checkpoint.template, yaw), steps=opts.descent_steps)
        to_scan, _ = tree.query(result.points)
        from_scan, _ = cKDTree(result.points).query(sub)
        hypotheses.append((float(to_scan.mean() + from_scan.mean()), result, float(yaw)))
    return sorted(hypotheses, key=lambda h: h[0])


def stage_fit(engine: Engine, points_metric: np.ndarray) -> tuple[BodyParams, dict]:
    pts = torch.as_tensor(points_metric, dtype=torch.float32, device=engine.device)
    return fit_to_points(engine.body_model, engine.checkpoint.template.indices, pts, engine.prior)


def stage_refine(engine: Engine, params: BodyParams, scan_metric: np.ndarray,
                 opts: RegistrationOptions) -> tuple[BodyParams, np.ndarray | None, dict]:
    """Chamfer refinement (direction by scan kind) and, for ``detail``, per-vertex displacements."""
    if opts.refinement == "none":
        return params, None, {}
    rng = np.random.default_rng(0)
    pts = scan_metric
    if len(pts) > opts.max_refine_points:
        pts = pts[rng.choice(len(pts), opts.max_refine_points, replace=False)]
    target = torch.as_tensor(pts, dtype=torch.float32, device=engine.device)
    params, info = refine_chamfer(engine.body_model, params, target, KINDS[opts.kind], engine.prior)
    displacements = None
    if opts.refinement == "detail":
        displacements = refine_detail(engine.body_model, params, target)
        displacements = displacements.detach().cpu().numpy()
    return params, displacements, info


def surface_distance(verts: np.ndarray, points: np.ndarray, kind: str) -> float:
    """Mean distance between a body (V, 3) and scan points (N, 3) in the direction the scan kind trusts."""
    s2m = float(cKDTree(verts).query(points)[0].mean())
    m2s = float(cKDTree(points).query(verts[::4])[0].mean())
    return {"both": s2m + m2s, "scan_to_model": s2m, "model_to_scan": m2s}[KINDS[kind]]


@dataclass
class FitOutcome:
    fitted: BodyParams  # after the fit to the 690 points
    params: BodyParams  # after refinement
    displacements: np.ndarray | None  # (V, 3) for refinement "detail"
    template_metric: np.ndarray  # (690, 3) the descent result it started from
    info: dict


def stage_fit_and_refine(engine: Engine, hypotheses: list[tuple[float, DescentResult, float]],
                         norm: Normalization, work_metric: np.ndarray, opts: RegistrationOptions,
                         timings: dict[str, float]) -> FitOutcome:
    """Fit and refine the ``opts.fit_hypotheses`` best descent results; keep the one whose final body lies
    best on the scan. Body fits from a weak backbone fall into different minima; a second try is cheap."""
    best, scores = None, []
    for _, descent, yaw in hypotheses[:max(1, opts.fit_hypotheses)]:
        template_metric = norm.normalized_to_metres(descent.points)
        t0 = time.perf_counter()
        fitted, fit_info = stage_fit(engine, template_metric)
        t1 = time.perf_counter()
        params, displacements, ref_info = stage_refine(engine, fitted, work_metric, opts)
        t2 = time.perf_counter()
        timings["fit"] = round(timings.get("fit", 0.0) + t1 - t0, 3)
        timings["refine"] = round(timings.get("refine", 0.0) + t2 - t1, 3)
        verts = body_vertices(engine, params) + (0 if displacements is None else displacements)
        score = surface_distance(verts, work_metric, opts.kind)
        scores.append(round(score, 5))
        if best is None or score < best[0]:
            best = (score, FitOutcome(fitted, params, displacements, template_metric,
                                      {"start_yaw": yaw, "fit": _json_safe(fit_info),
                                       "refine": _json_safe(ref_info)}))
    best[1].info["surface_distance_by_hypothesis_m"] = scores
    return best[1]


def body_vertices(engine: Engine, params: BodyParams) -> np.ndarray:
    with torch.no_grad():
        out = engine.body_model(params.betas, params.body_pose, params.global_orient, params.transl, params.scale)
    return out.vertices[0].cpu().numpy().astype(np.float64)


def _json_safe(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _json_safe(v)
        elif isinstance(v, (np.floating, np.integer)):
            out[k] = v.item()
        elif isinstance(v, (float, int, str, bool, list)) or v is None:
            out[k] = v
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[k] = v.item()
    return out


def register_scan(engine: Engine, scan: Scan, options: dict | RegistrationOptions | None = None,
                  progress: Progress | None = None) -> Registration:
    """Register the body model to a loaded scan; every stage is timed."""
    opts = options if isinstance(options, RegistrationOptions) else RegistrationOptions.from_dict(options)
    progress = progress or (lambda stage, frac: None)
    timings: dict[str, float] = {}
    metrics: dict = {}

    def timed(name: str, frac: float, fn):
        progress(name, frac)
        t0 = time.perf_counter()
        value = fn()
        timings[name] = round(time.perf_counter() - t0, 3)
        return value

    pts_all, norm = timed("normalize", 0.05, lambda: normalize(scan.points, opts.up, opts.units))
    pts_norm = timed("resample", 0.08,
                     lambda: stage_working_points(pts_all, scan.faces if scan.is_mesh else None))
    metrics["working_points"] = int(len(pts_norm))
    refined = timed("nficp", 0.10, lambda: stage_nficp(engine, pts_norm, opts))
    metrics["nficp_loss_before"] = refined.losses[0]
    metrics["nficp_loss_after"] = refined.losses[-1]
    hypotheses = timed("descent", 0.30, lambda: stage_descent(engine, refined, pts_norm, opts))
    metrics["descent_residual"] = hypotheses[0][1].residual
    metrics["descent_chamfer_by_start_yaw"] = {round(y, 3): round(s, 5) for s, _, y in hypotheses}
    scan_metric = norm.to_metres_frame(scan.points)
    work_metric = norm.normalized_to_metres(pts_norm)
    progress("fit", 0.40)
    outcome = stage_fit_and_refine(engine, hypotheses, norm, work_metric, opts, timings)
    metrics.update(outcome.info)
    params, displacements, template_metric = outcome.params, outcome.displacements, outcome.template_metric
    verts_metric = body_vertices(engine, params)
    if displacements is not None:
        verts_metric = verts_metric + displacements
    corr = timed("correspond", 0.90, lambda: scan_body_correspondences(scan_metric, verts_metric))
    metrics["clutter_fraction"] = float((corr.scan_to_template < 0).mean())
    metrics["clutter_threshold_m"] = corr.clutter_threshold
    return Registration(
        params=params, vertices=_metric_to_input(norm, verts_metric),
        template_points=_metric_to_input(norm, template_metric), correspondences=corr,
        normalization=norm, metrics=metrics, timings_s=timings)


def _atomic_write(path: Path, write: Callable[[str], None]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results are meant to be read by others
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _save_npz(path: str, **arrays: np.ndarray) -> None:
    with open(path, "wb") as fh:  # a file object: np.savez would append ".npz" to a bare temp name
        np.savez(fh, **arrays)


def result_document(engine: Engine, reg: Registration, scan_path: Path, scan: Scan, options: dict | None) -> dict:
    return {
        "body_model": {"name": engine.body_model.name, "source": engine.body_model.source,
                       "num_vertices": engine.body_model.num_vertices},
        "checkpoint_id": engine.checkpoint_id,
        "input": {"file": scan_path.name, "file_type": scan.file_type, "num_points": int(len(scan.points)),
                  "num_faces": int(0 if scan.faces is None else len(scan.faces))},
        "options": options or {},
        "parameters": reg.params.to_dict(),
        "frame": {"description": "parameters are in the metric frame: input rotated so that 'up' is +Y, in "
                                 "metres; vertices_input = (vertices_metric / unit_scale) @ rotation",
                  **reg.normalization.to_dict()},
        "metrics": reg.metrics,
        "timings_s": reg.timings_s,
    }


def register_file(engine: Engine, scan_path: Path, out_dir: Path, options: dict | None = None,
                  progress: Progress | None = None) -> dict:
    """Load, register and write ``result.json``, ``registered.ply``, ``correspondences.npz`` into out_dir."""
    progress = progress or (lambda stage, frac: None)
    scan_path, out_dir = Path(scan_path), Path(out_dir)
    t0 = time.perf_counter()
    progress("load", 0.0)
    scan = load_scan(scan_path)
    t_load = round(time.perf_counter() - t0, 3)
    reg = register_scan(engine, scan, options, progress)
    reg.timings_s = {"load": t_load, **reg.timings_s}
    progress("write", 0.95)
    t1 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(out_dir / "registered.ply", lambda p: save_ply(p, reg.vertices, engine.body_model.faces))
    _atomic_write(out_dir / "correspondences.npz", lambda p: _save_npz(
        p, scan_to_template=reg.correspondences.scan_to_template,
        template_to_scan=reg.correspondences.template_to_scan))
    reg.timings_s["write"] = round(time.perf_counter() - t1, 3)
    reg.timings_s["total"] = round(time.perf_counter() - t0, 3)
    doc = result_document(engine, reg, scan_path, scan, options)
    _atomic_write(out_dir / "result.json", lambda p: Path(p).write_text(json.dumps(doc, indent=2)))
    progress("done", 1.0)
    return doc


def correspond_files(engine: Engine, a_path: Path, b_path: Path, out_dir: Path, options: dict | None = None,
                     progress: Progress | None = None) -> dict:
    """Register both scans and write ``matches.npz`` (``a_to_b``, ``b_to_a``, int32, -1 = none)."""
    progress = progress or (lambda stage, frac: None)
    t0 = time.perf_counter()
    regs = []
    for i, path in enumerate((a_path, b_path)):
        progress(f"register_{'ab'[i]}", 0.5 * i)
        regs.append(register_scan(engine, load_scan(Path(path)), options))
    a_to_b, b_to_a = scan_to_scan(regs[0].correspondences, regs[1].correspondences)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(out_dir / "matches.npz", lambda p: _save_npz(p, a_to_b=a_to_b, b_to_a=b_to_a))
    doc = {"checkpoint_id": engine.checkpoint_id, "a": Path(a_path).name, "b": Path(b_path).name,
           "num_a": int(len(a_to_b)), "num_b": int(len(b_to_a)),
           "timings_s": {"a": regs[0].timings_s, "b": regs[1].timings_s,
                         "total": round(time.perf_counter() - t0, 3)}}
    _atomic_write(out_dir / "result.json", lambda p: Path(p).write_text(json.dumps(doc, indent=2)))
    progress("done", 1.0)
    return doc
