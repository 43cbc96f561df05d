"""Writing a registration's results: ``register_file`` and ``correspond_files`` run the pipeline's stages
(``model.pipeline``) on files and write their outputs into a folder, each file atomically.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from model.correspond import scan_to_scan
from model.options import ScanLimits
from model.pipeline import Engine, Progress, Registration, RegistrationOptions, register_scan
from model.scan_io import Scan, load_scan, save_ply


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


def result_document(engine: Engine, reg: Registration, scan_path: Path, scan: Scan,
                    options: RegistrationOptions) -> dict:
    return {
        "body_model": {"name": engine.body_model.name, "source": engine.body_model.source,
                       "num_vertices": engine.body_model.num_vertices},
        "checkpoint_id": engine.checkpoint_id,
        "input": {"file": scan_path.name, "file_type": scan.file_type, "num_points": int(len(scan.points)),
                  "num_faces": int(0 if scan.faces is None else len(scan.faces))},
        "options": options.ran(engine),
        "parameters": reg.params.to_dict(),
        "frame": {"description": "parameters are in the metric frame: input rotated so that 'up' is +Y, in "
                                 "metres; vertices_input = (vertices_metric / unit_scale) @ rotation",
                  **reg.normalization.to_dict()},
        "metrics": reg.metrics,
        "timings_s": reg.timings_s,
    }


def register_file(engine: Engine, scan_path: Path, out_dir: Path, options: dict | None = None,
                  progress: Progress | None = None, limits: ScanLimits | None = None) -> dict:
    """Load, register and write ``result.json``, ``registered.ply``, ``correspondences.npz`` into out_dir.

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
    progress("write", 0.95)
    t1 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(out_dir / "registered.ply", lambda p: save_ply(p, reg.vertices, engine.body_model.faces))
    _atomic_write(out_dir / "correspondences.npz", lambda p: _save_npz(
        p, scan_to_template=reg.correspondences.scan_to_template,
        template_to_scan=reg.correspondences.template_to_scan))
    reg.timings_s["write"] = round(time.perf_counter() - t1, 3)
    reg.timings_s["total"] = round(time.perf_counter() - t0, 3)
    doc = result_document(engine, reg, scan_path, scan, opts)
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
