"""A scan of millions of points against a usual one: wall time and peak memory of `register_file`.

    NFICP_THREADS=1 .venv/bin/python scripts/bench_large_scan.py [--sizes 50000,3000000] [--out runs/bench_large]

For each size it writes one synthetic held-out body as a binary PLY point cloud (2 mm noise), then registers
it in a fresh process (engine load excluded from the time, included in the memory) and prints a markdown
table: seconds per stage, total, peak resident memory (VmHWM) and what it was after the engine loaded,
and checks that every input point got a correspondence. Scans above the service's default point cap
(NFICP_MAX_POINTS, 2,000,000) are loaded with the cap raised, as an operator would raise it.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("load", "normalize", "resample", "orient", "nficp", "fit", "refine", "correspond", "write")


def _peak_mb() -> float:
    """This process's peak resident memory (VmHWM: unlike ru_maxrss it starts afresh at exec, so a child
    does not report the parent's peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_scan_file(path: Path, num_points: int, seed: int = 3) -> None:
    from model.body_model import load_body_model
    from model.scan_io import save_ply
    from model.synthetic import ScanOptions, make_bodies, make_scan

    rng = np.random.default_rng(seed)
    body = make_bodies(load_body_model(), 1, rng, split="eval")[0]
    save_ply(path, make_scan(body, ScanOptions(num_points=num_points, noise=0.002), rng).points)


def run_one(scan: Path, out: Path) -> dict:
    """In this process: load the engine, register ``scan``, report times and memory (JSON on stdout)."""
    from model.options import ScanLimits
    from model.pipeline import load_engine
    from model.outputs import register_file

    engine = load_engine(device="cpu")
    engine_mb = _peak_mb()
    t0 = time.perf_counter()
    doc = register_file(engine, scan, out, {"refinement": "chamfer"}, limits=ScanLimits(max_points=10_000_000))
    wall = time.perf_counter() - t0
    with np.load(out / "correspondences.npz") as corr:
        s2t = corr["scan_to_template"]
    return {"points": doc["input"]["num_points"], "wall_s": round(wall, 2), "timings_s": doc["timings_s"],
            "peak_mb": round(_peak_mb(), 1), "engine_mb": round(engine_mb, 1),
            "corresponded": int(len(s2t)), "labelled_clutter": float((s2t < 0).mean()),
            "quality": doc["metrics"]["quality"], "working_points": doc["metrics"]["working_points"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="50000,3000000")
    ap.add_argument("--out", default="runs/bench_large")
    ap.add_argument("--one", nargs=2, metavar=("SCAN", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(run_one(Path(args.one[0]), Path(args.one[1]))))
        return
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for size in map(int, args.sizes.split(",")):
        scan = root / f"scan_{size}.ply"
        if not scan.exists():
            make_scan_file(scan, size)
        child = subprocess.run([sys.executable, __file__, "--one", str(scan), str(root / f"out_{size}")],
                               capture_output=True, text=True, cwd=ROOT)
        if child.returncode != 0:
            sys.exit(child.stderr)
        row = json.loads(child.stdout.strip().splitlines()[-1])
        assert row["corresponded"] == row["points"], row  # every input point has its correspondence entry
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    print("| points | file MB | " + " | ".join(STAGES) + " | total s | peak RSS MB (engine alone) | "
          "scan within 2 cm |")
    print("| --- " * (len(STAGES) + 5) + "|")
    for row in rows:
        mb = (root / f"scan_{row['points']}.ply").stat().st_size / 1e6
        t = row["timings_s"]
        print(f"| {row['points']:,} | {mb:.0f} | " + " | ".join(f"{t.get(s, 0.0):.2f}" for s in STAGES)
              + f" | {t['total']:.1f} | {row['peak_mb']:.0f} ({row['engine_mb']:.0f}) | "
              f"{row['quality']['scan_within_2cm']:.3f} |")
    if len(rows) >= 2:
        print(f"\n{rows[-1]['points']:,} vs {rows[0]['points']:,} points: "
              f"{rows[-1]['timings_s']['total'] / rows[0]['timings_s']['total']:.2f}x the time, "
              f"{rows[-1]['peak_mb'] / rows[0]['peak_mb']:.2f}x the peak memory")


if __name__ == "__main__":
    main()
