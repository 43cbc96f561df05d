"""What one API process holds: settings, the job store, artifact storage, telemetry and the producer."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import redis
from celery import Celery

from jobstore import ArtifactStore, JobStore, Settings, Telemetry
from jobstore.callbacks import deliver_due
from jobstore.leases import reap
from jobstore.queue import make_producer


def split_workers(live: list[dict]) -> tuple[list[dict], list[dict]]:
    """Among live worker heartbeats: (the processes with the engine loaded, those whose engine failed to
    load and whose worker stopped taking jobs)."""
    return ([w for w in live if w.get("model_loaded") and not w.get("error")],
            [w for w in live if w.get("error")])


@dataclass
class ServiceState:
    settings: Settings
    redis: redis.Redis
    store: JobStore
    artifacts: ArtifactStore
    telemetry: Telemetry
    producer: Celery
    _ready_cache: tuple[float, dict] | None = field(default=None, repr=False)

    @classmethod
    def build(cls, settings: Settings) -> "ServiceState":
        r = redis.Redis.from_url(settings.redis_url, decode_responses=True, socket_connect_timeout=2,
                                 socket_timeout=5, health_check_interval=30)
        return cls(settings=settings, redis=r, store=JobStore(r, settings.key_prefix),
                   artifacts=ArtifactStore(settings.data_dir), telemetry=Telemetry(r, settings.key_prefix),
                   producer=make_producer(settings))

    def reap_lapsed(self) -> dict[str, str]:
        """Requeue or fail the running jobs whose run died (lapsed lease), as every worker does too: with
        no worker left, their jobs still leave ``running``."""
        return reap(self.store, self.producer, self.settings)

    def deliver_callbacks(self) -> dict[str, str]:
        """Send the callbacks of jobs that ended (canceled here, failed by a reaper, or whose worker's
        own try failed and is due again)."""
        return deliver_due(self.store, self.settings)

    def readiness(self) -> dict:
        """Broker reachable and a worker with the engine loaded heard from lately; cached for a few
        seconds so a probe storm does not become a Redis storm. Worker processes that could not load
        their engine (their worker stopped taking jobs) are named in ``detail``."""
        now = time.monotonic()
        if self._ready_cache and now - self._ready_cache[0] < self.settings.readiness_cache_seconds:
            return self._ready_cache[1]
        out = {"ready": False, "broker": False, "workers": 0, "checkpoints": [], "detail": None}
        try:
            out["broker"] = bool(self.redis.ping())
            workers, failed = split_workers(self.telemetry.live_workers())
            out["workers"] = len(workers)
            out["checkpoints"] = sorted({str(w.get("checkpoint_id")) for w in workers})
            out["ready"] = out["workers"] > 0
            notes = [] if out["ready"] else ["no worker with the engine loaded has answered yet"]
            if failed:
                notes.append(f"{len(failed)} worker process(es) could not load the engine and stopped taking "
                             f"jobs ({'; '.join(sorted({str(w['error']) for w in failed}))}): see their logs")
            out["detail"] = "; ".join(notes) or None
        except redis.RedisError as e:
            out["detail"] = f"broker unreachable: {e.__class__.__name__}"
        self._ready_cache = (now, out)
        return out
