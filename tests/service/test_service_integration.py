"""End to end: the real app (uvicorn subprocess), a real Redis, real Celery worker subprocesses running the
real engine, talked to with httpx. Skipped, with the reason, only while ``model.pipeline`` cannot be
imported.
"""

from __future__ import annotations

import io
import json
import os
import time

import httpx
import numpy as np
import pytest

from jobstore import JobStore, new_id
from jobstore.queue import REGISTER_TASK, make_producer
from svc_helpers import Env, body_scan_bytes, require_shipped_checkpoint, needs_pipeline, wait_status

pytestmark = [needs_pipeline, pytest.mark.timeout(600)]

# Small, fast jobs: the service is under test here, not the engine's accuracy.
FAST = {"refinement": "none", "nficp_steps": 2}
# The broker re-delivers an unacked job after VISIBILITY s; time limits sit below it as in production.
# A run's lease is LEASE s (renewed while it runs): a job whose worker died is taken back by the reaper
# once it lapses, long before the broker would re-deliver its message.
VISIBILITY = int(os.environ.get("NFICP_TEST_VISIBILITY", "120"))
LEASE = 3


@pytest.fixture(scope="module")
def live(redis_url, tmp_path_factory):
    require_shipped_checkpoint()
    env = Env(redis_url, tmp_path_factory.mktemp("live"), NFICP_VISIBILITY_TIMEOUT=VISIBILITY,
              NFICP_TASK_TIME_LIMIT=VISIBILITY - 5, NFICP_TASK_SOFT_TIME_LIMIT=VISIBILITY - 8,
              NFICP_UNACKED_RESTORE_INTERVAL=1, NFICP_MAX_ATTEMPTS=3, NFICP_LEASE_SECONDS=LEASE)
    worker = env.start_worker()
    api, url = env.start_api()
    env.wait_worker_ready(worker)
    client = httpx.Client(base_url=url, timeout=30)
    env.client, env.url, env.api, env.worker = client, url, api, worker
    yield env
    client.close()
    env.close()


def submit(client, data: bytes, options=FAST, name="scan.ply", headers=None):
    r = client.post("/v1/jobs", files={"scan": (name, data)}, data={"options": json.dumps(options)},
                    headers=headers or {})
    assert r.status_code == 202, r.text
    return r.json()


def npz(resp) -> dict:
    assert resp.status_code == 200, resp.text
    with np.load(io.BytesIO(resp.content)) as z:
        return {k: z[k] for k in z.files}


def test_readyz_with_a_loaded_worker(live):
    r = live.client.get("/readyz")
    assert r.status_code == 200, r.text
    assert r.json()["workers"] >= 1 and r.json()["checkpoints"]


def test_register_submit_poll_fetch_every_artifact(live):
    import trimesh

    scan = body_scan_bytes(0)
    n_points = int(scan.split(b"element vertex ")[1].split(b"\n")[0])
    job = submit(live.client, scan)
    done = wait_status(live.client.get, job["id"], {"succeeded", "failed"})
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 1 and done["error"] is None and done["checkpoint_id"]
    assert done["progress"]["fraction"] == 1.0 and "nficp" in done["progress"]["stages"]
    assert all(s["seconds"] is not None for s in done["progress"]["stages"].values())
    assert done["timings"]["run_s"] > 0 and done["timings"]["total_s"] >= done["timings"]["run_s"]

    result = live.client.get(done["links"]["result"])
    assert result.status_code == 200 and result.headers["content-type"].startswith("application/json")
    body = result.json()
    assert isinstance(body, dict) and body

    mesh = live.client.get(done["links"]["mesh"])
    assert mesh.status_code == 200 and mesh.content[:3] == b"ply"
    m = trimesh.load(io.BytesIO(mesh.content), file_type="ply", process=False)
    assert len(m.vertices) > 690

    corr = npz(live.client.get(done["links"]["correspondences"]))
    assert corr["scan_to_template"].dtype == np.int32 and corr["scan_to_template"].shape == (n_points,)
    assert corr["template_to_scan"].dtype == np.int32 and len(corr["template_to_scan"]) == len(m.vertices)
    assert corr["scan_to_template"].max() < len(m.vertices)

    params = npz(live.client.get(done["links"]["params"]))  # the worker's params.npz reaches the job folder
    assert params["body_pose"].shape == (1, 69) and params["joints"].shape[-2:] == (24, 3)

    metrics = live.client.get("/metrics").text
    assert 'nficp_stage_duration_seconds_count{stage="nficp"}' in metrics
    assert 'nficp_jobs{status="succeeded"}' in metrics
    live.done_jobs = [done["id"]]


