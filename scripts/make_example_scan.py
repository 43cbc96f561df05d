"""Write examples/scan.ply: a held-out synthetic scan (identity, pose and yaw never seen in training).

    .venv/bin/python scripts/make_example_scan.py
"""

from pathlib import Path

import numpy as np

from model.body_model import load_body_model
from model.scan_io import save_ply
from model.synthetic import ScanOptions, make_bodies, make_scan

ROOT = Path(__file__).resolve().parents[1]

if __name__ == "__main__":
    rng = np.random.default_rng(2026)
    body = make_bodies(load_body_model(), 1, rng, split="eval")[0]
    scan = make_scan(body, ScanOptions(num_points=10000, noise=0.002), rng)
    out = ROOT / "examples" / "scan.ply"
    out.parent.mkdir(exist_ok=True)
    save_ply(out, scan.points)
    np.savez_compressed(ROOT / "examples" / "scan_truth.npz", vertices=body.vertices.astype(np.float32),
                        vertex_of_point=scan.vertex_of_point.astype(np.int32), betas=body.betas,
                        body_pose=body.body_pose, global_orient=body.global_orient)
    print(f"wrote {out} ({len(scan.points)} points) and its ground truth")
