"""The two tasks, by name: ``nficp.register`` and ``nficp.correspond``. Both take a job id only; the
job record (Redis) and its folder (data dir) hold everything else.

Idempotent: a finished (or canceled, or deleted) job is not run again, whichever delivery brings it.
Every delivery that starts a run counts an attempt, so a scan that kills its worker every time ends as
failed with ``too_many_attempts`` instead of being re-delivered forever.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import time
from pathlib import Path

import redis
from celery import current_app, shared_task
from celery.exceptions import SoftTimeLimitExceeded

from jobstore import (CANCELED, FAILED, KIND_CORRESPONDENCE, KIND_REGISTER, QUEUED, RUNNING, SUCCEEDED,
                      ArtifactStore, JobStore, Telemetry)
from jobstore.logs import configure_logging
from jobstore.queue import CORRESPOND_TASK, REGISTER_TASK

from . import engine as engine_mod
from .progress import ProgressReporter, JobCanceled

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


def _fail(store: JobStore, job_id: str, code: str, message: str, **fields) -> None:
    now = time.time()
    store.transition(job_id, FAILED, allowed_from=(QUEUED, RUNNING), finished_at=now,
                     error={"code": code, "message": message[:2000]}, **fields)
    log.warning("job failed: %s", message[:300], extra={"job_id": job_id, "code": code})


def run_job(task, job_id: str, kind: str) -> str:
    ctx = _ctx()
    s, store, artifacts = ctx["settings"], ctx["store"], ctx["artifacts"]
    job = store.get(job_id)
    if job is None:
        log.info("no record (deleted?): skipping", extra={"job_id": job_id})
        return "missing"
    if job.terminal:
        # Re-delivery of a job that already finished (or was canceled): nothing to do.
        return job.status

    token = secrets.token_hex(8)
    # One live run per job: a duplicate delivery while a run is alive comes back later.
    # The lease outlives the hard time limit but expires before Redis re-delivers the message.
    if not store.acquire_lease(job_id, token, ttl_s=(s.task_time_limit + s.visibility_timeout) // 2):
        raise task.retry(countdown=min(60, s.task_time_limit), max_retries=None)
    try:
        attempt = store.incr_attempts(job_id)
        if attempt > s.max_attempts:
            _fail(store, job_id, "too_many_attempts",
                  f"the job was started {attempt - 1} times without finishing (its worker died each time)")
            return FAILED
        now = time.time()
        moved = store.transition(job_id, RUNNING, allowed_from=(QUEUED, RUNNING), started_at=now,
                                 worker=f"{socket.gethostname()}:{os.getpid()}")
        if moved != 1:
            return "skipped"
        log.info("job started", extra={"job_id": job_id, "attempt": attempt})
        return _execute(ctx, job, token, kind, now)
    finally:
        store.release_lease(job_id, token)


def _execute(ctx, job, token: str, kind: str, started: float) -> str:
    s, store, artifacts = ctx["settings"], ctx["store"], ctx["artifacts"]
    reporter = ProgressReporter(store, ctx["telemetry"], job.id)
    work: Path | None = None
    try:
        eng = engine_mod.get_engine(s, ctx["redis"], s.engine_load_timeout)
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
        if store.status(job.id) != RUNNING:  # canceled while we ran: leave no files behind
            artifacts.delete(job.id)
            return CANCELED
        artifacts.publish(job.id, work)
        now = time.time()
        summary = {k: result.get(k) for k in ("body_model", "checkpoint_id", "metrics") if isinstance(result, dict)
                   and k in result}
        moved = store.transition(
            job.id, SUCCEEDED, allowed_from=(RUNNING,), finished_at=now, error=None, result=summary,
            checkpoint_id=getattr(eng, "checkpoint_id", None) or result.get("checkpoint_id"),
            timings={"queued_s": round(started - job.created_at, 3), "run_s": round(now - started, 3),
                     "total_s": round(now - job.created_at, 3)},
            progress=reporter.snapshot(fraction=1.0))
        if moved != 1:
            artifacts.delete(job.id)
            return CANCELED
        log.info("job succeeded", extra={"job_id": job.id, "duration_ms": round((now - started) * 1000)})
        return SUCCEEDED
    except JobCanceled:
        artifacts.delete(job.id)
        log.info("job canceled while running", extra={"job_id": job.id})
        return CANCELED
    except SoftTimeLimitExceeded:
        _fail(store, job.id, "timeout", f"the job ran past {s.task_soft_time_limit} s")
        return FAILED
    except Exception as e:
        from model.errors import ScanError

        if isinstance(e, ScanError):
            _fail(store, job.id, e.code, e.message)
        elif isinstance(e, (TimeoutError, RuntimeError)) and "engine" in str(e):
            _fail(store, job.id, "engine_unavailable", str(e))
        else:
            log.exception("unexpected error", extra={"job_id": job.id})
            _fail(store, job.id, "internal_error", f"{e.__class__.__name__}: {e}")
        return FAILED
    finally:
        if work is not None and work.exists():
            import shutil

            shutil.rmtree(work, ignore_errors=True)


@shared_task(name=REGISTER_TASK, bind=True, acks_late=True)
def register(self, job_id: str) -> str:
    return run_job(self, job_id, KIND_REGISTER)


@shared_task(name=CORRESPOND_TASK, bind=True, acks_late=True)
def correspond(self, job_id: str) -> str:
    return run_job(self, job_id, KIND_CORRESPONDENCE)
