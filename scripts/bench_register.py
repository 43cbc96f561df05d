"""Per-stage wall time of `register` on held-out synthetic scans of several sizes, on this machine.

    .venv/bin/python scripts/bench_register.py [--sizes 7000,20000,50000] [--threads 2]

Prints a markdown table (seconds per stage, mean over --repeats scans per size) and the vertex error.
"""

import argparse
import time

import numpy as np
import torch

from model.pipeline import load_engine, register_scan
from model.scan_io import Scan
from model.synthetic import ScanOptions, make_bodies, make_scan

STAGES = ("normalize", "nficp", "descent", "fit", "refine", "correspond")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="7000,20000,50000")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--refinement", default="chamfer")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    engine = load_engine(device="cpu")
    rng = np.random.default_rng(99)
    print(f"checkpoint {engine.checkpoint_id}, torch threads {args.threads}, refinement {args.refinement}\n")
    print("| points | " + " | ".join(STAGES) + " | total (s) | vertex error (cm) |")
    print("| --- " * (len(STAGES) + 3) + "|")
    for size in map(int, args.sizes.split(",")):
        rows, errs = [], []
        for body in make_bodies(engine.body_model, args.repeats, rng, split="eval"):
            synth = make_scan(body, ScanOptions(num_points=size, noise=0.002), rng)
            t0 = time.perf_counter()
            reg = register_scan(engine, Scan(points=synth.points.astype(np.float64), faces=None, normals=None,
                                             file_type="ply"), {"refinement": args.refinement})
            total = time.perf_counter() - t0
            rows.append([reg.timings_s[s] for s in STAGES] + [total])
            errs.append(np.linalg.norm(reg.vertices - body.vertices, axis=1).mean() * 100)
        m = np.mean(rows, axis=0)
        print(f"| {size} | " + " | ".join(f"{x:.2f}" for x in m) + f" | {np.mean(errs):.2f} |")


if __name__ == "__main__":
    main()
