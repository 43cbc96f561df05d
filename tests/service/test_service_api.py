"""The API against a real Redis, without workers: submission, validation, errors, auth, idempotency."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from jobstore import JobStore
from jobstore.queue import queue_depth

from svc_helpers import blob_points, error_of, ply_bytes

PLY = ply_bytes(blob_points(3000))


def submit(client, data: bytes = PLY, name: str = "scan.ply", options=None, headers=None):
    form = {"options": options if isinstance(options, str) else json.dumps(options)} if options is not None else None
    return client.post("/v1/jobs", files={"scan": (name, data)}, data=form, headers=headers or {})


def test_submit_creates_a_queued_job_and_a_message(client, env):
    r = submit(client, options={"refinement": "none", "up": "+z", "units": "mm", "nficp_steps": 5})
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/jobs/{body['id']}" == body["links"]["self"]
    assert body["status"] == "queued" and body["kind"] == "register"
    assert body["options"] == {"refinement": "none", "up": "+z", "units": "mm", "nficp_steps": 5}
    assert body["inputs"][0]["points"] == 3000 and body["inputs"][0]["bytes"] == len(PLY)
    # the upload is stored under the job id and type, nothing of its name
    stored = env.data_dir / "jobs" / body["id"] / "scan.ply"
    assert stored.read_bytes() == PLY
    assert not list((env.data_dir / "incoming").iterdir())
    # the record is in Redis and a message waits in the queue
    store = JobStore(env.redis(), env.prefix)
    assert store.get(body["id"]).status == "queued"
    assert queue_depth(env.redis(), env.settings()) == 1
    got = client.get(body["links"]["self"]).json()
    assert got["id"] == body["id"] and got["status"] == "queued"


def test_a_submit_is_one_redis_round_trip(make_client, env, monkeypatch):
    """A submit's record, its slot of the key's cap, its message and the upload counter reach Redis in
    one round trip, and the rate limit's counters in one more: every command sent on any Redis connection
    of this process is counted (kombu's too: no Celery publish), against the real Redis."""
    import redis.connection

    sent = []
    real = redis.connection.AbstractConnection.send_packed_command

    def counting(self, command, check_health=True):
        sent.append(command)
        return real(self, command, check_health)

    monkeypatch.setattr(redis.connection.AbstractConnection, "send_packed_command", counting)
    for limit, trips in ((0, 1), (1000, 2)):
        client = make_client(rate_limit_per_minute=limit, max_queued_per_key=50)
        assert submit(client).status_code == 202  # the first one loads the script (NOSCRIPT, SCRIPT LOAD)
        sent.clear()
        ids = [submit(client).json()["id"] for _ in range(3)]
        assert len(sent) == 3 * trips, [bytes(c if isinstance(c, (bytes, bytearray)) else b"".join(c))[:80]
                                        for c in sent]
    assert queue_depth(env.redis(), env.settings()) == 8
    store = JobStore(env.redis(), env.prefix)
    assert all(store.get(j).status == "queued" for j in ids)
    slots = env.redis().zrange(store.k("unfinished", store.get(ids[0]).principal), 0, -1)
    assert set(ids) <= set(slots) and len(slots) == 8  # the cap counts every job written


def test_unknown_and_malformed_ids_are_404_json(client):
    for path in ("/v1/jobs/" + "0" * 32, "/v1/jobs/../../etc/passwd", "/v1/jobs/abc/result",
                 "/v1/jobs/" + "f" * 32 + "/mesh", "/v1/batches/" + "1" * 32, "/v1/nothing"):
        r = client.get(path)
        assert r.status_code == 404, path
        assert error_of(r)["code"] == "not_found"
    r = client.delete("/v1/jobs/" + "0" * 32)
    assert r.status_code == 404 and error_of(r)["code"] == "not_found"


def test_artifacts_of_an_unfinished_job_are_409(client):
    job = submit(client).json()
    for art in ("result", "mesh", "correspondences"):
        r = client.get(job["links"][art])
        assert r.status_code == 409 and error_of(r)["code"] == "not_ready"
    r = client.get(f"/v1/jobs/{job['id']}/matches")  # a registration job has no matches
    assert r.status_code == 404


def test_delete_cancels_and_removes_files(client, env):
    job = submit(client).json()
    folder = env.data_dir / "jobs" / job["id"]
    assert folder.is_dir()
    r = client.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 200
    assert r.json()["status"] == "canceled" and r.json()["files_deleted"] is True
    assert not folder.exists()
    assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "canceled"
    r = client.get(f"/v1/jobs/{job['id']}/result")
    assert r.status_code == 410 and error_of(r)["code"] == "gone"
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 200  # idempotent


def _ply_header(n: int) -> bytes:
    return (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()


BAD_INPUTS = {
    "empty": ("scan.ply", b"", 422),
    "random_bytes": ("scan.ply", np.random.default_rng(1).bytes(5000), 422),
    "random_bytes_stl": ("scan.stl", np.random.default_rng(2).bytes(5000), 422),
    "truncated_ply": ("scan.ply", PLY[: len(PLY) // 2], 422),
    "billions_of_vertices": ("scan.ply", _ply_header(4_000_000_000) + b"\0" * 120, 413),
    "nan_points": ("scan.ply", ply_bytes(np.where(np.arange(3000)[:, None] % 7 == 0, np.nan,
                                                  blob_points(3000))), 422),
    "one_point": ("scan.ply", ply_bytes(np.zeros((1, 3))), 422),
    "text_named_obj": ("scan.obj", b"Dear scanner,\nthis is a letter, not a mesh.\n" * 20, 422),
    "unknown_extension": ("scan.docx", PLY, 415),
    "no_extension": ("scan", PLY, 415),
    "inf_xyz": ("scan.xyz", b"1 2 3\ninf 0 0\n" * 200, 422),
    "npy_header_lies": ("scan.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", 118)
                        + b"{'descr': '<f4', 'fortran_order': False, 'shape': (3000000000, 3), }".ljust(117)
                        + b"\n", 413),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_uploads_get_a_4xx_json_error(client, env, case):
    name, data, status = BAD_INPUTS[case]
    r = submit(client, data=data, name=name)
    assert r.status_code == status, (case, r.status_code, r.text)
    err = error_of(r)
    assert err["code"] and err["message"]
    # refused input leaves nothing behind: no record, no message, no file
    assert queue_depth(env.redis(), env.settings()) == 0
    assert not (env.data_dir / "jobs").exists() or not list((env.data_dir / "jobs").iterdir())
    assert client.get("/healthz").status_code == 200


@pytest.mark.parametrize("options,fragment", [
    ({"refinement": "extreme"}, "refinement"),
    ({"up": "sideways"}, "up"),
    ({"units": "inch"}, "units"),
    ({"kind": "robot"}, "kind"),
    ({"device": "tpu"}, "device"),
    ({"nficp_steps": 100000}, "nficp_steps"),
    ({"nficp_steps": -1}, "nficp_steps"),
    ({"colour": "red"}, "colour"),
    ("not json", "JSON"),
    ("[1, 2]", "object"),
])
def test_bad_options_are_422_bad_option(client, env, options, fragment):
    r = submit(client, options=options)
    assert r.status_code == 422, r.text
    err = error_of(r)
    assert err["code"] == "bad_option" and fragment in err["message"]
    assert queue_depth(env.redis(), env.settings()) == 0


def test_options_follow_the_engine_rules_one_schema(client, env):
    # the API and the engine share model.options: a bare axis is the engine's "+axis", recorded canonical
    r = submit(client, options={"up": "Y", "units": "CM"})
    assert r.status_code == 202, r.text
    assert r.json()["options"] == {"up": "+y", "units": "cm"}
    from model.pipeline import RegistrationOptions

    opts = RegistrationOptions.from_dict({"up": "Y", "units": "CM", "device": "cpu"})
    assert (opts.up, opts.units) == ("+y", "cm")


def test_device_cuda_is_routed_to_the_gpu_queue_or_refused(make_client, env):
    client = make_client()
    r = submit(client, options={"device": "cuda"})
    assert r.status_code == 422 and error_of(r)["code"] == "device_unavailable"
    assert "NFICP_GPU_QUEUE" in error_of(r)["message"]
    assert queue_depth(env.redis(), env.settings()) == 0
    gpu = env.prefix + "-gpu"
    client = make_client(gpu_queue=gpu)
    r = submit(client, options={"device": "cuda"})
    assert r.status_code == 202 and r.json()["options"] == {"device": "cuda"}
    assert queue_depth(env.redis(), env.settings(queue=gpu)) == 1 and queue_depth(env.redis(), env.settings()) == 0
    assert submit(client, options={"device": "cpu"}).status_code == 202
    assert queue_depth(env.redis(), env.settings()) == 1


def test_upload_cap_counts_bytes_received(make_client, env):
    client = make_client(max_upload_bytes=20_000)
    big = ply_bytes(blob_points(3000))  # ~36 kB
    r = submit(client, data=big)
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"

    # A lying Content-Length (small) does not get past the count of bytes actually read.
    def gen():
        boundary = b"xyzBOUNDARY"
        yield b"--" + boundary + b'\r\nContent-Disposition: form-data; name="scan"; filename="a.ply"\r\n\r\n'
        for i in range(0, len(big), 4096):
            yield big[i:i + 4096]
        yield b"\r\n--" + boundary + b"--\r\n"

    r = client.post("/v1/jobs", content=gen(), headers={"content-type": "multipart/form-data; boundary=xyzBOUNDARY"})
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"
    assert not list((env.data_dir / "incoming").iterdir())


def test_malformed_requests_are_json_4xx(client):
    r = client.post("/v1/jobs", content=b"{}", headers={"content-type": "application/json"})
    assert r.status_code == 415 and error_of(r)
    r = client.post("/v1/jobs", data={"options": "{}"}, files={"other": ("a.ply", PLY)})
    assert r.status_code == 400 and "other" in error_of(r)["message"]
    r = client.post("/v1/jobs", content=b"--b\r\ngarbage", headers={"content-type": "multipart/form-data; boundary=b"})
    assert 400 <= r.status_code < 500 and error_of(r)
    r = client.post("/v1/jobs", files={"options": (None, "{}")}, data=None)
    assert r.status_code == 400 and error_of(r)["code"] == "bad_request"


def test_idempotency_key_returns_the_same_job(client, env):
    h = {"Idempotency-Key": "capture-42"}
    a = submit(client, headers=h)
    b = submit(client, headers=h)
    assert a.status_code == b.status_code == 202
    assert a.json()["id"] == b.json()["id"]
    assert queue_depth(env.redis(), env.settings()) == 1  # one job, one message
    c = submit(client, headers={"Idempotency-Key": "capture-43"})
    assert c.json()["id"] != a.json()["id"]
    # a refused upload does not burn its key
    bad = submit(client, data=b"", headers={"Idempotency-Key": "capture-44"})
    assert bad.status_code == 422
    good = submit(client, headers={"Idempotency-Key": "capture-44"})
    assert good.status_code == 202
    # a key whose first request is still in flight (reserved, nothing created yet): 409, and it stays so
    from types import SimpleNamespace

    from service.auth import principal_of

    # the principal of a request from the test client (what principal_of reads of it)
    caller = principal_of(SimpleNamespace(app=client.app, headers={}, client=SimpleNamespace(host="testclient")))
    from service.routes._upload import _RESERVE_S  # the TTL of a reservation in flight

    client.app.state.svc.store.reserve_idempotency(caller, "in-flight", "f" * 32, _RESERVE_S)
    for _ in range(2):
        r = submit(client, headers={"Idempotency-Key": "in-flight"})
        assert r.status_code == 409 and error_of(r)["code"] == "in_progress"


def test_batch_submission_and_view(client, env):
    files = [("scan", (f"s{i}.ply", ply_bytes(blob_points(2000, seed=i)))) for i in range(3)]
    r = client.post("/v1/batches", files=files, data={"options": json.dumps({"refinement": "none"})})
    assert r.status_code == 202, r.text
    b = r.json()
    assert r.headers["location"] == f"/v1/batches/{b['id']}"
    assert len(b["jobs"]) == 3 and b["counts"]["queued"] == 3 and b["done"] is False
    assert all(j["batch_id"] == b["id"] and j["options"] == {"refinement": "none"} for j in b["jobs"])
    assert [j["inputs"][0]["filename"] for j in b["jobs"]] == ["s0.ply", "s1.ply", "s2.ply"]
    assert client.get(f"/v1/batches/{b['id']}").json()["counts"]["queued"] == 3
    assert queue_depth(env.redis(), env.settings()) == 3


def test_batch_is_all_or_nothing(client, env):
    files = [("scan", ("good.ply", PLY)), ("scan", ("bad.ply", b"ply\nnonsense"))]
    r = client.post("/v1/batches", files=files)
    assert r.status_code == 422
    assert "bad.ply" in error_of(r)["message"]
    assert queue_depth(env.redis(), env.settings()) == 0
    assert not (env.data_dir / "jobs").exists() or not list((env.data_dir / "jobs").iterdir())


def test_batch_file_count_cap(make_client):
    client = make_client(max_batch_files=2)
    r = client.post("/v1/batches", files=[("scan", (f"{i}.ply", PLY)) for i in range(3)])
    assert r.status_code == 413 and error_of(r)["code"] == "too_many_files"


def test_correspondence_requests_are_checked(client, env):
    r = client.post("/v1/correspondences", files={"scan_a": ("a.ply", PLY)})
    assert r.status_code == 400 and "scan_b" in error_of(r)["message"]
    queued = submit(client).json()
    r = client.post("/v1/correspondences", json={"job_a": queued["id"], "job_b": queued["id"]})
    assert r.status_code == 409 and error_of(r)["code"] == "not_ready"
    r = client.post("/v1/correspondences", json={"job_a": "0" * 32, "job_b": queued["id"]})
    assert r.status_code == 404
    r = client.post("/v1/correspondences", json={"job_a": queued["id"]})
    assert r.status_code == 422 and error_of(r)
    r = client.post("/v1/correspondences", files={"scan_a": ("a.ply", PLY), "scan_b": ("b.ply", b"")})
    assert r.status_code == 422 and "scan_b" in error_of(r)["message"]
    # two uploads: a correspondence job, queued
    r = client.post("/v1/correspondences", files={"scan_a": ("a.ply", PLY), "scan_b": ("b.xyz", b"0 0 0\n" * 5
                                                                                      + PLY[:0])})
    assert r.status_code == 422  # too few points in b
    xyz = "".join(f"{x} {y} {z}\n" for x, y, z in blob_points(500, seed=3)).encode()
    r = client.post("/v1/correspondences", files={"scan_a": ("a.ply", PLY), "scan_b": ("b.xyz", xyz)})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["kind"] == "correspondence" and set(job["links"]) >= {"matches", "result"}
    assert [i["slot"] for i in job["inputs"]] == ["scan_a", "scan_b"]
    assert (env.data_dir / "jobs" / job["id"] / "scan_b.xyz").read_bytes() == xyz
    assert client.get(f"/v1/jobs/{job['id']}/mesh").status_code == 404


def test_every_v1_route_needs_a_key_when_configured(make_client):
    # 30 wrong keys in a row from one address: past auth_failures_per_minute that is a 429 (test_service_safety.py)
    client = make_client(api_keys="k-one,k-two", auth_failures_per_minute=0)
    jid = "0" * 32
    calls = [("post", "/v1/jobs"), ("get", f"/v1/jobs/{jid}"), ("delete", f"/v1/jobs/{jid}"),
             ("get", f"/v1/jobs/{jid}/result"), ("get", f"/v1/jobs/{jid}/mesh"),
             ("get", f"/v1/jobs/{jid}/correspondences"), ("get", f"/v1/jobs/{jid}/matches"),
             ("post", "/v1/batches"), ("get", f"/v1/batches/{jid}"), ("post", "/v1/correspondences")]
    for method, path in calls:
        for headers in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer nope"}):
            r = getattr(client, method)(path, headers=headers)
            assert r.status_code == 401, (method, path, headers, r.status_code)
            assert error_of(r)["code"] == "unauthorized"
    assert client.get(f"/v1/jobs/{jid}", headers={"X-API-Key": "k-two"}).status_code == 404
    assert client.get(f"/v1/jobs/{jid}", headers={"Authorization": "Bearer k-one"}).status_code == 404
    r = submit(client, headers={"X-API-Key": "k-one"})
    assert r.status_code == 202
    # health endpoints stay open for probes
    assert client.get("/healthz").status_code == 200
    assert client.get("/metrics").status_code == 200


def test_jobs_and_batches_are_private_to_the_key_that_made_them(make_client, env):
    client = make_client(api_keys="alice,bob")
    alice, bob = {"X-API-Key": "alice"}, {"X-API-Key": "bob"}
    job = submit(client, headers=alice).json()["id"]
    batch = client.post("/v1/batches", files=[("scan", ("s.ply", PLY))], headers=alice).json()["id"]
    assert client.get(f"/v1/jobs/{job}", headers=alice).status_code == 200
    assert client.get(f"/v1/batches/{batch}", headers=alice).status_code == 200
    # another tenant cannot see, fetch, cancel or reuse them: 404, as for an id that does not exist
    for method, path in [("get", f"/v1/jobs/{job}"), ("get", f"/v1/jobs/{job}/result"),
                         ("get", f"/v1/jobs/{job}/mesh"), ("delete", f"/v1/jobs/{job}"),
                         ("get", f"/v1/batches/{batch}")]:
        r = getattr(client, method)(path, headers=bob)
        assert r.status_code == 404 and error_of(r)["code"] == "not_found", (method, path, r.status_code)
    r = client.post("/v1/correspondences", json={"job_a": job, "job_b": job}, headers=bob)
    assert r.status_code == 404
    # bob's DELETE did nothing: the job is still queued and its scan still stored
    assert client.get(f"/v1/jobs/{job}", headers=alice).json()["status"] == "queued"
    assert list((env.data_dir / "jobs" / job).glob("scan.*"))
    # the same Idempotency-Key under two keys names two jobs
    h = {"Idempotency-Key": "shared"}
    a = submit(client, headers={**alice, **h}).json()["id"]
    b = submit(client, headers={**bob, **h}).json()["id"]
    assert a != b and client.get(f"/v1/jobs/{b}", headers=bob).status_code == 200


def test_rate_limit_per_key(make_client):
    client = make_client(api_keys="a,b", rate_limit_per_minute=5)
    jid = "0" * 32
    codes = [client.get(f"/v1/jobs/{jid}", headers={"X-API-Key": "a"}).status_code for _ in range(7)]
    assert codes[:5] == [404] * 5 and codes[5:] == [429, 429]
    r = client.get(f"/v1/jobs/{jid}", headers={"X-API-Key": "a"})
    assert error_of(r)["code"] == "rate_limited" and int(r.headers["retry-after"]) >= 0
    # another key has its own budget
    assert client.get(f"/v1/jobs/{jid}", headers={"X-API-Key": "b"}).status_code == 404


def test_cors_is_off_by_default(make_client):
    client = make_client()
    r = client.options("/v1/jobs", headers={"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in r.headers
    r = client.get("/healthz", headers={"Origin": "https://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    on = make_client(cors_origins="https://app.example")
    r = on.get("/healthz", headers={"Origin": "https://app.example"})
    assert r.headers.get("access-control-allow-origin") == "https://app.example"


def test_readyz_needs_broker_and_a_loaded_worker(make_client, env):
    from jobstore import Telemetry

    client = make_client(readiness_cache_seconds=0)
    r = client.get("/readyz")
    assert r.status_code == 503 and r.json()["broker"] is True and r.json()["workers"] == 0
    tel = Telemetry(env.redis(), env.prefix)
    tel.heartbeat({"model_loaded": False}, ttl_s=5)
    assert client.get("/readyz").status_code == 503  # alive but still loading
    tel.heartbeat({"model_loaded": True, "checkpoint_id": "ck1"}, ttl_s=5)
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["checkpoints"] == ["ck1"]
    down = make_client(broker_url="redis://127.0.0.1:1/0", readiness_cache_seconds=0)
    r = down.get("/readyz")
    assert r.status_code == 503 and r.json()["broker"] is False
    assert down.get("/healthz").status_code == 200


def test_readyz_is_cached(make_client, env):
    from jobstore import Telemetry

    client = make_client(readiness_cache_seconds=30)
    assert client.get("/readyz").status_code == 503
    Telemetry(env.redis(), env.prefix).heartbeat({"model_loaded": True}, ttl_s=5)
    assert client.get("/readyz").status_code == 503  # still the cached answer


def test_metrics_report_jobs_queue_and_uploads(client, env):
    from jobstore import Telemetry

    submit(client)
    submit(client)
    Telemetry(env.redis(), env.prefix).observe_stage("nficp", 1.7)
    text = client.get("/metrics").text
    assert 'nficp_jobs{status="queued"} 2.0' in text
    assert "nficp_queue_depth 2.0" in text
    assert f"nficp_upload_bytes_total {float(2 * len(PLY))}" in text
    assert 'nficp_stage_duration_seconds_bucket{le="2.5",stage="nficp"} 1.0' in text
    assert 'nficp_stage_duration_seconds_bucket{le="1.0",stage="nficp"} 0.0' in text
    assert "nficp_submit_seconds_count 2.0" in text


def test_broker_down_is_a_json_503_not_a_500(make_client):
    client = make_client(broker_url="redis://127.0.0.1:1/0")
    r = client.get("/v1/jobs/" + "0" * 32)
    assert r.status_code == 503 and error_of(r)["code"] == "broker_unavailable"
    r = submit(client)
    assert r.status_code == 503 and error_of(r)["code"] == "broker_unavailable"


def test_a_job_whose_message_was_never_sent_is_sent_by_the_sweep(client, env):
    from jobstore import new_id
    from service.jobs import sweep_outbox

    state = client.app.state.svc
    job = submit(client).json()
    assert state.store.outbox_stale(0) == []  # sent: not in the outbox
    # an API process that died between writing the record and sending the message
    orphan = new_id()
    state.store.create(orphan, "register", options={}, inputs=[{"slot": "scan", "file_type": "ply", "bytes": 1}])
    assert queue_depth(env.redis(), env.settings()) == 1
    assert sweep_outbox(state, older_than_s=60) == []  # too recent: maybe still being sent
    assert sweep_outbox(state, older_than_s=0) == [orphan]
    assert queue_depth(env.redis(), env.settings()) == 2
    assert sweep_outbox(state, older_than_s=0) == [] and job["id"] != orphan


def test_finished_jobs_expire_after_the_retention_period(make_client, env):
    import time

    from service.jobs import expire_finished

    client = make_client(job_retention_seconds=3600)
    state = client.app.state.svc
    done = submit(client, headers={"Idempotency-Key": "scan-7"}).json()["id"]
    waiting = submit(client).json()["id"]
    files = [("scan", (f"s{i}.ply", PLY)) for i in range(2)]
    batch = client.post("/v1/batches", files=files).json()
    # the worker's terminal transitions (succeeded, failed) and a cancel all start the retention clock
    assert state.store.transition(done, "succeeded", allowed_from=("queued",), finished_at=time.time()) == 1
    assert state.store.transition(batch["jobs"][0]["id"], "failed", allowed_from=("queued",)) == 1
    assert client.delete(f"/v1/jobs/{batch['jobs'][1]['id']}").status_code == 200
    assert expire_finished(state) == []  # nothing is an hour old yet
    later = time.time() + 3601
    expired = expire_finished(state, now=later)
    assert sorted(expired) == sorted([done, batch["jobs"][0]["id"], batch["jobs"][1]["id"]])
    for gone in expired:
        r = client.get(f"/v1/jobs/{gone}")
        assert r.status_code == 404 and error_of(r)["code"] == "not_found"
        assert not (env.data_dir / "jobs" / gone).exists()
    assert client.get(f"/v1/batches/{batch['id']}").status_code == 404  # no job left: batch gone too
    # a job still queued is kept however old, with its scan
    assert client.get(f"/v1/jobs/{waiting}").json()["status"] == "queued"
    assert list((env.data_dir / "jobs" / waiting).glob("scan.*"))
    assert expire_finished(state, now=later) == []  # idempotent
    # a retry under the expired job's Idempotency-Key is a new request, not a 409
    again = submit(client, headers={"Idempotency-Key": "scan-7"})
    assert again.status_code == 202 and again.json()["id"] != done
    assert submit(client, headers={"Idempotency-Key": "scan-7"}).json()["id"] == again.json()["id"]
    # retention 0 keeps everything
    keep = make_client(job_retention_seconds=0)
    kept = submit(keep).json()["id"]
    keep.app.state.svc.store.transition(kept, "succeeded")
    assert expire_finished(keep.app.state.svc, now=later + 10**9) == []
    assert keep.get(f"/v1/jobs/{kept}").status_code == 200
