"""The job store's run rules on the real Redis (no workers): conditional writes, corrupt records, run
ownership, leases and the reaper, the worker's failure marking over a Redis blip, public error messages.
"""

from __future__ import annotations

import threading
import time

import pytest
import redis

from jobstore import FAILED, QUEUED, RUNNING, SUCCEEDED, JobStore, new_id
from jobstore.leases import lapse_messages, reap
from jobstore.queue import make_producer, queue_depth

INPUTS = [{"slot": "scan", "file_type": "ply", "bytes": 1}]


@pytest.fixture
def store(env):
    return JobStore(env.redis(), env.prefix)


def _start(store, job_id, token="t1", lease_s=30.0, max_attempts=3, time_limit_s=100.0):
    return store.start_run(job_id, token, lease_s=lease_s, max_attempts=max_attempts, time_limit_s=time_limit_s,
                           worker="test:1", messages={"timeout": "too slow", "too_many_attempts": "too many"})


def _lapse(store, job_id):
    store.r.delete(store.k("lease", job_id))  # what a dead run's lease does by itself after lease_seconds


def test_update_never_recreates_a_deleted_job(store):
    job_id = new_id()
    store.create(job_id, "register", options={}, inputs=INPUTS)
    store.update(job_id, progress={"stage": "fit"})
    assert store.get(job_id).progress == {"stage": "fit"}
    store.delete(job_id)  # or expired: a worker's progress write or a cancel may still be on its way
    wrote = store.update(job_id, progress={"stage": "refine"}, files_deleted=True)
    assert not store.r.exists(store.k("job", job_id))  # no hash without an id left behind
    assert store.get(job_id) is None and wrote is False


def test_a_corrupt_record_is_a_404_not_a_500(env, store, make_client):
    no_id, bad_json, no_status = new_id(), new_id(), new_id()
    store.r.hset(store.k("job", no_id), mapping={"progress": "{}", "updated_at": "1"})  # an old update's leftover
    store.create(bad_json, "register", options={}, inputs=INPUTS)
    store.r.hset(store.k("job", bad_json), "options", "{not json")
    store.create(no_status, "register", options={}, inputs=INPUTS)
    store.r.hdel(store.k("job", no_status), "status")
    client = make_client()
    for job_id in (no_id, bad_json, no_status):
        assert store.get(job_id) is None and store.get_many([job_id]) == [None]
        for path in (f"/v1/jobs/{job_id}", f"/v1/jobs/{job_id}/result", f"/v1/jobs/{job_id}/mesh"):
            r = client.get(path)
            assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", (path, r.text)
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 404
    for job_id in (no_id, no_status):
        assert store.transition(job_id, RUNNING) == -1  # and no script error on a hash without an id


def test_a_run_owns_its_job_through_its_token(store):
    job_id = new_id()
    store.create(job_id, "register", options={}, inputs=INPUTS)
    assert _start(store, job_id, "t1") == ("started", "1")
    assert _start(store, job_id, "t2") == ("busy", "")  # a live run holds the lease
    assert store.run_state(job_id, "t1") == "ok" and store.run_state(job_id, "t2") == "lost"
    assert store.renew_lease(job_id, "t1", 30) and not store.renew_lease(job_id, "t2", 30)
    _lapse(store, job_id)
    assert _start(store, job_id, "t2") == ("started", "2")  # the dead run's job runs again, counted
    assert store.run_state(job_id, "t1") == "lost"
    assert not store.renew_lease(job_id, "t1", 30)
    assert store.transition(job_id, SUCCEEDED, allowed_from=(RUNNING,), run="t1") == 0  # stale run refused
    assert store.transition(job_id, SUCCEEDED, allowed_from=(RUNNING,), run="t2") == 1
    assert _start(store, job_id, "t3") == ("succeeded", "")
    store.delete(job_id)
    assert store.run_state(job_id, "t2") == "canceled" and _start(store, job_id) == ("missing", "")


def test_start_run_fails_a_job_whose_attempts_are_used_up_or_whose_run_timed_out(store):
    used_up, timed_out = new_id(), new_id()
    for job_id in (used_up, timed_out):
        store.create(job_id, "register", options={}, inputs=INPUTS)
    for token in ("a", "b"):
        assert _start(store, used_up, token, max_attempts=2)[0] == "started"
        _lapse(store, used_up)
    assert _start(store, used_up, "c", max_attempts=2) == ("failed", "too_many_attempts")
    assert _start(store, timed_out, "a", time_limit_s=0.0)[0] == "started"
    _lapse(store, timed_out)
    assert _start(store, timed_out, "b") == ("failed", "timeout")
    for job_id, code, message in ((used_up, "too_many_attempts", "too many"), (timed_out, "timeout", "too slow")):
        job = store.get(job_id)
        assert job.status == FAILED and job.error == {"code": code, "message": message} and job.finished_at
        assert store.r.zscore(store.k("finished"), job_id) is not None  # it expires like any finished job


