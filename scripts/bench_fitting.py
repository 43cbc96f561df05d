"""Accuracy and speed of the body-model fitting stages on synthetic held-out bodies; prints markdown tables.

    .venv/bin/python scripts/bench_fitting.py                # main table, 10 bodies
    .venv/bin/python scripts/bench_fitting.py --n 20 --compare   # plus optimiser / prior / NN / LBS comparisons
    .venv/bin/python scripts/bench_fitting.py --n 3 --coarse     # only: coarse passes one by one vs batched
    .venv/bin/python scripts/bench_fitting.py --orient --reps 3  # only: orientation-screening fits, same

Bodies: ``make_bodies(split="test")`` (held-out shapes, ``sample_poses`` poses, random yaw, scale 1). Errors are
mean Euclidean distances over all 13,718 vertices against the true mesh; orientation error is the geodesic
angle between the fitted and true global_orient. Chamfer starts: the fit to exact points plus N(0, 0.05 rad) on
every pose value and a 4 cm translation error. Runs on CPU with ``--threads`` torch threads (default 1).

``--coarse``: the pipeline's coarse passes (``stage_part_refine``: 100 steps, sigma 0.1 -> 0.03 m, every 3rd
surface vertex, 3,000 scan points) from 7 starts per body (the truth plus N(0, 0.1 rad) pose and 3 cm
translation errors; 4 part-constrained, 3 label-free, as the fit and 3 arm restarts give), each by its own
``refine_chamfer`` call and all in one ``refine_chamfer_batch`` call; parts are the template's 16 segments.

``--orient``: ``stage_orient``'s 8 short fits (60 Adam steps, 20 alignment steps, one shape solve, no L-BFGS)
on one synthetic scan (the first of ``--n`` held-out bodies, 8,000 points, 2 mm noise): the shipped field
votes the 690 points at each of 8 yaws as the pipeline does, then the 8 fits run one ``fit_to_points`` call
each and in one ``fit_to_points_batch`` call, alternately first, ``--reps`` times in the same process.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.body_model import load_body_model  # noqa: E402
from model.fitting import (  # noqa: E402
    BodyParams, Skinner, _nearest, _nearest_cdist, fit_to_points, fit_to_points_batch, mesh_laplacian,
    posed_vertices, refine_chamfer, refine_chamfer_batch, refine_detail)
from model.pose_prior import build_pose_prior, load_pose_prior  # noqa: E402
from model.synthetic import ScanOptions, make_bodies, make_scan, sample_poses  # noqa: E402
from model.template import build_template, vertex_segments  # noqa: E402


def vertex_error(bm, params, body) -> float:
    return float(np.linalg.norm(posed_vertices(bm, params).numpy() - body.vertices, axis=1).mean())


def orient_error(params, body) -> float:
    r = Rotation.from_rotvec(params.global_orient[0].numpy()) * Rotation.from_rotvec(body.global_orient).inv()
    return float(np.degrees(r.magnitude()))


def truth(body) -> BodyParams:
    return BodyParams(torch.as_tensor(body.betas)[None], torch.as_tensor(body.body_pose)[None],
                      torch.as_tensor(body.global_orient)[None], torch.zeros(1, 3), torch.ones(1, 1))


def scan_to_mesh(bm, verts, points) -> float:
    mesh = trimesh.Trimesh(verts, bm.faces, process=False)
    dense = trimesh.sample.sample_surface(mesh, 200000, seed=0)[0]
    return float(cKDTree(dense).query(points)[0].mean())


def row(name, errs, times, extra=""):
    e = np.asarray(errs) * 100
    return (f"| {name} | {e.mean():.2f} | {np.percentile(e, 90):.2f} | {e.max():.2f} | {extra} | "
            f"{np.mean(times):.2f} | {np.max(times):.2f} |")


def fit_rows(bm, tp, prior, bodies, rng, label="", **kw):
    rows = []
    fits = []
    for noise in (0.0, 0.01):
        errs, oris, times = [], [], []
        for b in bodies:
            pts = b.vertices[tp.indices] + rng.normal(0.0, noise, (690, 3))
            t = time.perf_counter()
            params, _ = fit_to_points(bm, tp.indices, torch.as_tensor(pts, dtype=torch.float32), prior, **kw)
            times.append(time.perf_counter() - t)
            errs.append(vertex_error(bm, params, b))
            oris.append(orient_error(params, b))
            if noise == 0.0:
                fits.append(params)
        o = np.asarray(oris)
        rows.append(row(f"fit_to_points{label}, {'exact' if noise == 0 else '1 cm noise'}", errs, times,
                        f"orient {o.mean():.1f} / max {o.max():.1f} deg"))
    return rows, fits


def chamfer_rows(bm, prior, bodies, fits, rng, iters=150):
    rows = []
    cases = [("full scan, both", ScanOptions(num_points=10000), "both"),
             ("partial scan, scan_to_model", ScanOptions(num_points=10000, partial=True), "scan_to_model"),
             ("20% clutter, model_to_scan", ScanOptions(num_points=10000, clutter=0.2), "model_to_scan"),
             ("20% clutter, both", ScanOptions(num_points=10000, clutter=0.2), "both")]
    for name, opts, direction in cases:
        before, errs, times = [], [], []
        for b, fit in zip(bodies, fits):
            scan = make_scan(b, opts, rng)
            start = fit.detach()
            start.body_pose += torch.as_tensor(rng.normal(0.0, 0.05, (1, 69)), dtype=torch.float32)
            shift = rng.normal(size=3)
            start.transl += torch.as_tensor(0.04 * shift / np.linalg.norm(shift), dtype=torch.float32)[None]
            before.append(vertex_error(bm, start, b))
            t = time.perf_counter()
            out, _ = refine_chamfer(bm, start, torch.as_tensor(scan.points), direction, prior, iters=iters)
            times.append(time.perf_counter() - t)
            errs.append(vertex_error(bm, out, b))
        rows.append(row(f"refine_chamfer {name} ({len(scan.points)} pts)", errs, times,
                        f"start {np.mean(before) * 100:.2f} cm"))
    return rows


COARSE = {"iters": 100, "sigma": (0.1, 0.03), "vertex_stride": 3, "max_scan_points": 3000}


def coarse_rows(bm, tp, prior, bodies, rng, num_starts=7):
    """Seconds per body for ``num_starts`` coarse passes one by one and batched, and how far apart they end."""
    vertex_labels = vertex_segments(tp, bm.v_template.numpy())  # the network's 16 parts, as the pipeline's
    seq, bat, diff = [], [], []
    for b in bodies:
        scan = make_scan(b, ScanOptions(num_points=10000), rng)
        points = torch.as_tensor(scan.points, dtype=torch.float32)
        labelled = (vertex_labels[scan.vertex_of_point], vertex_labels)
        # as the pipeline: the fit part-constrained, then each restart part-constrained and label-free
        labels = [labelled if k == 0 or k % 2 else (None, None) for k in range(num_starts)]
        starts = []
        for _ in range(num_starts):
            start = truth(b)
            start.body_pose += torch.as_tensor(rng.normal(0.0, 0.1, (1, 69)), dtype=torch.float32)
            start.transl += torch.as_tensor(rng.normal(0.0, 0.03, (1, 3)), dtype=torch.float32)
            starts.append(start)
        t = time.perf_counter()
        alone = [refine_chamfer(bm, s, points, "both", prior, scan_labels=sl, vertex_labels=vl, **COARSE)[0]
                 for s, (sl, vl) in zip(starts, labels)]
        seq.append(time.perf_counter() - t)
        t = time.perf_counter()
        together = refine_chamfer_batch(bm, starts, points, "both", prior, labels=labels, **COARSE)
        bat.append(time.perf_counter() - t)
        diff.append(max(float(np.linalg.norm(posed_vertices(bm, a).numpy() - posed_vertices(bm, p).numpy(),
                                             axis=1).max()) for a, (p, _) in zip(alone, together)))
    return [f"| {num_starts} coarse passes, one by one | {np.mean(seq):.2f} | {np.max(seq):.2f} | |",
            f"| {num_starts} coarse passes, batched | {np.mean(bat):.2f} | {np.max(bat):.2f} | "
            f"{np.mean(seq) / np.mean(bat):.2f}x faster; results apart by {max(diff) * 1000:.3f} mm at most |"]


SCREEN = {"iters": 60, "lbfgs_iters": 0, "global_iters": 20, "shape_solves": (0.5,)}  # as stage_orient


def screening_targets(body, rng, yaws=8):
    """The engine, yaws (8,) and (8, 690, 3) metric points the shipped field votes for a scan of ``body``
    turned to each yaw, as ``stage_orient`` makes them."""
    from model.nficp import encode_scan, vote_template_points
    from model.pipeline import (RegistrationOptions, load_engine, orientation_matrix, stage_isolate_body,
                                stage_working_points)
    from model.scan_io import Scan

    engine = load_engine(device="cpu")
    scan = make_scan(body, ScanOptions(num_points=8000, noise=0.002), rng)
    mask, _, norm = stage_isolate_body(Scan(scan.points.astype(np.float64), None, None, "npy"), RegistrationOptions())
    pts = stage_working_points(norm.apply(scan.points[mask]))
    sub = pts[:: max(1, len(pts) // 2000)]
    net, turns, targets = engine.checkpoint.network, np.arange(yaws) * (2 * np.pi / yaws), []
    vote_template_points(net, encode_scan(net, pts), sub)  # untimed: the first network call pays one-off costs
    t = time.perf_counter()
    for yaw in turns:
        rot = orientation_matrix(yaw)
        vote = vote_template_points(net, encode_scan(net, pts @ rot.T), sub @ rot.T)
        targets.append(norm.normalized_to_metres(vote.points @ rot))
    votes_s = time.perf_counter() - t
    return engine, turns, torch.as_tensor(np.stack(targets), dtype=torch.float32), votes_s


def orient_rows(body, rng, reps=3):
    """Seconds for the 8 screening fits of one scan one by one and batched (interleaved, ``reps`` each), and
    how far apart their results and rankings are."""
    threads = torch.get_num_threads()
    engine, turns, targets, votes_s = screening_targets(body, rng)
    torch.set_num_threads(threads)  # load_engine applies NFICP_THREADS; time at the bench's --threads
    bm, idx, prior = engine.body_model, engine.checkpoint.template.indices, engine.prior
    runs = {"one by one": lambda: [fit_to_points(bm, idx, t, prior, **SCREEN) for t in targets],
            "batched": lambda: fit_to_points_batch(bm, idx, targets, prior, **SCREEN)}
    times = {k: [] for k in runs}
    results = {}
    for r in range(reps):
        for name in (list(runs) if r % 2 == 0 else list(runs)[::-1]):  # alternate who goes first
            t = time.perf_counter()
            results[name] = runs[name]()
            times[name].append(time.perf_counter() - t)
    seq, bat = results["one by one"], results["batched"]
    data_gap = max(abs(a[1]["data"] - b[1]["data"]) for a, b in zip(seq, bat))
    vert_gap = max(float((posed_vertices(bm, a[0]) - posed_vertices(bm, b[0])).norm(dim=-1).max())
                   for a, b in zip(seq, bat))
    rank = lambda fits: [round(float(y), 3) for _, y in sorted(zip([i["data"] for _, i in fits], turns))]
    same = rank(seq) == rank(bat)
    ratio = np.mean(times["one by one"]) / np.mean(times["batched"])
    return [f"| votes at the 8 yaws (not batched, unchanged) | {votes_s:.2f} | | |",
            *(f"| 8 screening fits, {k} | {np.mean(v):.2f} | {np.min(v):.2f} | {', '.join(f'{x:.2f}' for x in v)} |"
              for k, v in times.items()),
            f"| | {ratio:.2f}x faster | | data apart by {data_gap:.1e} m, vertices by {vert_gap:.1e} m at most; "
            f"ranking {'the same' if same else 'DIFFERENT'} "
            f"(best yaw {rank(bat)[0]:.2f} rad) |"]


def detail_rows(bm, bodies, rng, weights=(10.0, 0.0)):
    rows = []
    lap = mesh_laplacian(bm.faces, bm.num_vertices)
    scans = [make_scan(b, ScanOptions(num_points=10000, noise=0.002, cloth=0.02), rng) for b in bodies]
    for lw in weights:
        before, after, rough, times = [], [], [], []
        for b, scan in zip(bodies, scans):
            params = truth(b)
            base = posed_vertices(bm, params).numpy()
            t = time.perf_counter()
            disp = refine_detail(bm, params, torch.as_tensor(scan.points), laplacian_weight=lw).numpy()
            times.append(time.perf_counter() - t)
            before.append(scan_to_mesh(bm, base, scan.points))
            after.append(scan_to_mesh(bm, base + disp, scan.points))
            rough.append(np.linalg.norm(lap @ disp, axis=1).mean() / np.linalg.norm(disp, axis=1).mean())
        rows.append(f"| refine_detail, laplacian_weight={lw:g} (2 cm bumps) | scan-to-mesh {np.mean(before) * 1000:.1f}"
                    f" -> {np.mean(after) * 1000:.1f} mm | roughness |LD|/|D| {np.mean(rough):.3f} | "
                    f"{np.mean(times):.2f} s |")
    return rows


def micro(bm, tp):
    out = []
    g = torch.Generator().manual_seed(0)
    args = [torch.randn(1, 10, generator=g), 0.3 * torch.randn(1, 69, generator=g), torch.randn(1, 3, generator=g),
            torch.zeros(1, 3), torch.ones(1, 1)]
    args = [a.requires_grad_(True) for a in args]
    sk_all, sk690 = Skinner(bm), Skinner(bm, tp.indices)
    for name, fn in (("smplx BodyModel, 13,718 vertices", lambda: bm(*args).vertices),
                     ("Skinner, all 13,718 vertices", lambda: sk_all(*args)[0]),
                     ("Skinner, 690 template vertices", lambda: sk690(*args)[0])):
        fn().sum().backward()
        t = time.perf_counter()
        for _ in range(20):
            fn().sum().backward()
        out.append(f"| LBS forward+backward: {name} | {(time.perf_counter() - t) / 20 * 1000:.1f} ms |")
    q, r = torch.randn(10000, 3, generator=g), torch.randn(13348, 3, generator=g)
    for name, fn in (("cKDTree build+query", lambda: _nearest(q, r)), ("torch.cdist chunked", lambda: _nearest_cdist(q, r))):
        t = time.perf_counter()
        for _ in range(3):
            fn()
        out.append(f"| nearest neighbours 10k -> 13k points: {name} | {(time.perf_counter() - t) / 3 * 1000:.1f} ms |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10, help="bodies per row")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compare", action="store_true", help="also optimiser, prior, NN and LBS comparisons")
    ap.add_argument("--coarse", action="store_true", help="only the coarse passes, one by one vs batched")
    ap.add_argument("--orient", action="store_true", help="only the orientation-screening fits, one by one vs "
                    "batched (loads the shipped checkpoint)")
    ap.add_argument("--reps", type=int, default=3, help="--orient: timed runs of each variant")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    bm = load_body_model()
    tp = build_template(bm.v_template.numpy(), bm.faces)
    prior = load_pose_prior()
    rng = np.random.default_rng(args.seed)
    bodies = make_bodies(bm, args.n, rng, split="test")
    print(f"{args.n} held-out bodies, torch threads {args.threads}\n")
    if args.orient:
        print("| orientation screening, one scan | mean s | min s | runs s / notes |")
        print("|---|---|---|---|")
        print("\n".join(orient_rows(bodies[0], rng, args.reps)), flush=True)
        return
    if args.coarse:
        print("| coarse passes per body | mean s | max s | notes |")
        print("|---|---|---|---|")
        print("\n".join(coarse_rows(bm, tp, prior, bodies, rng)), flush=True)
        return
    print("| stage | mean err cm | p90 | max | notes | mean s | max s |")
    print("|---|---|---|---|---|---|---|")
    rows, fits = fit_rows(bm, tp, prior, bodies, rng)
    print("\n".join(rows), flush=True)
    print("\n".join(chamfer_rows(bm, prior, bodies, fits, rng)), flush=True)
    print()
    print("| stage | distance | smoothness | mean s |")
    print("|---|---|---|---|")
    print("\n".join(detail_rows(bm, bodies[: max(2, args.n // 3)], rng)), flush=True)
    if not args.compare:
        return
    print("\n| variant (fit_to_points) | mean err cm | p90 | max | notes | mean s | max s |")
    print("|---|---|---|---|---|---|---|")
    variants = [(" Adam 400 + LBFGS 100 (default)", prior, {}),
                (" Adam 400 only", prior, {"lbfgs_iters": 0}),
                (" LBFGS 300 only", prior, {"iters": 0, "lbfgs_iters": 300}),
                (" no shape solves", prior, {"shape_solves": ()}),
                (" single Gaussian prior", build_pose_prior(num_components=1), {})]
    for label, pr, kw in variants:
        rows, _ = fit_rows(bm, tp, pr, bodies, np.random.default_rng(args.seed + 1), label=label, **kw)
        print("\n".join(rows), flush=True)
    held = torch.as_tensor(sample_poses(5000, np.random.default_rng(99)), dtype=torch.float32)
    for k in (1, 8):
        pr = prior if k == 8 else build_pose_prior(num_components=1)
        nll = pr.nll(held)
        print(f"\nheld-out pose NLL, {k} component(s): {float(nll.mean()):.2f} nats", end="")
    print("\n\n| micro-benchmark | time |")
    print("|---|---|")
    print("\n".join(micro(bm, tp)))


if __name__ == "__main__":
    main()
