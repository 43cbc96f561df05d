"""Malformed and hostile requests: every one is a 4xx with the error envelope, no body is read past its
limit, and the quotas (Idempotency-Key fingerprint, free disk, unfinished jobs per key, partial uploads)
hold. Runs the real app over a real Redis; the body-limit tests talk raw HTTP to a real uvicorn."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest

from jobstore.queue import queue_depth

from svc_helpers import Env, blob_points, error_of, ply_bytes

PLY = ply_bytes(blob_points(3000))
DEEP = b"[" * 60_000


def submit(client, data: bytes = PLY, options=None, headers=None, path="/v1/jobs", field="scan"):
    form = None if options is None else {"options": options}
    return client.post(path, files={field: ("scan.ply", data)}, data=form, headers=headers or {})


# --- bad JSON: 4xx, never 500 ---------------------------------------------------------------------------
@pytest.mark.parametrize("body,what", [
    (DEEP, "nested too deeply"),
    (b'{"job_a": "\xff\xfe"}', "UTF-8"),
    (b"\xc3\x28" * 10, "UTF-8"),
    (b'{"job_a": ' + b"1" * 5000 + b"}", "JSON"),
    (b"{not json", "not JSON"),
    (b'{"a": [' * 500 + b"]}" * 500, "nested too deeply"),
])
def test_malformed_json_body_is_400(client, env, body, what):
    r = client.post("/v1/correspondences", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 400, (r.status_code, r.text[:300])
    err = error_of(r)
    assert err["code"] == "bad_json" and what in err["message"]
    assert client.get("/healthz").status_code == 200


def test_json_body_over_its_limit_is_413(client):
    big = json.dumps({"job_a": "0" * 32, "job_b": "0" * 32, "pad": "x" * 70_000}).encode()
    r = client.post("/v1/correspondences", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and error_of(r)["code"] == "too_large"


@pytest.mark.parametrize("path,field", [("/v1/jobs", "scan"), ("/v1/batches", "scan"),
                                        ("/v1/correspondences", "scan_a")])
@pytest.mark.parametrize("options,status,code", [
    ("[" * 60_000, 422, "bad_option"),
    ('{"up": ' + "9" * 5000 + "}", 422, "bad_option"),
    ("{", 422, "bad_option"),
])
def test_malformed_options_field_is_4xx(client, env, path, field, options, status, code):
    r = submit(client, options=options, path=path, field=field)
    assert r.status_code == status, (r.status_code, r.text[:300])
    assert error_of(r)["code"] == code
    assert queue_depth(env.redis(), env.settings()) == 0


def test_options_field_of_invalid_utf8_is_400(client):
    r = client.post("/v1/jobs", files={"scan": ("scan.ply", PLY), "options": (None, b'{"up": "\xff"}')})
    assert r.status_code == 400 and "UTF-8" in error_of(r)["message"]


# --- no body is read past its limit (real server, raw HTTP) --------------------------------------------
@pytest.fixture
def live(redis_url, tmp_path_factory):
    e = Env(redis_url, tmp_path_factory.mktemp("svc"), NFICP_MAX_UPLOAD_BYTES="200000")
    _, url = e.start_api()
    yield e, int(url.rsplit(":", 1)[1])
    e.close()


def _raw(port: int, head: bytes, chunks, timeout: float = 15.0) -> tuple[int, bytes, int]:
    """Send ``head`` then ``chunks`` (chunked encoding) until the server answers; (status, body, bytes sent).
    A server that reads the whole body first never answers while the chunks keep coming."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    s.sendall(head)
    sent, deadline = 0, time.monotonic() + timeout
    s.setblocking(False)
    got = b""
    try:
        for chunk in chunks:
            if time.monotonic() > deadline:
                break
            try:
                got += s.recv(65536)
            except BlockingIOError:
                pass
            if b"\r\n\r\n" in got:
                break
            try:
                s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                time.sleep(0.01)
        s.setblocking(True)
        s.settimeout(max(1.0, deadline - time.monotonic()))
        while b"\r\n\r\n" not in got:
            data = s.recv(65536)
            if not data:
                break
            got += data
        head_end = got.index(b"\r\n\r\n")
        status = int(got.split(b" ", 2)[1])
        rest = got[head_end + 4:]
        try:
            while b"}}" not in rest:
                data = s.recv(65536)
                if not data:
                    break
                rest += data
        except OSError:
            pass
        return status, rest, sent
    finally:
        s.close()


def _endless(chunk: bytes, pause: float = 0.002):
    while True:
        yield chunk
        time.sleep(pause)


