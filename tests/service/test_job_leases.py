"""No job stays ``running``: real Celery workers on the real Redis, the real engine and checkpoint.

- a pool process SIGKILLed mid-job: its lease lapses, the reaper requeues the job, the replacement
  process finishes it (attempt 2), the job never shows ``running`` much past the lease;
- a job hanging past the hard time limit (deaf to the soft one): ``failed`` with ``timeout``;
- a worker whose checkpoint is garbage: takes no job, says so in /readyz and /metrics, and the job it
  was handed stays queued until a healthy worker runs it.

Hangs are made with ``NFICP_TEST_STALL`` (read only by the worker: a run sleeps at the start of a stage).
"""

from __future__ import annotations

import json
import os
import re
import signal
import time

import pytest

from jobstore import JobStore, Telemetry
from jobstore.queue import queue_depth
from svc_helpers import Env, body_scan_bytes, needs_pipeline, require_shipped_checkpoint

pytestmark = [needs_pipeline, pytest.mark.timeout(300)]

FAST = {"refinement": "none", "nficp_steps": 2}
LEASE = 2.0  # seconds; the reaper runs every LEASE / 3
REAPED_WITHIN = LEASE * 4 / 3 + 3.0  # a dead run's job leaves `running` within this (3 s of slack for the machine)


@pytest.fixture
def service(redis_url, tmp_path_factory):
    require_shipped_checkpoint()
    envs = []

    def make(**overrides):
        env = Env(redis_url, tmp_path_factory.mktemp("lease"), NFICP_LEASE_SECONDS=LEASE, **overrides)
        env.store = JobStore(env.redis(), env.prefix)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


def _submit(client, seed: int = 0) -> str:
    r = client.post("/v1/jobs", files={"scan": ("s.ply", body_scan_bytes(seed))},
                    data={"options": json.dumps(FAST)})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _client(env):
    from fastapi.testclient import TestClient

    from service.main import create_app

    return TestClient(create_app(env.settings()))


def _wait(pred, timeout_s: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def _job_when(env, job_id: str, pred, timeout_s: float, what: str, every: float = 0.1):
    """The job's record once ``pred(job)`` holds."""
    return _wait(lambda: (j := env.store.get(job_id)) is not None and pred(j) and j, timeout_s, what, every)


def _with_ready_worker(service, **overrides):
    env = service(**overrides)
    worker = env.start_worker()
    env.wait_worker_ready(worker)
    return env, worker


def test_a_worker_process_killed_mid_job_is_requeued_within_its_lease(service):
    env, worker = _with_ready_worker(service, NFICP_TEST_STALL="load:120:1", NFICP_TASK_SOFT_TIME_LIMIT=150,
                                     NFICP_TASK_TIME_LIMIT=170, NFICP_VISIBILITY_TIMEOUT=300)
    with _client(env) as client:
        job_id = _submit(client)
        job = _job_when(env, job_id, lambda j: j.status == "running" and j.progress.get("stage") == "load", 60,
                        "job running (stalled at its first stage)")
        child = int(job.worker.rsplit(":", 1)[1])
        assert child != worker.p.pid  # a pool process, not the worker's main process
        os.kill(child, signal.SIGKILL)
        t_kill = time.monotonic()
        # The lease lapses and the job is taken back: queued again, or already run by the new process.
        _job_when(env, job_id, lambda j: j.status != "running" or j.attempts > 1, REAPED_WITHIN,
                  "the killed run's job left `running`")
        t_reaped = time.monotonic() - t_kill
        done = _job_when(env, job_id, lambda j: j.terminal, 150, "job finished", every=0.5)
        assert done.status == "succeeded", (done, worker.tail())
        assert done.attempts == 2 and worker.alive()
        assert client.get(f"/v1/jobs/{job_id}/mesh").status_code == 200
    print(f"killed run taken back after {t_reaped:.1f} s; job done {time.monotonic() - t_kill:.1f} s after the kill")


def test_a_job_hanging_past_the_hard_time_limit_fails_with_timeout(service):
    env, worker = _with_ready_worker(service, NFICP_TEST_STALL="load:600", NFICP_TASK_SOFT_TIME_LIMIT=3,
                                     NFICP_TASK_TIME_LIMIT=5, NFICP_VISIBILITY_TIMEOUT=60)
    with _client(env) as client:
        job_id = _submit(client)
        job = _job_when(env, job_id, lambda j: j.status == "running", 30, "job running")
        done = _job_when(env, job_id, lambda j: j.terminal, 5 + REAPED_WITHIN + 5, "job failed")
        assert done.status == "failed" and done.error["code"] == "timeout", done
        assert "time limit" in done.error["message"] and done.attempts == 1
        assert done.finished_at - job.started_at <= 5 + REAPED_WITHIN
        assert env.store.r.zscore(env.store.k("finished"), job_id) is not None  # expires like any finished job
        assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "failed"
        assert worker.alive()
    assert "Hard time limit" in worker.tail(20000)
    print(f"hung job failed with timeout {done.finished_at - job.started_at:.1f} s after it started (hard limit 5 s)")


def test_a_worker_that_cannot_load_its_engine_takes_no_job_and_says_so(service):
    env = service()
    garbage = env.data_dir / "garbage.pt"
    garbage.write_bytes(b"this is not a checkpoint\n" * 10)
    tel = Telemetry(env.redis(), env.prefix)
    with _client(env) as client:
        job_id = _submit(client)  # queued before any worker: the broken one gets its message first
        env.vars["NFICP_CHECKPOINT"] = str(garbage)
        broken = env.start_worker()
        _wait(lambda: any(w.get("error") for w in tel.live_workers()), 120, "the broken worker's heartbeat")
        r = _wait(lambda: (r := client.get("/readyz")).status_code == 503 and "engine" in (r.json()["detail"] or "")
                  and r, 10, "/readyz says why")
        detail = r.json()["detail"]
        assert "could not load the engine" in detail and str(env.data_dir) not in detail, detail
        metrics = client.get("/metrics").text
        assert re.search(r"^nficp_workers_engine_failed 1(\.0)?$", metrics, re.M), metrics
        assert re.search(r"^nficp_workers_ready 0(\.0)?$", metrics, re.M)
        # The job was handed back: queued, never started, its message in the queue again.
        _wait(lambda: queue_depth(env.redis(), env.settings()) == 1, 30, "the message back in the queue")
        time.sleep(2 * LEASE)
        job = env.store.get(job_id)
        assert job.status == "queued" and job.attempts == 0 and job.error is None, job
        assert queue_depth(env.redis(), env.settings()) == 1 and broken.alive()
        assert "no longer takes jobs" in broken.tail(20000)

        del env.vars["NFICP_CHECKPOINT"]
        healthy = env.start_worker()
        done = _job_when(env, job_id, lambda j: j.terminal, 150, "job run by the healthy worker", every=0.5)
        assert done.status == "succeeded" and done.attempts == 1, (done, healthy.tail())
        assert client.get("/readyz").status_code == 200  # a healthy worker is there; the broken one is named
        assert "could not load the engine" in client.get("/readyz").json()["detail"]
