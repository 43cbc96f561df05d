"""Load test of the registration service (plain httpx + asyncio).

Two modes:

  submit      N concurrent clients (default 20) each upload R scans of ~5 MB (a generated binary PLY point
              cloud) to POST /v1/jobs; reports submit latency p50/p90/p99/max and failed requests.
  throughput  submit J small jobs, wait for all of them, report jobs per minute per worker (the worker
              count is read from /readyz).

  python scripts/load_test.py submit --url http://127.0.0.1:8000 --clients 20 --requests 5 --mb 5
  python scripts/load_test.py throughput --url http://127.0.0.1:8000 --jobs 8 --scan examples/scan.ply

Only talks to the URL given (keep it on this machine). Jobs it creates are deleted at the end
unless --keep. Exit code 1 if any request failed or a latency target (--p99-ms) was missed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import time
from pathlib import Path

import httpx
import numpy as np


def make_ply(mb: float, seed: int = 0) -> bytes:
    """A binary PLY point cloud of about ``mb`` megabytes (12 bytes a point): a person-sized ellipsoid."""
    n = int(mb * 1_000_000 / 12)
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts = (v * np.array([0.25, 0.85, 0.15]) + np.array([0.0, 0.85, 0.0])).astype("<f4")
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    return head + pts.tobytes()


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, int(round(p / 100 * len(xs) + 0.5)) - 1))
    return xs[k]


async def submit_mode(args) -> int:
    data = make_ply(args.mb)
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    lat: list[float] = []
    failures: list[str] = []
    ids: list[str] = []
    limits = httpx.Limits(max_connections=args.clients, max_keepalive_connections=args.clients)
    async with httpx.AsyncClient(base_url=args.url, timeout=120, limits=limits, headers=headers) as client:
        await client.get("/healthz")  # connection warm-up is not part of the measurement

        async def one_client(c: int) -> None:
            for i in range(args.requests):
                t0 = time.perf_counter()
                try:
                    r = await client.post("/v1/jobs", files={"scan": (f"load-{c}-{i}.ply", data)},
                                          data={"options": json.dumps({"refinement": "none"})})
                    dt = time.perf_counter() - t0
                    if r.status_code == 202:
                        lat.append(dt)
                        ids.append(r.json()["id"])
                    else:
                        failures.append(f"{r.status_code} {r.text[:200]}")
                except httpx.HTTPError as e:
                    failures.append(f"{e.__class__.__name__}: {e}")

        t0 = time.perf_counter()
        await asyncio.gather(*(one_client(c) for c in range(args.clients)))
        wall = time.perf_counter() - t0
        if not args.keep:
            for j in ids:
                await client.delete(f"/v1/jobs/{j}")
    out = {
        "mode": "submit", "clients": args.clients, "requests": args.clients * args.requests,
        "scan_bytes": len(data), "ok": len(lat), "failed": len(failures),
        "p50_ms": round(1000 * pct(lat, 50), 1), "p90_ms": round(1000 * pct(lat, 90), 1),
        "p99_ms": round(1000 * pct(lat, 99), 1), "max_ms": round(1000 * max(lat), 1) if lat else None,
        "mean_ms": round(1000 * statistics.fmean(lat), 1) if lat else None,
        "wall_s": round(wall, 2), "upload_MB_per_s": round(len(lat) * len(data) / 1e6 / wall, 1),
    }
    print(json.dumps(out, indent=2))
    for f in failures[:5]:
        print("failure:", f, file=sys.stderr)
    return 1 if failures or (args.p99_ms and out["p99_ms"] > args.p99_ms) else 0


async def throughput_mode(args) -> int:
    data = Path(args.scan).read_bytes()
    name = Path(args.scan).name
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    async with httpx.AsyncClient(base_url=args.url, timeout=60, headers=headers) as client:
        ready = (await client.get("/readyz")).json()
        workers = int(ready.get("workers") or 0)
        if not workers:
            print("no worker with the engine loaded: start one (nficp worker)", file=sys.stderr)
            return 1
        t0 = time.perf_counter()
        ids = []
        for i in range(args.jobs):
            r = await client.post("/v1/jobs", files={"scan": (name, data)}, data={"options": args.options})
            r.raise_for_status()
            ids.append(r.json()["id"])
        pending, runs, failed = set(ids), [], 0
        deadline = t0 + args.timeout
        while pending and time.perf_counter() < deadline:
            for j in list(pending):
                job = (await client.get(f"/v1/jobs/{j}")).json()
                if job["status"] in ("succeeded", "failed", "canceled"):
                    pending.discard(j)
                    failed += job["status"] != "succeeded"
                    runs.append(job.get("timings", {}).get("run_s"))
            await asyncio.sleep(0.5)
        wall = time.perf_counter() - t0
        if not args.keep:
            for j in ids:
                await client.delete(f"/v1/jobs/{j}")
    done = len(ids) - len(pending)
    runs = [r for r in runs if r]
    out = {"mode": "throughput", "workers": workers, "jobs": len(ids), "finished": done, "failed": failed,
           "wall_s": round(wall, 1), "jobs_per_minute": round(60 * done / wall, 2),
           "jobs_per_minute_per_worker": round(60 * done / wall / workers, 2),
           "median_run_s": round(statistics.median(runs), 2) if runs else None, "options": json.loads(args.options)}
    print(json.dumps(out, indent=2))
    return 1 if pending or failed else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=["submit", "throughput"])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--api-key", default=None)
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--requests", type=int, default=5, help="uploads per client (submit mode)")
    p.add_argument("--mb", type=float, default=5.0, help="size of each generated scan (submit mode)")
    p.add_argument("--p99-ms", type=float, default=100.0, help="fail if p99 exceeds this (0: no target)")
    p.add_argument("--jobs", type=int, default=8, help="jobs to run (throughput mode)")
    p.add_argument("--scan", default="examples/scan.ply", help="scan to register (throughput mode)")
    p.add_argument("--options", default=json.dumps({"refinement": "chamfer"}), help="job options JSON")
    p.add_argument("--timeout", type=float, default=1800)
    p.add_argument("--keep", action="store_true", help="do not delete the jobs created")
    args = p.parse_args(argv)
    return asyncio.run(submit_mode(args) if args.mode == "submit" else throughput_mode(args))


if __name__ == "__main__":
    raise SystemExit(main())