def test_a_chunked_json_body_is_refused_once_past_its_limit(live):
    _, port = live
    head = (b"POST /v1/correspondences HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n")
    status, body, sent = _raw(port, head, _endless(b"[" * 8192))
    assert status == 413 and b"too_large" in body
    assert sent < 2_000_000  # answered as soon as the limit passed, not after the (endless) body


def test_a_declared_length_over_the_limit_is_refused_before_reading(live):
    _, port = live
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    try:
        s.sendall(b"POST /v1/correspondences HTTP/1.1\r\nHost: t\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 50000000\r\n\r\n")  # and not a byte of it
        assert s.recv(65536).split(b" ", 2)[1] == b"413"
    finally:
        s.close()


def test_a_chunked_upload_is_refused_once_past_the_upload_cap(live):
    env, port = live
    boundary = b"BOUNDARYxyz"
    head = (b"POST /v1/jobs HTTP/1.1\r\nHost: t\r\nTransfer-Encoding: chunked\r\n"
            b"Content-Type: multipart/form-data; boundary=" + boundary + b"\r\n\r\n")

    def body():
        yield b"--" + boundary + b'\r\nContent-Disposition: form-data; name="scan"; filename="a.xyz"\r\n\r\n'
        yield from _endless(b"0 0 0\n" * 5000)

    status, resp, sent = _raw(port, head, body())
    assert status == 413 and b"too_large" in resp
    assert sent < 5_000_000
    assert not list((env.data_dir / "incoming").glob("*.part"))


# --- Idempotency-Key remembers its request -------------------------------------------------------------
def test_idempotency_key_with_another_body_is_422(client, env):
    h = {"Idempotency-Key": "cap-1"}
    a = submit(client, headers=h)
    assert a.status_code == 202
    again = submit(client, headers=h)
    assert again.status_code == 202 and again.json()["id"] == a.json()["id"]
    other = submit(client, data=ply_bytes(blob_points(3000, seed=9)), headers=h)
    assert other.status_code == 422 and error_of(other)["code"] == "idempotency_mismatch"
    other = submit(client, options=json.dumps({"refinement": "none"}), headers=h)
    assert other.status_code == 422 and error_of(other)["code"] == "idempotency_mismatch"
    assert queue_depth(env.redis(), env.settings()) == 1
    assert not list((env.data_dir / "incoming").glob("*.part"))  # the retries' uploads are not kept
    # JSON bodies too
    h = {"Idempotency-Key": "cap-2"}
    r1 = client.post("/v1/correspondences", json={"job_a": a.json()["id"], "job_b": a.json()["id"]}, headers=h)
    assert r1.status_code == 409  # not_ready: nothing created, the key is free again
    r2 = client.post("/v1/correspondences", json={"job_a": "0" * 32, "job_b": "1" * 32}, headers=h)
    assert r2.status_code == 404


def test_idempotency_key_stays_reserved_while_a_slow_request_is_handled(client, env, monkeypatch):
    from service import jobs as jobs_mod
    from service.routes import _upload

    monkeypatch.setattr(_upload, "_RESERVE_S", 1)
    seen: dict = {}
    real = jobs_mod.validate_scan

    def slow(path, file_type, settings):
        time.sleep(2.5)  # past the reservation's TTL of 1 s
        r = env.redis()
        seen["kept"] = [k for k in r.scan_iter(match=f"{env.prefix}:idem:*") if not k.endswith(":fp")]
        return real(path, file_type, settings)

    monkeypatch.setattr(jobs_mod, "validate_scan", slow)
    r = submit(client, headers={"Idempotency-Key": "slow-1"})
    assert r.status_code == 202
    assert seen["kept"], "the key's reservation lapsed while its request was still being handled"


# --- quotas ---------------------------------------------------------------------------------------------
def test_uploads_are_refused_when_the_disk_is_short(make_client, env):
    client = make_client(min_free_disk_bytes=10**18)
    r = submit(client)
    assert r.status_code == 507 and error_of(r)["code"] == "insufficient_storage"
    assert "retry-after" in r.headers
    assert queue_depth(env.redis(), env.settings()) == 0


def test_unfinished_jobs_per_key_are_capped(make_client, env):
    client = make_client(max_queued_per_key=2)
    a, b = submit(client).json(), submit(client).json()
    r = submit(client)
    assert r.status_code == 429 and error_of(r)["code"] == "too_many_queued"
    r = client.post("/v1/batches", files=[("scan", ("x.ply", PLY))])
    assert r.status_code == 429
    assert queue_depth(env.redis(), env.settings()) == 2
    client.delete(f"/v1/jobs/{a['id']}")  # canceled: no longer counts
    assert submit(client).status_code == 202
    assert submit(client).status_code == 429
    assert b["status"] == "queued"


