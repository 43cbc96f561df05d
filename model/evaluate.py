"""``nficp evaluate``: the paper's ablation on our held-out synthetic set, and pairwise correspondence.

Held-out set: identities from the held-out phenotype samples, poses and yaws from a fixed seed (disjoint from
training, which draws from the other phenotype samples). For each scan kind it reports the vertex error in cm
after each stage: backbone alone (the 690 template points the pristine field gives, by voting at the
orientation ``stage_orient`` picks), + NF-ICP (the same with the refined weights), + body fit (all body-model vertices), + refinement (Chamfer). Pairwise:
consecutive scans of a kind are matched through the body model; error in cm and CorrNet3D's Corr% at 2/5/10%
of the target's diameter.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from model import metrics
from model.correspond import scan_body_correspondences, scan_to_scan
from model.pipeline import (Engine, RegistrationOptions, body_vertices, load_engine, stage_estimate,
                            stage_fit_and_refine, stage_isolate_body, stage_orient, stage_scan_kind,
                            stage_working_points)
from model.scan_io import Scan
from model.synthetic import EVAL_SEED, ScanOptions, make_bodies, make_scan

SCAN_KINDS = {
    "clean": (ScanOptions(num_points=8000, noise=0.002), "full"),
    "noisy": (ScanOptions(num_points=8000, noise=0.01), "full"),
    "partial": (ScanOptions(num_points=6000, noise=0.003, partial=True), "partial"),
    "cluttered": (ScanOptions(num_points=6000, noise=0.003, clutter=0.2), "cluttered"),
    "clothed": (ScanOptions(num_points=8000, noise=0.003, cloth=0.02), "full"),
}


def _cm(x: float) -> float:
    return round(100.0 * float(x), 2)


def evaluate_kind(engine: Engine, kind: str, num_scans: int, seed: int) -> dict:
    scan_opts, scan_kind = SCAN_KINDS[kind]
    rng = np.random.default_rng(seed)
    bodies = make_bodies(engine.body_model.cpu(), num_scans, rng, split="eval")
    engine.body_model.to(engine.device)
    tpl = engine.checkpoint.template
    opts = RegistrationOptions(kind=scan_kind)
    rows = {"backbone": [], "nficp": [], "fit": [], "refine": []}
    seconds, corrs, scans = [], [], []
    for body in bodies:
        scan = make_scan(body, scan_opts, rng)
        t0 = time.perf_counter()
        body_mask, _, norm = stage_isolate_body(Scan(scan.points.astype(np.float64), None, None, "npy"), opts)
        pts = stage_working_points(norm.apply(scan.points[body_mask]))
        gt_template = body.vertices[tpl.indices]
        yaw = stage_orient(engine, pts, norm, opts)[0][1]
        pristine = stage_estimate(engine, pts, yaw, replace(opts, nficp_steps=0))
        rows["backbone"].append(metrics.vertex_error(norm.normalized_to_metres(pristine.points), gt_template))
        estimate = stage_estimate(engine, pts, yaw, opts)
        rows["nficp"].append(metrics.vertex_error(norm.normalized_to_metres(estimate.points), gt_template))
        _, view_axis = stage_scan_kind(norm.normalized_to_metres(pts), opts)
        outcome = stage_fit_and_refine(engine, [estimate], norm, norm.normalized_to_metres(pts), opts, {}, view_axis)
        rows["fit"].append(metrics.vertex_error(body_vertices(engine, outcome.fitted), body.vertices))
        verts = body_vertices(engine, outcome.params)
        rows["refine"].append(metrics.vertex_error(verts, body.vertices))
        seconds.append(time.perf_counter() - t0)
        corrs.append(scan_body_correspondences(scan.points, verts))
        scans.append((scan, body))
    pair_err, pair_acc = [], []
    for i in range(len(scans) - 1):
        (sa, _), (sb, bb) = scans[i], scans[i + 1]
        a_to_b, _ = scan_to_scan(corrs[i], corrs[i + 1])
        valid = (sa.vertex_of_point >= 0) & (a_to_b >= 0)
        # Truth: the point of B nearest to where A's point lies on the body (its true vertex, posed as in B).
        _, truth = cKDTree(sb.points).query(bb.vertices[sa.vertex_of_point[valid]])
        pair_err.append(metrics.correspondence_error(a_to_b[valid], truth, sb.points))
        pair_acc.append(metrics.correspondence_accuracy(a_to_b[valid], truth, sb.points,
                                                        thresholds=(0.02, 0.05, 0.10)))
    acc = np.mean(pair_acc, axis=0) if pair_acc else np.full(3, np.nan)
    return {
        "scans": num_scans,
        "vertex_error_cm": {k: _cm(np.mean(v)) for k, v in rows.items()},
        "pairwise_error_cm": _cm(np.mean(pair_err)) if pair_err else None,
        "corr_pct": {"2%": round(100 * float(acc[0]), 1), "5%": round(100 * float(acc[1]), 1),
                     "10%": round(100 * float(acc[2]), 1)},
        "seconds_per_scan": round(float(np.mean(seconds)), 2),
    }


def evaluate(checkpoint: str | None = None, num_scans: int = 20, device: str = "auto",
             kinds: list[str] | None = None, seed: int = EVAL_SEED) -> dict:
    engine = load_engine(checkpoint, device=device)
    kinds = kinds or list(SCAN_KINDS)
    unknown = set(kinds) - set(SCAN_KINDS)
    if unknown:
        raise ValueError(f"unknown scan kinds {sorted(unknown)}; choose from {list(SCAN_KINDS)}")
    return {"checkpoint_id": engine.checkpoint_id, "device": str(engine.device), "seed": seed,
            "kinds": {k: evaluate_kind(engine, k, num_scans, seed + i) for i, k in enumerate(kinds)}}


def format_table(report: dict) -> str:
    lines = [f"checkpoint {report['checkpoint_id']} on {report['device']}, held-out seed {report['seed']}",
             "", "| scans | n | backbone | + NF-ICP | + fit | + refine | pair err (cm) | Corr 2% | 5% | 10% | s/scan |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for kind, r in report["kinds"].items():
        v, c = r["vertex_error_cm"], r["corr_pct"]
        lines.append(f"| {kind} | {r['scans']} | {v['backbone']} | {v['nficp']} | {v['fit']} | {v['refine']} | "
                     f"{r['pairwise_error_cm']} | {c['2%']} | {c['5%']} | {c['10%']} | {r['seconds_per_scan']} |")
    lines.append("\nvertex errors in cm (mean Euclidean distance to the truth): backbone and + NF-ICP over the 690 "
                 "template points, + fit and + refine over all body-model vertices")
    return "\n".join(lines)