def test_the_reaper_requeues_or_fails_jobs_whose_lease_lapsed(env, store):
    settings = env.settings(max_attempts=2, task_soft_time_limit=50, task_time_limit=55, visibility_timeout=60)
    producer = make_producer(settings)
    alive, lost, used_up, timed_out, queued = (new_id() for _ in range(5))
    for job_id in (alive, lost, used_up, timed_out, queued):
        store.create(job_id, "register", options={}, inputs=INPUTS)
        store.outbox_done(job_id)
    for job_id in (alive, lost, used_up, timed_out):
        assert _start(store, job_id, time_limit_s=0.0 if job_id == timed_out else 100.0)[0] == "started"
    store.r.hset(store.k("job", used_up), "attempts", 2)
    for job_id in (lost, used_up, timed_out):
        _lapse(store, job_id)

    assert reap(store, producer, settings) == {lost: "requeued", used_up: "too_many_attempts", timed_out: "timeout"}
    assert store.get(alive).status == RUNNING and store.get(queued).status == QUEUED
    assert store.get(lost).status == QUEUED and store.get(lost).attempts == 1
    assert store.run_state(lost, "t1") == "lost"  # the dead run could not finish it any more
    assert queue_depth(store.r, settings) == 1  # its message was sent again...
    assert store.outbox_stale(-1e9) == []  # ...and it left the outbox
    messages = lapse_messages(settings)
    for job_id, code in ((used_up, "too_many_attempts"), (timed_out, "timeout")):
        job = store.get(job_id)
        assert job.status == FAILED and job.error == {"code": code, "message": messages[code]}
    assert reap(store, producer, settings) == {}  # nothing left to do


def test_reapers_running_at_once_requeue_a_job_once(env, store):
    settings = env.settings()
    job_ids = [new_id() for _ in range(20)]
    for job_id in job_ids:
        store.create(job_id, "register", options={}, inputs=INPUTS)
        store.outbox_done(job_id)
        _start(store, job_id)
        _lapse(store, job_id)
    results: list[dict] = []
    threads = [threading.Thread(target=lambda: results.append(
        reap(JobStore(env.redis(), env.prefix), make_producer(settings), settings))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    requeued = [j for r in results for j, v in r.items() if v == "requeued"]
    assert sorted(requeued) == sorted(job_ids)  # each exactly once
    assert queue_depth(store.r, settings) == len(job_ids)


def test_the_api_reaps_too_when_no_worker_is_left(env, store, make_client):
    job_id = new_id()
    store.create(job_id, "register", options={}, inputs=INPUTS)
    store.outbox_done(job_id)
    _start(store, job_id)
    _lapse(store, job_id)
    with make_client():  # its housekeeping loop runs a first round at start-up
        deadline = time.monotonic() + 10
        # the reaper marks the job queued, then sends its message: wait for both (the test alone saw the
        # status before the message)
        while ((store.get(job_id).status == RUNNING or queue_depth(store.r, env.settings()) == 0)
               and time.monotonic() < deadline):
            time.sleep(0.05)
    assert store.get(job_id).status == QUEUED
    assert queue_depth(store.r, env.settings()) == 1


def test_marking_a_job_failed_survives_a_redis_blip(env, store, monkeypatch):
    from worker import tasks

    job_id = new_id()
    store.create(job_id, "register", options={}, inputs=INPUTS)
    _start(store, job_id, "t1")
    real, calls = store.transition, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) <= 2:
            raise redis.ConnectionError("blip")
        return real(*args, **kwargs)

    monkeypatch.setattr(store, "transition", flaky)
    tasks._fail(env.settings(lease_seconds=5), store, job_id, "t1", "timeout", "ran too long")
    job = store.get(job_id)
    assert len(calls) == 3 and job.status == FAILED and job.error["code"] == "timeout"


def test_job_errors_carry_a_code_and_no_internal_text_or_paths():
    from model.errors import ScanError
    from worker.errors import public_error

    code, message = public_error(ScanError(
        "unparsable", "cannot parse the PLY file: ValueError: could not convert string in /srv/data/jobs/x/scan.ply"))
    assert (code, message) == ("unparsable", "cannot parse the PLY file")
    code, message = public_error(ScanError("too_many_points", "the scan has 9 points; the limit is 3", 413))
    assert (code, message) == ("too_many_points", "the scan has 9 points; the limit is 3")
    assert public_error(ScanError("empty", "nothing in /home/me/scan.ply"))[1] == "nothing in <path>"
    code, message = public_error(FileNotFoundError(2, "No such file", "/srv/data/jobs/abc/scan.ply"))
    assert code == "internal_error" and "/" not in message and "No such file" not in message


def test_the_message_written_with_the_record_is_the_one_celery_sends(env, store):
    """push_job (the message in the record's transaction) writes what send_task (Celery, kombu) writes, to
    the same list: the same headers, properties and body, only the delivery tag differs; GPU jobs go to the
    GPU queue's list."""
    import base64
    import json

    from jobstore import Job
    from jobstore.queue import broker_key, push_job, send_job

    settings = env.settings(gpu_queue=env.prefix + "-gpu")
    producer = make_producer(settings)
    r = env.redis()

    def decoded(queue):
        (raw,) = r.lrange(broker_key(settings, queue), 0, -1)
        r.delete(broker_key(settings, queue))
        m = json.loads(raw)
        m["body"] = json.loads(base64.b64decode(m["body"]))
        assert m["properties"].pop("delivery_tag")
        return m

    for kind, options, queue in (("register", {}, settings.queue), ("correspondence", {}, settings.queue),
                                 ("register", {"device": "cuda"}, settings.gpu_queue)):
        job = Job.from_hash({"id": new_id(), "kind": kind, "status": QUEUED, "options": json.dumps(options),
                             "created_at": "1", "updated_at": "1", "attempts": "0", "inputs": "[]", "progress": "{}"})
        send_job(producer, settings, job)
        sent = decoded(queue)
        pipe = r.pipeline(transaction=True)
        push_job(pipe, producer, settings, job)
        pipe.execute()
        assert decoded(queue) == sent
        assert sent["headers"]["task"] == ("nficp.register" if kind == "register" else "nficp.correspond")
        assert sent["body"][0] == [job.id] and sent["properties"]["delivery_info"]["routing_key"] == queue
