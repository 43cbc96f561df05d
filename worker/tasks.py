"""The two tasks, by name: ``nficp.register`` and ``nficp.correspond``. Both take a job id only; the
job record (Redis) and its folder (data dir) hold everything else.

Idempotent: a finished (or canceled, or deleted) job is not run again, whichever delivery brings it,
and a delivery of a job that a live run holds is dropped. Every run that starts counts an attempt, so a
scan that kills its worker every time ends as failed with ``too_many_attempts`` instead of being
re-delivered forever. A run holds a short lease, renewed by a thread while it runs; when its process
dies the lease lapses and the reaper (``worker.guard``) requeues or fails the job. A worker without an
engine takes no job: the message goes back to the queue and the worker stops consuming.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import threading
import time
from pathlib import Path

import redis
from celery import current_app, shared_task
from celery.exceptions import Reject, SoftTimeLimitExceeded

from jobstore import (CANCELED, FAILED, KIND_CORRESPONDENCE, KIND_REGISTER, RUNNING, SUCCEEDED, ArtifactStore,
                      JobStore, Telemetry)
from jobstore import callbacks
from jobstore.leases import lapse_messages
from jobstore.logs import configure_logging
from jobstore.queue import CORRESPOND_TASK, REGISTER_TASK

from . import engine as engine_mod
from .errors import public_error
from .progress import JobCanceled, ProgressReporter, RunLost

log = logging.getLogger("nficp.worker")

_proc: dict = {}


def _settings():
    return current_app.conf.nficp_settings


def _ctx():
    """Per-process clients (created after fork: connections must not be shared with the parent)."""
    if _proc.get("pid") != os.getpid():
        s = _settings()
        configure_logging(s.log_level)
        client = redis.Redis.from_url(s.redis_url, decode_responses=True, health_check_interval=30,
                                      socket_timeout=10)
        _proc.update(pid=os.getpid(), settings=s, redis=client, store=JobStore(client, s.key_prefix),
                     artifacts=ArtifactStore(s.data_dir), telemetry=Telemetry(client, s.key_prefix))
    return _proc


engine_mod.install_signals(lambda: (_ctx()["settings"], _ctx()["redis"]))


class LeaseKeeper:
    """Renews a run's lease every third of ``lease_s`` in a thread while the run goes on; on exit stops
    and releases it. A run whose process dies stops renewing, and the reaper takes the job back."""

    def __init__(self, store: JobStore, job_id: str, token: str, lease_s: float):
        self.store, self.job_id, self.token, self.lease_s = store, job_id, token, lease_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._renew, name="lease", daemon=True)

    def _renew(self) -> None:
        while not self._stop.wait(self.lease_s / 3):
            try:
                if not self.store.renew_lease(self.job_id, self.token, self.lease_s):
                    return  # no longer ours: the run notices at its next stage
            except redis.RedisError:  # a blip: the lease still has two thirds of its time
                log.warning("lease renewal failed", extra={"job_id": self.job_id}, exc_info=True)

    def __enter__(self) -> "LeaseKeeper":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)
        try:
            self.store.release_lease(self.job_id, self.token)
        except redis.RedisError:  # it lapses by itself
            log.warning("lease release failed", extra={"job_id": self.job_id}, exc_info=True)


def _retrying(fn, *args, budget_s: float, **kwargs):
    """``fn(*args, **kwargs)``, tried again on a Redis connection blip for up to ``budget_s``."""
    deadline, delay = time.monotonic() + budget_s, 0.1
    while True:
        try:
            return fn(*args, **kwargs)
        except (redis.ConnectionError, redis.TimeoutError):
            if time.monotonic() + delay > deadline:
                raise
            log.warning("Redis unreachable; retrying in %.1f s", delay)
            time.sleep(delay)
            delay = min(2 * delay, 2.0)


def _fail(s, store: JobStore, job_id: str, run: str, code: str, message: str) -> None:
    """Mark the job failed with a public code and message (retried over a Redis blip; should Redis stay
    away longer, the lease lapses and the reaper takes the job back)."""
    moved = _retrying(store.transition, job_id, FAILED, allowed_from=(RUNNING,), run=run,
                      budget_s=s.lease_seconds, finished_at=time.time(), error={"code": code, "message": message})
    if moved == 1:
        log.warning("job failed: %s", message, extra={"job_id": job_id, "code": code})
        callbacks.job_ended(store, s, job_id)


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def run_job(job_id: str, kind: str) -> str:
    ctx = _ctx()
    s, store = ctx["settings"], ctx["store"]
    job = store.get(job_id)
    if job is None:
        log.info("no record (deleted?): skipping", extra={"job_id": job_id})
        return "missing"
    if job.terminal:
        # Re-delivery of a job that already finished (or was canceled): nothing to do.
        return job.status
    try:
        eng = engine_mod.get_engine(s, ctx["redis"], min(s.engine_load_timeout, s.task_soft_time_limit * 0.9))
    except (engine_mod.EngineUnavailable, SoftTimeLimitExceeded):
        # Not this worker's job to fail: hand the message back once the worker stopped consuming.
        engine_mod.wait_consumer_stopped(10.0)
        log.warning("no engine here: job handed back to the queue", extra={"job_id": job_id})
        raise Reject("engine unavailable", requeue=True)

    token = secrets.token_hex(8)
    verdict, detail = store.start_run(job_id, token, lease_s=s.lease_seconds, max_attempts=s.max_attempts,
                                      time_limit_s=s.task_soft_time_limit, worker=_worker_name(),
                                      messages=lapse_messages(s))
    if verdict == "busy":
        # A live run holds the job; should it die, the reaper requeues the job (and sends a message).
        log.info("duplicate delivery of a running job: dropped", extra={"job_id": job_id})
        return "duplicate"
    if verdict == "failed":
        log.warning("job failed before its run", extra={"job_id": job_id, "code": detail})
        callbacks.job_ended(store, s, job_id)
        return FAILED
    if verdict != "started":
        return verdict
    attempt = int(detail)
    log.info("job started", extra={"job_id": job_id, "attempt": attempt})
    with LeaseKeeper(store, job_id, token, s.lease_seconds):
        return _execute(ctx, job, eng, token, kind, time.time(), attempt)


def _execute(ctx, job, eng, token: str, kind: str, started: float, attempt: int) -> str:
    s, store, artifacts = ctx["settings"], ctx["store"], ctx["artifacts"]
    reporter = ProgressReporter(store, ctx["telemetry"], job.id, run=token, attempt=attempt)
    work: Path | None = None
    try:
        from model.pipeline import correspond_files, register_file

        work = artifacts.work_dir(job.id, token)
        if kind == KIND_REGISTER:
            scan = artifacts.scan_path(job.id, job.inputs[0]["file_type"])
            result = register_file(eng, scan, work, options=dict(job.options), progress=reporter)
        else:
            by_slot = {i["slot"]: i for i in job.inputs}
            a = artifacts.scan_path(job.id, by_slot["scan_a"]["file_type"], slot="scan_a")
            b = artifacts.scan_path(job.id, by_slot["scan_b"]["file_type"], slot="scan_b")
            result = correspond_files(eng, a, b, work, options=dict(job.options), progress=reporter)
            if not (work / "result.json").exists():
                import json

                (work / "result.json").write_text(json.dumps(result, default=str))
        reporter.finish()
        reporter.check()  # canceled while we ran: leave no files behind; lost: leave them be
        artifacts.publish(job.id, work)
        now = time.time()
        summary = {k: result.get(k) for k in ("body_model", "checkpoint_id", "metrics") if isinstance(result, dict)
                   and k in result}
        moved = _retrying(
            store.transition, job.id, SUCCEEDED, allowed_from=(RUNNING,), run=token, budget_s=s.lease_seconds,
            finished_at=now, error=None, result=summary,
            checkpoint_id=getattr(eng, "checkpoint_id", None) or result.get("checkpoint_id"),
            timings={"queued_s": round(started - job.created_at, 3), "run_s": round(now - started, 3),
                     "total_s": round(now - job.created_at, 3)},
            progress=reporter.snapshot(fraction=1.0))
        if moved != 1:
            reporter.check()
            raise RunLost()
        log.info("job succeeded", extra={"job_id": job.id, "duration_ms": round((now - started) * 1000)})
        callbacks.job_ended(store, s, job.id)
        return SUCCEEDED
    except JobCanceled:
        artifacts.delete(job.id)
        log.info("job canceled while running", extra={"job_id": job.id})
        return CANCELED
    except RunLost:
        log.warning("run lost its job (requeued or taken over after its lease lapsed): stopped",
                    extra={"job_id": job.id})
        return "lost"
    except SoftTimeLimitExceeded:
        _fail(s, store, job.id, token, "timeout", lapse_messages(s)["timeout"])
        return FAILED
    except Exception as e:
        code, message = public_error(e)
        if code == "internal_error":
            log.exception("unexpected error", extra={"job_id": job.id})
        else:
            log.info("scan refused by the engine: %s", e, extra={"job_id": job.id, "code": code})
        _fail(s, store, job.id, token, code, message)
        return FAILED
    finally:
        if work is not None and work.exists():
            import shutil

            shutil.rmtree(work, ignore_errors=True)


def _task(job_id: str, kind: str) -> str:
    try:
        return run_job(job_id, kind)
    except redis.RedisError:
        # The job store blinked outside a run (or longer than a run could wait): hand the message back
        # rather than let Celery acknowledge it with the job still queued. A run it interrupted is taken
        # back by the reaper once its lease lapses.
        log.warning("Redis unreachable: job handed back to the queue", extra={"job_id": job_id}, exc_info=True)
        time.sleep(1.0)
        raise Reject("job store unreachable", requeue=True)


@shared_task(name=REGISTER_TASK, acks_late=True)
def register(job_id: str) -> str:
    return _task(job_id, KIND_REGISTER)


@shared_task(name=CORRESPOND_TASK, acks_late=True)
def correspond(job_id: str) -> str:
    return _task(job_id, KIND_CORRESPONDENCE)
