"""Completion callbacks (issue 9, item 6): a job's callback arrives once, signed (HMAC-SHA256 over the
timestamp and the body), from a real worker; a failed try is retried with backoff; a host the operator
did not allow, or one resolving to a private address without the opt-in, is refused at submit."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from jobstore.callbacks import _host_allowed, deliver_due, verify_signature
from svc_helpers import blob_points, body_scan_bytes, error_of, needs_pipeline, ply_bytes, wait_status

SECRET = "s3cret-for-tests"


class Receiver:
    """A tiny HTTP server in a thread that records every POST; ``fail_first`` tries answer 503."""

    def __init__(self, fail_first: int = 0):
        self.requests: list[dict] = []
        self.fail_first = fail_first
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                body = self.rfile.read(int(self.headers.get("content-length", 0)))
                outer.requests.append({"headers": {k.lower(): v for k, v in self.headers.items()}, "body": body,
                                       "path": self.path, "at": time.time()})
                self.send_response(503 if len(outer.requests) <= outer.fail_first else 204)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hooks/nficp"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def wait_for(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.requests) < n and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(self.requests) >= n, f"{len(self.requests)} of {n} callbacks after {timeout_s} s"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def receiver():
    r = Receiver()
    yield r
    r.close()


def check_signed(req: dict, job_id: str, status: str) -> dict:
    """The documented check, done by hand: HMAC-SHA256(secret, "<timestamp>.<body>"), recent timestamp."""
    h = req["headers"]
    expected = "sha256=" + hmac.new(SECRET.encode(), h["x-nficp-timestamp"].encode() + b"." + req["body"],
                                    hashlib.sha256).hexdigest()
    assert hmac.compare_digest(expected, h["x-nficp-signature"])
    assert verify_signature(SECRET, h["x-nficp-timestamp"], req["body"], h["x-nficp-signature"])
    assert not verify_signature("another-secret", h["x-nficp-timestamp"], req["body"], h["x-nficp-signature"])
    assert not verify_signature(SECRET, h["x-nficp-timestamp"], req["body"] + b" ", h["x-nficp-signature"])
    assert abs(time.time() - int(h["x-nficp-timestamp"])) < 120
    assert h["x-nficp-delivery"] == job_id and h["x-nficp-event"] == f"job.{status}"
    body = json.loads(req["body"])
    assert body["event"] == f"job.{status}" and body["job"]["id"] == job_id and body["job"]["status"] == status
    return body


def _post(client, url, **headers):
    return client.post("/v1/jobs", files={"scan": ("s.ply", ply_bytes(blob_points(500)))},
                       data={"callback_url": url}, headers=headers)


def test_callbacks_to_hosts_not_allowed_are_refused_at_submit(make_client):
    off = make_client()
    r = _post(off, "https://hooks.example.com/x")
    assert r.status_code == 422 and error_of(r)["code"] == "callback_not_allowed"  # callbacks are off
    c = make_client(callback_hosts="127.0.0.1,localhost,*.example.com", callback_secret=SECRET)
    for url, code in [("https://hooks.example.org/x", "callback_not_allowed"),   # not in the list
                      ("http://127.0.0.1:9/x", "callback_not_allowed"),          # allowed, but loopback
                      ("http://localhost:9/x", "callback_not_allowed"),          # resolves to loopback
                      ("http://10.0.0.8/x", "callback_not_allowed"),             # not in the list either
                      ("ftp://hooks.example.com/x", "bad_callback_url"),
                      ("http://user:pw@hooks.example.com/x", "bad_callback_url"),
                      ("not a url", "bad_callback_url")]:
        r = _post(c, url)
        assert r.status_code == 422 and error_of(r)["code"] == code, (url, r.text)
    assert c.get("/v1/jobs").json()["jobs"] == []                                  # nothing was created
    ok = make_client(callback_hosts="127.0.0.1", callback_secret=SECRET, callback_allow_private=True)
    assert _post(ok, "http://127.0.0.1:9/x").status_code == 202                   # the explicit opt-in
    assert _host_allowed("a.hooks.example.com", ["*.example.com"]) and not _host_allowed("example.com.evil.io",
                                                                                          ["*.example.com"])
    with pytest.raises(ValueError, match="CALLBACK_SECRET"):
        from jobstore.settings import Settings

        Settings(callback_hosts="hooks.example.com", callback_secret="")


@needs_pipeline
def test_a_callback_arrives_once_signed_and_a_failed_try_is_retried(env, receiver, make_client):
    env.vars.update(NFICP_CALLBACK_HOSTS="127.0.0.1", NFICP_CALLBACK_ALLOW_PRIVATE="1",
                    NFICP_CALLBACK_SECRET=SECRET, NFICP_CALLBACK_BACKOFF_SECONDS="0.5")
    worker = env.start_worker()
    api_proc, url = env.start_api()
    api = httpx.Client(base_url=url, timeout=30)
    r = api.post("/v1/jobs", files={"scan": ("person.ply", body_scan_bytes(seed=3, n_points=2000))},
                 data={"callback_url": receiver.url, "options": json.dumps({"refinement": "none", "nficp_steps": 5})})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    env.wait_worker_ready(worker)
    wait_status(api.get, job_id, {"succeeded", "failed"}, timeout_s=240)
    receiver.wait_for(1, 30)                       # sent by the worker once the final state was written
    body = check_signed(receiver.requests[0], job_id, "succeeded")
    assert body["job"]["result"]["metrics"]["quality"] and receiver.requests[0]["path"] == "/hooks/nficp"
    # whoever sweeps next (an API's housekeeping, another worker) sends nothing more
    from jobstore import JobStore

    js, settings = JobStore(env.redis(), env.prefix), env.settings()
    assert deliver_due(js, settings, now=time.time() + 3600) == {}
    time.sleep(1.0)
    assert len(receiver.requests) == 1

    # a canceled job, its receiver down for the first try: retried after the backoff, delivered once; with
    # worker and API stopped, and an in-process app (no housekeeping), this test is the only sender
    worker.stop()
    api_proc.stop()
    api = make_client()
    receiver.fail_first, receiver.requests[:] = 1, []
    r = api.post("/v1/jobs", files={"scan": ("s.ply", ply_bytes(blob_points(500)))},
                 data={"callback_url": receiver.url})
    job2 = r.json()["id"]
    assert api.delete(f"/v1/jobs/{job2}").json()["status"] == "canceled"
    assert deliver_due(js, settings) == {job2: "retry"}                      # 503: another try later
    assert deliver_due(js, settings) == {}                                   # not due yet (backoff)
    time.sleep(0.6)
    assert deliver_due(js, settings) == {job2: "delivered"}
    assert deliver_due(js, settings, now=time.time() + 3600) == {}
    assert len(receiver.requests) == 2 and receiver.requests[1]["at"] - receiver.requests[0]["at"] >= 0.4
    for req in receiver.requests:
        check_signed(req, job2, "canceled")
    assert js.r.hget(js.k("job", job2), "callback_status") == "delivered"
    assert js.r.hget(js.k("job", job2), "callback_attempts") == "2"


def test_the_job_view_shows_the_callbacks_delivery(receiver, make_client):
    """pending until tried, retrying with the attempts and the last error after a failed try, delivered
    with its time after a 2xx, failed once the tries are used up; null for a job without a callback."""
    c = make_client(callback_hosts="127.0.0.1", callback_secret=SECRET, callback_allow_private=True,
                    callback_backoff_seconds=0.2, callback_max_attempts=2)
    store, settings = c.app.state.svc.store, c.app.state.svc.settings

    def callback_of(job_id):
        r = c.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        listed = [j for j in c.get("/v1/jobs").json()["jobs"] if j["id"] == job_id]
        assert listed and listed[0]["callback"] == r.json()["callback"]   # the listing says the same
        return r.json()["callback"]

    plain = c.post("/v1/jobs", files={"scan": ("s.ply", ply_bytes(blob_points(500)))}).json()["id"]
    assert callback_of(plain) is None
    receiver.fail_first = 1
    job = _post(c, receiver.url).json()["id"]
    assert callback_of(job) == {"status": "pending", "attempts": 0, "last_error": None, "delivered_at": None}
    assert c.delete(f"/v1/jobs/{job}").json()["callback"]["status"] == "pending"
    assert deliver_due(store, settings) == {job: "retry"}
    assert callback_of(job) == {"status": "retrying", "attempts": 1, "last_error": "HTTP 503",
                                "delivered_at": None}
    time.sleep(0.3)
    before = time.time()
    assert deliver_due(store, settings) == {job: "delivered"}
    cb = callback_of(job)
    assert cb["status"] == "delivered" and cb["attempts"] == 2 and cb["last_error"] is None
    assert before <= cb["delivered_at"] <= time.time() and len(receiver.requests) == 2

    receiver.fail_first = 10                                                # the receiver keeps failing
    lost = _post(c, receiver.url).json()["id"]
    c.delete(f"/v1/jobs/{lost}")
    assert deliver_due(store, settings) == {lost: "retry"}
    time.sleep(0.3)
    assert deliver_due(store, settings) == {lost: "gave_up"}
    assert callback_of(lost) == {"status": "failed", "attempts": 2, "last_error": "HTTP 503", "delivered_at": None}
