"""Light checks: the API never imports torch, settings, the job store's rules, the OpenAPI document."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from svc_helpers import ROOT


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PATH": "/usr/bin:/bin", "NFICP_BROKER_URL": "redis://127.0.0.1:1/0"})
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_the_api_process_never_imports_torch():
    code = ("import sys\nfrom service.main import create_app\napp = create_app()\n"
            "import service.openapi_export, jobstore, jobstore.embedded, nficp.serve\n"
            "app.openapi()\nprint(sorted(m for m in ('torch', 'model.pipeline', 'worker', 'worker.tasks') "
            "if m in sys.modules))")
    assert _run(code) == "[]"


def test_worker_modules_load_the_engine_only_in_pool_children():
    # Importing the worker app (what the parent does before forking) must not pull in torch.
    code = ("import sys\nimport worker.celery_app, worker.tasks\nprint('torch' in sys.modules, "
            "sorted(worker.celery_app.app.tasks.keys() & {'nficp.register', 'nficp.correspond'}))")
    assert _run(code) == "False ['nficp.correspond', 'nficp.register']"


def test_celery_worker_settings():
    from jobstore.settings import Settings
    from worker.celery_app import make_celery

    s = Settings(broker_url="redis://h:1/2", visibility_timeout=100, task_time_limit=90, task_soft_time_limit=80,
                 worker_max_memory_per_child_kb=123456, key_prefix="px", queue="qq")
    c = make_celery(s).conf
    assert c.task_acks_late is True and c.task_reject_on_worker_lost is True
    assert c.worker_prefetch_multiplier == 1
    assert c.task_soft_time_limit < c.task_time_limit < c.broker_transport_options["visibility_timeout"] == 100
    assert c.worker_max_memory_per_child == 123456
    assert c.broker_url == "redis://h:1/2" and c.task_default_queue == "qq"
    assert c.broker_transport_options["global_keyprefix"] == "px:celery:"
    assert c.task_ignore_result is True


def test_settings_from_env(monkeypatch):
    from jobstore.settings import Settings

    for k in ("NFICP_BROKER_URL", "REDIS_URL"):
        monkeypatch.delenv(k, raising=False)
    assert Settings().broker_url is None and Settings().redis_url == "redis://127.0.0.1:6379/0"
    monkeypatch.setenv("REDIS_URL", "redis://r:6379/3")
    assert Settings().redis_url == "redis://r:6379/3"
    monkeypatch.setenv("NFICP_BROKER_URL", "redis://b:6379/4")
    assert Settings().redis_url == "redis://b:6379/4"  # the NFICP_ name wins
    monkeypatch.setenv("NFICP_API_KEYS", " a, b ,,c")
    monkeypatch.setenv("NFICP_MAX_UPLOAD_BYTES", "1234")
    s = Settings()
    assert s.api_key_list == ["a", "b", "c"] and s.max_upload_bytes == 1234 and s.cors_origin_list == []


@pytest.mark.parametrize("soft,hard,vis", [(10, 10, 20), (10, 20, 20), (30, 20, 40)])
def test_time_limits_must_sit_below_the_visibility_timeout(soft, hard, vis):
    from pydantic import ValidationError

    from jobstore.settings import Settings

    with pytest.raises(ValidationError, match="visibility_timeout"):
        Settings(task_soft_time_limit=soft, task_time_limit=hard, visibility_timeout=vis)


def test_job_store_transitions_and_indexes(redis_url):
    import uuid

    from jobstore import CANCELED, QUEUED, RUNNING, SUCCEEDED, JobStore, new_id

    store = JobStore.from_url(redis_url, prefix="u" + uuid.uuid4().hex[:8])
    a, b = new_id(), new_id()
    store.create(a, "register", options={"up": "+z"}, inputs=[{"slot": "scan"}])
    store.create(b, "register", options={}, inputs=[])
    assert store.count_by_status()[QUEUED] == 2
    assert store.transition(a, RUNNING, allowed_from=(QUEUED,)) == 1
    assert store.transition(a, RUNNING, allowed_from=(QUEUED,)) == 0  # not from running
    assert store.transition(b, CANCELED, allowed_from=(QUEUED, RUNNING)) == 1
    # a canceled job is never marked succeeded by a worker that finishes late
    assert store.transition(b, SUCCEEDED, allowed_from=(RUNNING,)) == 0
    assert store.transition(new_id(), RUNNING) == -1
    assert store.count_by_status() == {"queued": 0, "running": 1, "succeeded": 0, "failed": 0, "canceled": 1}
    assert store.get(a).options == {"up": "+z"} and store.get(a).status == RUNNING
    assert store.incr_attempts(a) == 1 and store.incr_attempts(a) == 2
    assert store.get("../../etc") is None and store.get("A" * 32) is None
    # leases: one holder; only the holder releases
    assert store.acquire_lease(a, "t1", 30) and not store.acquire_lease(a, "t2", 30)
    store.release_lease(a, "t2")
    assert not store.acquire_lease(a, "t3", 30)
    store.release_lease(a, "t1")
    assert store.acquire_lease(a, "t3", 30)
    # idempotency: the first claim wins
    assert store.reserve_idempotency("p", "k", a) is None
    assert store.reserve_idempotency("p", "k", b) == a
    assert store.reserve_idempotency("other", "k", b) is None  # scoped per principal
    store.delete(a)
    assert store.get(a) is None and store.count_by_status()[RUNNING] == 0


def test_artifact_paths_come_from_ids_and_types_only(tmp_path):
    from jobstore import ArtifactStore, new_id

    store = ArtifactStore(tmp_path)
    jid = new_id()
    assert store.scan_path(jid, "ply").relative_to(tmp_path) .as_posix() == f"jobs/{jid}/scan.ply"
    for bad_id in ("..", "../x", "a/b", "", "0" * 31, "0" * 32 + "/.."):
        with pytest.raises(ValueError):
            store.job_dir(bad_id)
    for bad_type in ("exe", "ply/../x", "", "PLY"):
        with pytest.raises(ValueError):
            store.scan_path(jid, bad_type)


def test_stage_histogram_and_heartbeats(redis_url):
    import uuid

    import redis

    from jobstore import Telemetry

    tel = Telemetry(redis.Redis.from_url(redis_url, decode_responses=True), "u" + uuid.uuid4().hex[:8])
    tel.observe_stage("fit", 0.3)
    tel.observe_stage("fit", 7.0)
    h = tel.stage_histograms()["fit"]
    assert h["count"] == 2 and abs(h["sum"] - 7.3) < 1e-9 and h["le:0.5"] == 1 and h["le:10.0"] == 2
    tel.heartbeat({"model_loaded": True}, ttl_s=0.3)
    assert len(tel.live_workers()) == 1
    time.sleep(0.5)
    assert tel.live_workers() == []  # a dead worker drops out by itself


def test_openapi_document_has_not_drifted():
    from service.openapi_export import OUT, render

    assert OUT.exists(), "run: python -m service.openapi_export"
    current = render()
    assert json.loads(OUT.read_text()) == json.loads(current), (
        "openapi/openapi.json is out of date: run `python -m service.openapi_export` and commit it")
    paths = json.loads(current)["paths"]
    for p in ("/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/result", "/v1/jobs/{job_id}/mesh",
              "/v1/jobs/{job_id}/correspondences", "/v1/jobs/{job_id}/matches", "/v1/batches",
              "/v1/batches/{batch_id}", "/v1/correspondences", "/healthz", "/readyz", "/metrics"):
        assert p in paths, p
    assert "202" in paths["/v1/jobs"]["post"]["responses"]
    assert "multipart/form-data" in paths["/v1/jobs"]["post"]["requestBody"]["content"]


def test_embedded_redis_persists_across_restarts(tmp_path):
    import redis

    from jobstore.embedded import EmbeddedRedis

    with EmbeddedRedis(tmp_path / "r") as srv:
        redis.Redis.from_url(srv.url).set("k", "kept")
        port = srv.port
    assert (tmp_path / "r" / "appendonly.aof").exists()
    with EmbeddedRedis(tmp_path / "r", port=port) as srv:
        assert redis.Redis.from_url(srv.url).get("k") == b"kept"
