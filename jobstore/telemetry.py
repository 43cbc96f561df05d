"""Counters the API's /metrics reads, kept in Redis so every API replica and every worker feed one view.

Stage durations are a fixed-bucket histogram (one hash per stage); upload bytes one counter; workers
announce themselves with a heartbeat key that expires, which /readyz reads.
"""

from __future__ import annotations

import json
import os
import socket
import time

import redis

STAGE_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0)


class Telemetry:
    def __init__(self, client: redis.Redis, prefix: str = "nficp"):
        self.r = client
        self.prefix = prefix

    def k(self, *parts: str) -> str:
        return ":".join((self.prefix, *parts))

    # --- stage durations -----------------------------------------------------------------------------
    def observe_stage(self, stage: str, seconds: float) -> None:
        key = self.k("stage", stage)
        pipe = self.r.pipeline(transaction=False)
        for b in STAGE_BUCKETS:
            if seconds <= b:
                pipe.hincrby(key, f"le:{b}", 1)
        pipe.hincrby(key, "count", 1)
        pipe.hincrbyfloat(key, "sum", float(seconds))
        pipe.sadd(self.k("stages"), stage)
        pipe.execute()

    def stage_histograms(self) -> dict[str, dict[str, float]]:
        stages = sorted(self.r.smembers(self.k("stages")))
        pipe = self.r.pipeline(transaction=False)
        for s in stages:
            pipe.hgetall(self.k("stage", s))
        return {s: {k: float(v) for k, v in h.items()} for s, h in zip(stages, pipe.execute())}

    # --- uploads -------------------------------------------------------------------------------------
    def add_upload_bytes(self, n: int, pipe=None) -> None:
        """Count accepted upload bytes (``pipe``: queue the command on the caller's pipeline)."""
        (pipe or self.r).incrby(self.k("upload_bytes"), int(n))

    def upload_bytes(self) -> int:
        return int(self.r.get(self.k("upload_bytes")) or 0)

    # --- worker heartbeats ---------------------------------------------------------------------------
    def heartbeat(self, info: dict, ttl_s: float) -> None:
        name = f"{socket.gethostname()}:{os.getpid()}"
        self.r.set(self.k("worker", name), json.dumps({**info, "name": name, "at": time.time()}),
                   px=int(ttl_s * 1000))

    def live_workers(self) -> list[dict]:
        keys = list(self.r.scan_iter(match=self.k("worker", "*"), count=200))
        if not keys:
            return []
        return [json.loads(v) for v in self.r.mget(keys) if v]
