"""Writing a registration's results: ``register_file`` and ``correspond_files`` run the pipeline's stages
(``model.pipeline``) on files and write their outputs into a folder, each file atomically.

A registration folder holds (README.md, "What a registration writes"): ``result.json``, ``registered.ply``
(and ``registered.obj``/``registered.glb`` when asked), ``registered_base.ply`` (the body without its SMPL+D
displacements, refinement "detail" only), ``params.npz`` (parameters that smplx users load directly, joints,
displacements) and ``correspondences.npz`` (with per-point and per-vertex confidence). With ``Engine.output``
(real SMPL files, ``model.body_transfer``) all of them are in that model.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from scipy.spatial import cKDTree

from model.body_model import BodyModel
from model.body_transfer import TemplateMap, transfer
from model.correspond import Correspondences, scan_to_scan
from model.fitting import BodyParams
from model.mesh_formats import MESH_FORMATS, mesh_bytes
from model.options import ScanLimits
from model.pipeline import Engine, Progress, Registration, RegistrationOptions, _metric_to_input, register_scan
from model.scan_io import Scan, load_scan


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


@dataclass
class BodyResult:
    """The registration as users get it, in the output body model (the engine's, or ``Engine.output``'s)."""

    model: BodyModel
    params: BodyParams  # metric frame
    base_vertices: np.ndarray  # (V, 3) the model's mesh for ``params``, metric frame, no displacements
    displacements: np.ndarray | None  # (V, 3) SMPL+D offsets, metric (refinement "detail"; else None)
    joints: np.ndarray  # (24, 3) metric frame
    correspondences: Correspondences  # indexing this model's vertices
    transfer: dict | None = None  # how the output model was fitted to the registered surface

    @property
    def vertices(self) -> np.ndarray:
        return self.base_vertices if self.displacements is None else self.base_vertices + self.displacements


def _posed(model: BodyModel, params: BodyParams) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        out = model(**params.as_kwargs())
    return (out.vertices[0].cpu().numpy().astype(np.float64), out.joints[0].cpu().numpy().astype(np.float64))


def carried_correspondences(corr: Correspondences, tmap: TemplateMap, source_faces: np.ndarray,
                            source_vertices: np.ndarray, target_vertices: np.ndarray) -> Correspondences:
    """The scan <-> source-model correspondences re-indexed by the target model's vertices: a scan point
    takes the target vertex nearest to its source vertex; a target vertex takes the scan point (and the
    confidence) of the source vertex that carries most of its template-map weight. Clutter labels and scan
    confidences are unchanged."""
    source_of_target = np.asarray(source_faces)[tmap.triangles, tmap.barycentric.argmax(1)]
    _, target_of_source = cKDTree(target_vertices).query(source_vertices)
    s2t = np.where(corr.scan_to_template >= 0, target_of_source[np.maximum(corr.scan_to_template, 0)], -1)
    vconf = None if corr.vertex_confidence is None else corr.vertex_confidence[source_of_target]
    return Correspondences(s2t.astype(np.int32), corr.template_to_scan[source_of_target], corr.clutter_threshold,
                           corr.scan_confidence, vconf, corr.scan_distance)


def body_result(engine: Engine, reg: Registration, opts: RegistrationOptions) -> BodyResult:
    """``reg`` in the engine's output model: its own body model, or (``Engine.output``) the user's SMPL-format
    model fitted to the registered surface."""
    registered = reg.normalization.to_metres_frame(reg.vertices)
    detail = opts.refinement == "detail"
    base, joints = _posed(engine.body_model, reg.params)
    if engine.output is None:
        return BodyResult(engine.body_model, reg.params, base, registered - base if detail else None, joints,
                          reg.correspondences)
    out = engine.output
    moved = transfer(out.model, out.template_map, engine.prior, engine.body_model.faces, base,
                     registered if detail else None)
    _, joints = _posed(out.model, moved.params)
    result = BodyResult(out.model, moved.params, moved.vertices, moved.displacements, joints,
                        reg.correspondences, moved.info)
    result.correspondences = carried_correspondences(reg.correspondences, out.template_map,
                                                     engine.body_model.faces, registered, result.vertices)
    return result


def model_record(model: BodyModel) -> dict:
    return {"name": model.name, "source": model.source, "num_vertices": model.num_vertices}


def result_document(engine: Engine, reg: Registration, scan_path: Path, scan: Scan,
                    options: RegistrationOptions, body: BodyResult) -> dict:
    doc = {
        "body_model": model_record(body.model),
        "checkpoint_id": engine.checkpoint_id,
        "input": {"file": scan_path.name, "file_type": scan.file_type, "num_points": int(len(scan.points)),
                  "num_faces": int(0 if scan.faces is None else len(scan.faces))},
        "options": {**options.ran(engine), "units": reg.normalization.units},  # "auto" as the unit it read
        "parameters": body.params.to_dict(),
        "joints": np.round(body.joints, 6).tolist(),  # (24, 3) SMPL joints, metric frame like the parameters
        "frame": {"description": "parameters and joints are in the metric frame: input rotated so that 'up' "
                                 "is +Y, in metres; vertices_input = (vertices_metric / unit_scale) @ rotation",
                  **reg.normalization.to_dict()},
        "metrics": reg.metrics,
        "timings_s": reg.timings_s,
    }
    if body.transfer is not None:
        doc["body_model"]["fitted_with"] = model_record(engine.body_model)
        doc["metrics"] = {**reg.metrics, "transfer": body.transfer}
    return doc


def params_arrays(body: BodyResult, reg: Registration) -> dict[str, np.ndarray]:
    """What ``params.npz`` holds: the smplx arguments, our ``scale``, joints, frame and displacements."""
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in body.params.as_kwargs().items()}
    arrays.update(joints=body.joints.astype(np.float32), rotation=reg.normalization.rotation.astype(np.float64),
                  unit_scale=np.float64(reg.normalization.unit_scale),
                  body_model=np.str_(f"{body.model.name}: {body.model.source}"))
    if body.displacements is not None:
        arrays["displacements"] = body.displacements.astype(np.float32)
    return arrays


def write_registration(out_dir: Path, reg: Registration, body: BodyResult,
                       mesh_formats: Iterable[str] = ("ply",)) -> list[str]:
    """Every registration file but result.json into ``out_dir``; returns their names."""
    formats = list(dict.fromkeys(["ply", *mesh_formats]))  # registered.ply always: the service serves it
    unknown = set(formats) - set(MESH_FORMATS)
    if unknown:
        raise ValueError(f"mesh formats must be among {sorted(MESH_FORMATS)}, got {sorted(unknown)}")
    faces = body.model.faces
    written = []

    def put(name: str, write: Callable[[str], None]) -> None:
        _atomic_write(out_dir / name, write)
        written.append(name)

    for fmt in formats:
        blob = mesh_bytes(_metric_to_input(reg.normalization, body.vertices), faces, fmt)
        put(f"registered.{MESH_FORMATS[fmt][0]}", lambda p, b=blob: Path(p).write_bytes(b))
    if body.displacements is not None:
        blob = mesh_bytes(_metric_to_input(reg.normalization, body.base_vertices), faces, "ply")
        put("registered_base.ply", lambda p: Path(p).write_bytes(blob))
    put("params.npz", lambda p: _save_npz(p, **params_arrays(body, reg)))
    corr = body.correspondences
    put("correspondences.npz", lambda p: _save_npz(
        p, scan_to_template=corr.scan_to_template, template_to_scan=corr.template_to_scan,
        scan_confidence=corr.scan_confidence, template_confidence=corr.vertex_confidence))
    return written


def register_file(engine: Engine, scan_path: Path, out_dir: Path, options: dict | None = None,
                  progress: Progress | None = None, limits: ScanLimits | None = None,
                  mesh_formats: Iterable[str] = ("ply",)) -> dict:
    """Load, register and write the registration folder (module docstring) into out_dir.

    The scan is loaded with ``limits`` (default: the service's caps from the environment, the same
    ``NFICP_MAX_*`` settings the API checked the upload with)."""
    opts = RegistrationOptions.from_dict(options)
    progress = progress or (lambda stage, frac: None)
    scan_path, out_dir = Path(scan_path), Path(out_dir)
    t0 = time.perf_counter()
    progress("load", 0.0)
    scan = load_scan(scan_path, **(limits or ScanLimits.from_env()).caps())
    t_load = round(time.perf_counter() - t0, 3)
    reg = register_scan(engine, scan, opts, progress)
    reg.timings_s = {"load": t_load, **reg.timings_s}
    if engine.output is not None:
        progress("transfer", 0.93)
    t1 = time.perf_counter()
    body = body_result(engine, reg, opts)
    if engine.output is not None:
        reg.timings_s["transfer"] = round(time.perf_counter() - t1, 3)
    progress("write", 0.95)
    t1 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    write_registration(out_dir, reg, body, mesh_formats)
    reg.timings_s["write"] = round(time.perf_counter() - t1, 3)
    reg.timings_s["total"] = round(time.perf_counter() - t0, 3)
    doc = result_document(engine, reg, scan_path, scan, opts, body)
    _atomic_write(out_dir / "result.json", lambda p: Path(p).write_text(json.dumps(doc, indent=2)))
    progress("done", 1.0)
    return doc


def correspond_files(engine: Engine, a_path: Path, b_path: Path, out_dir: Path, options: dict | None = None,
                     progress: Progress | None = None, limits: ScanLimits | None = None) -> dict:
    """Register both scans and write ``matches.npz`` (``a_to_b``, ``b_to_a``, int32, -1 = none)."""
    progress = progress or (lambda stage, frac: None)
    opts = RegistrationOptions.from_dict(options)
    caps = (limits or ScanLimits.from_env()).caps()
    scans = [load_scan(Path(path), **caps) for path in (a_path, b_path)]
    t0 = time.perf_counter()
    regs = []
    for i, scan in enumerate(scans):
        progress(f"register_{'ab'[i]}", 0.5 * i)
        regs.append(register_scan(engine, scan, opts))
    a_to_b, b_to_a = scan_to_scan(regs[0].correspondences, regs[1].correspondences)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(out_dir / "matches.npz", lambda p: _save_npz(p, a_to_b=a_to_b, b_to_a=b_to_a))
    doc = {"checkpoint_id": engine.checkpoint_id, "a": Path(a_path).name, "b": Path(b_path).name,
           "num_a": int(len(a_to_b)), "num_b": int(len(b_to_a)), "options": opts.ran(engine),
           "timings_s": {"a": regs[0].timings_s, "b": regs[1].timings_s,
                         "total": round(time.perf_counter() - t0, 3)}}
    _atomic_write(out_dir / "result.json", lambda p: Path(p).write_text(json.dumps(doc, indent=2)))
    progress("done", 1.0)
    return doc