@pytest.mark.timeout(180)
def test_the_cap_holds_under_concurrent_submissions(env):
    """24 clients submit at once to a real API with 8 validation threads and a cap of 3: exactly 3 jobs are
    accepted, every other submission is 429 too_many_queued, and 3 messages are queued (the cap is taken
    atomically in Redis with the job's id, not counted first and written later)."""
    import httpx
    from concurrent.futures import ThreadPoolExecutor

    env.vars.update(NFICP_MAX_QUEUED_PER_KEY="3", NFICP_VALIDATION_WORKERS="8", NFICP_RATE_LIMIT_PER_MINUTE="0")
    _, url = env.start_api()
    scan = ply_bytes(blob_points(60_000, seed=3))
    gate = threading.Barrier(24)

    def one(_):
        with httpx.Client(timeout=120) as c:
            gate.wait()
            r = c.post(url + "/v1/jobs", files={"scan": ("scan.ply", scan)})
            return r.status_code, (r.json().get("error") or {}).get("code")

    with ThreadPoolExecutor(24) as pool:
        answers = list(pool.map(one, range(24)))
    assert sorted(answers).count((202, None)) == 3, answers
    assert all(a == (429, "too_many_queued") for a in answers if a[0] != 202), answers
    assert queue_depth(env.redis(), env.settings()) == 3


def test_quota_reservations_are_atomic_in_redis(env):
    """The store's own check-and-reserve, from 40 threads at once on one key: never more than the cap; a
    released reservation (a refused upload) frees its slot; finished jobs and stale reservations are pruned
    when the key looks full."""
    from concurrent.futures import ThreadPoolExecutor

    from jobstore import JobStore, new_id

    store = JobStore(env.redis(), env.prefix)
    gate = threading.Barrier(40)

    def reserve(_):
        job_id = new_id()
        gate.wait()
        return job_id if store.reserve_unfinished("key:a", [job_id], cap=7)[0] else None

    with ThreadPoolExecutor(40) as pool:
        won = [j for j in pool.map(reserve, range(40)) if j]
    assert len(won) == 7
    assert not store.reserve_unfinished("key:a", [new_id()], cap=7)[0]
    assert store.reserve_unfinished("key:b", [new_id() for _ in range(7)], cap=7)[0]  # keys are apart
    store.release_unfinished("key:a", won[0])
    assert store.reserve_unfinished("key:a", [new_id()], cap=7)[0]
    # a job of won[1]'s id that ended is pruned once the key is full; a batch asks for all its slots at once
    store.create(won[1], "register", options={}, inputs=[], principal="key:a")
    store.transition(won[1], "failed", error={"code": "x", "message": "x"})
    assert not store.reserve_unfinished("key:a", [new_id(), new_id()], cap=7)[0]
    assert store.reserve_unfinished("key:a", [new_id()], cap=7)[0]
    # a reservation whose submit died (no record, older than its lifetime) is pruned too
    assert store.reserve_unfinished("key:c", ["0" * 32], cap=1, now=time.time() - 10_000)[0]
    assert store.reserve_unfinished("key:c", [new_id()], cap=1)[0]


def test_partial_uploads_left_by_a_crash_are_swept(client, env):
    from service.jobs import sweep_partial_uploads

    incoming = env.data_dir / "incoming"
    incoming.mkdir(parents=True, exist_ok=True)
    old, fresh = incoming / "dead.part", incoming / "live.part"
    old.write_bytes(b"x" * 100)
    fresh.write_bytes(b"y")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    assert sweep_partial_uploads(client.app.state.svc) == ["dead.part"]
    assert not old.exists() and fresh.exists()


# --- slow checks run off the threadpool that serves polls ------------------------------------------------
def test_validation_runs_on_its_own_threads(client, monkeypatch):
    from service import jobs as jobs_mod

    names = []
    real = jobs_mod.validate_scan

    def spy(*a, **kw):
        names.append(threading.current_thread().name)
        return real(*a, **kw)

    monkeypatch.setattr(jobs_mod, "validate_scan", spy)
    assert submit(client).status_code == 202
    assert client.post("/v1/correspondences", files={"scan_a": ("a.ply", PLY), "scan_b": ("b.ply", PLY)}
                       ).status_code == 202
    assert len(names) == 3 and all(n.startswith("nficp-validate") for n in names), names