def test_batch_runs_every_job(live):
    files = [("scan", (f"b{i}.ply", body_scan_bytes(i))) for i in (1, 2)]
    r = live.client.post("/v1/batches", files=files, data={"options": json.dumps(FAST)})
    assert r.status_code == 202, r.text
    batch = r.json()
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline:
        b = live.client.get(f"/v1/batches/{batch['id']}").json()
        if b["done"]:
            break
        time.sleep(0.5)
    assert b["done"] and b["counts"]["succeeded"] == 2, b
    for j in b["jobs"]:
        assert live.client.get(j["links"]["mesh"]).status_code == 200
    live.done_jobs = getattr(live, "done_jobs", []) + [j["id"] for j in b["jobs"]]


def test_pairwise_from_jobs_and_from_uploads(live):
    done = getattr(live, "done_jobs", [])
    if len(done) < 2:
        pytest.skip("needs two finished jobs from the tests above")
    r = live.client.post("/v1/correspondences", json={"job_a": done[0], "job_b": done[1], "options": FAST})
    assert r.status_code == 202, r.text
    by_jobs = r.json()
    a, b = body_scan_bytes(3), body_scan_bytes(4)
    r = live.client.post("/v1/correspondences", files={"scan_a": ("a.ply", a), "scan_b": ("b.ply", b)},
                         data={"options": json.dumps(FAST)})
    assert r.status_code == 202, r.text
    by_upload = r.json()
    for job in (by_jobs, by_upload):
        fin = wait_status(live.client.get, job["id"], {"succeeded", "failed"})
        assert fin["status"] == "succeeded", fin
        m = npz(live.client.get(fin["links"]["matches"]))
        na, nb = (inp["points"] for inp in fin["inputs"])
        assert m["a_to_b"].dtype == np.int32 and m["a_to_b"].shape == (na,)
        assert m["b_to_a"].dtype == np.int32 and m["b_to_a"].shape == (nb,)
        assert m["a_to_b"].max() < nb and m["a_to_b"].min() >= -1


def test_cancel_a_running_job(live):
    job = submit(live.client, body_scan_bytes(5), options={"refinement": "chamfer"})
    wait_status(live.client.get, job["id"], {"running", "succeeded", "failed"})
    r = live.client.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 200
    assert r.json()["status"] in ("canceled", "succeeded")  # it may have just finished
    time.sleep(3)  # the worker stops at its next stage and must not write files back
    assert not (live.data_dir / "jobs" / job["id"]).exists()
    after = live.client.get(f"/v1/jobs/{job['id']}").json()
    assert after["files_deleted"] and after["status"] == r.json()["status"]
    assert live.client.get(f"/v1/jobs/{job['id']}/mesh").status_code == 410
    # the worker is fine and takes the next job
    nxt = submit(live.client, body_scan_bytes(0))
    assert wait_status(live.client.get, nxt["id"], {"succeeded", "failed"})["status"] == "succeeded"


