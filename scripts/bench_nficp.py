"""NF-ICP variants on validation scans: template-point error after descent, and the time NF-ICP takes.

    .venv/bin/python scripts/bench_nficp.py [--scans 6] [--threads 1]

Validation scans use their own seed (not the evaluation seed of `nficp evaluate`), so choosing the default
here does not tune on the test set.
"""

import argparse
import time

import numpy as np
import torch

from model.nficp import NFICPResult, encode_scan, nficp_refine
from model.pipeline import RegistrationOptions, load_engine, stage_descent
from model.scan_io import normalize
from model.synthetic import ScanOptions, make_bodies, make_scan

VALIDATION_SEED = 777
VARIANTS = [  # (label, steps, lr, tune, queries)
    ("backbone only", 0, 0.0, "decoder", 0),
    ("20 steps, lr 1e-5, decoder", 20, 1e-5, "decoder", 500),
    ("20 steps, lr 1e-4, decoder (default)", 20, 1e-4, "decoder", 500),
    ("20 steps, lr 3e-4, decoder", 20, 3e-4, "decoder", 500),
    ("20 steps, lr 1e-4, decoder, 2000 queries", 20, 1e-4, "decoder", 2000),
    ("20 steps, lr 1e-4, all weights", 20, 1e-4, "all", 500),
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    engine = load_engine(device="cpu")
    net, tpl = engine.checkpoint.network, engine.checkpoint.template
    rng = np.random.default_rng(VALIDATION_SEED)
    kinds = [ScanOptions(num_points=8000, noise=0.002), ScanOptions(num_points=6000, partial=True),
             ScanOptions(num_points=6000, clutter=0.2)]
    scans = []
    for i, body in enumerate(make_bodies(engine.body_model, args.scans, rng, split="eval")):
        scans.append((body, make_scan(body, kinds[i % len(kinds)], rng)))
    opts = RegistrationOptions()
    print(f"checkpoint {engine.checkpoint_id}, {args.scans} validation scans (clean/partial/cluttered), "
          f"torch threads {args.threads}\n")
    print("| variant | template error (cm) | NF-ICP time (s) |\n| --- | --- | --- |")
    for label, steps, lr, tune, queries in VARIANTS:
        errs, secs = [], []
        for body, scan in scans:
            pts, norm = normalize(scan.points)
            t0 = time.perf_counter()
            if steps == 0:
                refined = NFICPResult(network=net, feats=encode_scan(net, pts))
            else:
                refined = nficp_refine(net, pts, steps=steps, lr=lr, tune=tune, num_queries=queries)
            secs.append(time.perf_counter() - t0)
            descent = stage_descent(engine, refined, pts, opts)[0][1]
            errs.append(np.linalg.norm(norm.normalized_to_metres(descent.points) - body.vertices[tpl.indices],
                                       axis=1).mean() * 100)
        print(f"| {label} | {np.mean(errs):.2f} | {np.mean(secs):.2f} |")


if __name__ == "__main__":
    main()
