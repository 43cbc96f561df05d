"""Helpers of the service tests: scans, subprocesses (worker, API), an isolated service environment."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis

ROOT = Path(__file__).resolve().parents[2]


def _pipeline_error() -> str | None:
    try:
        import model.pipeline  # noqa: F401
    except Exception as e:  # not landed yet, or broken: say which
        return f"model.pipeline cannot be imported ({e.__class__.__name__}: {e})"
    return None


PIPELINE_ERROR = _pipeline_error()
needs_pipeline = pytest.mark.skipif(PIPELINE_ERROR is not None, reason=f"needs the engine: {PIPELINE_ERROR}")


# --- scans ----------------------------------------------------------------------------------------------
def ply_bytes(points: np.ndarray, binary: bool = True) -> bytes:
    pts = np.asarray(points, dtype=np.float32)
    fmt = "binary_little_endian" if binary else "ascii"
    head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(pts)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    if binary:
        return head + pts.tobytes()
    return head + "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()


def blob_points(n: int = 3000, seed: int = 0) -> np.ndarray:
    """A person-sized point cloud (an ellipsoid 1.7 m tall): enough for the validator."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * np.array([0.25, 0.85, 0.15]) + np.array([0.0, 0.85, 0.0])


_BODY_CACHE: dict = {}


def require_shipped_checkpoint() -> None:
    """The end-to-end tests run the real engine with the checkpoint the repository ships (the worker's
    default, ``NFICP_CHECKPOINT`` unset): no stand-in network."""
    from model.checkpoint import DEFAULT_CHECKPOINT

    assert DEFAULT_CHECKPOINT.exists(), (
        f"{DEFAULT_CHECKPOINT} is missing: it is produced by `nficp train` (model/checkpoints/MODEL_CARD.md)")


def body_scan_bytes(seed: int = 0, n_points: int = 4000) -> bytes:
    """A synthetic human scan from the project's body model (the engine's own synthetic data)."""
    if seed not in _BODY_CACHE:
        from model.body_model import load_body_model  # type: ignore
        from model.synthetic import ScanOptions, make_bodies, make_scan

        rng = np.random.default_rng(seed)
        bm = load_body_model()
        body = make_bodies(bm, 1, rng, split="test")[0]
        scan = make_scan(body, ScanOptions(num_points=n_points), rng)
        _BODY_CACHE[seed] = ply_bytes(scan.points)
    return _BODY_CACHE[seed]


# --- processes --------------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child in its own process group, so a test can SIGKILL it with all its children."""

    def __init__(self, args: list[str], env: dict, log: Path):
        self.log = log
        self.fh = open(log, "ab")
        self.p = subprocess.Popen(args, env=env, cwd=ROOT, stdout=self.fh, stderr=subprocess.STDOUT,
                                  start_new_session=True)

    def alive(self) -> bool:
        return self.p.poll() is None

    def kill(self, sig=signal.SIGKILL) -> None:
        if self.alive():
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass
        try:
            self.p.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait(10)
        self.fh.close()

    def stop(self) -> None:
        self.kill(signal.SIGTERM)

    def tail(self, n: int = 4000) -> str:
        try:
            return self.log.read_bytes()[-n:].decode("utf-8", "replace")
        except OSError:
            return ""


class Env:
    """One isolated service: Redis URL, key prefix, queue and data dir shared by its API and workers."""

    def __init__(self, redis_url: str, base: Path, **overrides: str):
        self.prefix = "t" + uuid.uuid4().hex[:10]
        self.data_dir = base / self.prefix
        self.data_dir.mkdir(parents=True)
        self.vars = {
            "NFICP_BROKER_URL": redis_url, "NFICP_DATA_DIR": str(self.data_dir), "NFICP_KEY_PREFIX": self.prefix,
            "NFICP_QUEUE": self.prefix, "NFICP_LOG_LEVEL": "INFO", "NFICP_HEARTBEAT_SECONDS": "1",
            "NFICP_READINESS_CACHE_SECONDS": "0.5", "NFICP_DEVICE": "cpu",
        }
        self.vars.update({k: str(v) for k, v in overrides.items()})
        self.procs: list[Proc] = []

    def settings(self, **kw):
        from jobstore.settings import Settings

        fields = {k[len("NFICP_"):].lower(): v for k, v in self.vars.items() if k != "NFICP_BROKER_URL"}
        fields["broker_url"] = self.vars["NFICP_BROKER_URL"]
        fields.update(kw)
        return Settings(**fields)

    def env(self) -> dict:
        e = {k: v for k, v in os.environ.items() if not k.startswith("NFICP_") and k != "REDIS_URL"}
        e.update(self.vars)
        e["PYTHONUNBUFFERED"] = "1"
        e.setdefault("OMP_NUM_THREADS", "1")
        return e

    def start_worker(self, concurrency: int = 1) -> Proc:
        code = f"from nficp.serve import worker_main; raise SystemExit(worker_main({concurrency}))"
        p = Proc([sys.executable, "-c", code], self.env(), self.data_dir / f"worker-{len(self.procs)}.log")
        self.procs.append(p)
        return p

    def start_api(self, port: int | None = None) -> tuple[Proc, str]:
        port = port or free_port()
        p = Proc([sys.executable, "-m", "uvicorn", "service.main:app", "--host", "127.0.0.1", "--port", str(port),
                  "--log-level", "warning"], self.env(), self.data_dir / f"api-{len(self.procs)}.log")
        self.procs.append(p)
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if not p.alive():
                raise RuntimeError("API died:\n" + p.tail())
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    return p, url
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("API did not start:\n" + p.tail())

    def redis(self) -> redis.Redis:
        return redis.Redis.from_url(self.vars["NFICP_BROKER_URL"], decode_responses=True)

    def wait_worker_ready(self, worker: Proc, timeout_s: float = 300.0, n: int = 1) -> None:
        """Until ``n`` worker processes report the engine loaded (their heartbeat, as /readyz reads it)."""
        from jobstore import Telemetry

        tel = Telemetry(self.redis(), self.prefix)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not worker.alive():
                raise RuntimeError("worker died:\n" + worker.tail())
            live = tel.live_workers()
            errs = [w["error"] for w in live if w.get("error")]
            if errs:
                raise RuntimeError(f"engine failed to load: {errs[0]}\n" + worker.tail())
            if sum(1 for w in live if w.get("model_loaded")) >= n:
                return
            time.sleep(0.25)
        raise RuntimeError("worker not ready in time:\n" + worker.tail())

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()
        self.procs.clear()
        r = self.redis()
        keys = list(r.scan_iter(match=f"{self.prefix}:*", count=1000))
        for i in range(0, len(keys), 500):
            r.delete(*keys[i:i + 500])




def error_of(resp) -> dict:
    body = resp.json()
    assert set(body) == {"error"}, body
    assert set(body["error"]) == {"code", "message"}, body
    return body["error"]


def wait_status(get, job_id: str, statuses, timeout_s: float = 240.0) -> dict:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = get(f"/v1/jobs/{job_id}").json()
        if last["status"] in statuses:
            return last
        time.sleep(0.25)
    raise AssertionError(f"job {job_id} not in {statuses} after {timeout_s} s: {json.dumps(last)[:2000]}")