def test_a_job_that_keeps_killing_its_worker_ends_failed(live):
    # A poison scan kills its worker on every delivery; after max_attempts starts the next delivery fails it.
    store = JobStore(live.redis(), live.prefix)
    job_id = new_id()  # a job whose earlier deliveries all died mid-run: attempts used up
    store.create(job_id, "register", options=FAST, inputs=[{"slot": "scan", "file_type": "ply", "bytes": 1}])
    store.r.hset(store.k("job", job_id), "attempts", 3)
    make_producer(live.settings()).send_task(REGISTER_TASK, args=[job_id], task_id=job_id, queue=live.prefix)
    fin = wait_status(live.client.get, job_id, {"succeeded", "failed"}, timeout_s=120)
    assert fin["status"] == "failed" and fin["error"]["code"] == "too_many_attempts", fin


def test_api_restart_mid_job_loses_nothing(live):
    job = submit(live.client, body_scan_bytes(6), options={"refinement": "none", "nficp_steps": 10})
    wait_status(live.client.get, job["id"], {"running", "succeeded"})
    port = int(live.url.rsplit(":", 1)[1])
    live.api.kill()  # SIGKILL: no graceful anything
    with pytest.raises(httpx.HTTPError):
        live.client.get("/healthz")
    live.api, _ = live.start_api(port)
    fin = wait_status(live.client.get, job["id"], {"succeeded", "failed"})
    assert fin["status"] == "succeeded" and fin["id"] == job["id"] and fin["attempts"] == 1
    assert live.client.get(fin["links"]["correspondences"]).status_code == 200


def test_worker_sigkilled_mid_job_still_succeeds_with_a_new_worker(live):
    job = submit(live.client, body_scan_bytes(7), options={"refinement": "none", "nficp_steps": 10})
    running = wait_status(live.client.get, job["id"], {"running", "succeeded"})
    assert running["status"] == "running", "job finished before the kill: make it longer"
    live.worker.kill()  # SIGKILL the worker's whole process group, mid-job: its message stays unacked
    t_kill = time.monotonic()
    assert live.client.get(f"/v1/jobs/{job['id']}").json()["status"] == "running"
    live.worker = live.start_worker()
    fin = wait_status(live.client.get, job["id"], {"succeeded", "failed"}, timeout_s=VISIBILITY)
    assert fin["status"] == "succeeded", fin
    assert fin["attempts"] == 2  # the killed run, then the one that finished
    # It came back through the lapsed lease (the new worker's reaper), not the broker's redelivery.
    assert time.monotonic() - t_kill < VISIBILITY
    assert live.client.get(fin["links"]["mesh"]).status_code == 200


def test_worker_side_bad_scan_and_unexpected_error_end_as_failed_jobs(live):
    # Files that reach a worker without the API's check (or change on disk): the engine's ScanError code
    # becomes the job's error; anything unexpected becomes internal_error; the worker carries on.
    store = JobStore(live.redis(), live.prefix)
    producer = make_producer(live.settings())
    bad, missing = new_id(), new_id()
    folder = live.data_dir / "jobs" / bad
    folder.mkdir(parents=True)
    (folder / "scan.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nend_header\n1 2\n")
    for jid in (bad, missing):
        store.create(jid, "register", options=FAST, inputs=[{"slot": "scan", "file_type": "ply", "bytes": 1}])
        producer.send_task(REGISTER_TASK, args=[jid], task_id=jid, queue=live.prefix)
    a = wait_status(live.client.get, bad, {"succeeded", "failed"}, timeout_s=120)
    b = wait_status(live.client.get, missing, {"succeeded", "failed"}, timeout_s=120)
    assert a["status"] == "failed" and a["error"]["code"] in ("unparsable", "too_few_points", "empty"), a
    assert b["status"] == "failed" and b["error"]["code"] == "internal_error", b
    for err in (a["error"], b["error"]):  # no internal exception text, no paths: those are in the worker's log
        assert "/" not in err["message"] and str(live.data_dir) not in err["message"], err
    assert "Error" not in b["error"]["message"], b
    assert live.worker.alive()
    assert live.client.get("/readyz").status_code == 200
