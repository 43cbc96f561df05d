"""Safe defaults (issue 8, item 5): failed authentication is rate limited per client address, the embedded
Redis needs a password, and the API refuses to listen beyond loopback without API keys, however it is
started (`nficp serve`, `uvicorn`, pre-bound sockets, worker processes, a server it cannot tell apart)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import redis
from fastapi.testclient import TestClient

from service.main import create_app
from svc_helpers import ROOT, error_of, free_port

JOB = "/v1/jobs/" + "0" * 32


def _fresh_minute() -> None:
    """The counters are per minute: do not start a count in the last seconds of one."""
    if time.time() % 60 > 55:
        time.sleep(61 - time.time() % 60)


def test_failed_authentication_is_rate_limited_per_address(env):
    app = create_app(env.settings(api_keys="right", auth_failures_per_minute=5, rate_limit_per_minute=0))
    _fresh_minute()
    with TestClient(app, client=("10.0.0.1", 1234)) as guesser, TestClient(app, client=("10.0.0.2", 1)) as other:
        codes = [guesser.get(JOB, headers={"X-API-Key": f"guess{i}"}).status_code for i in range(5)]
        assert codes == [401] * 5
        r = guesser.get(JOB, headers={"Authorization": "Bearer guess5"})
        assert r.status_code == 429 and error_of(r)["code"] == "rate_limited"
        assert 0 < int(r.headers["retry-after"]) <= 60 and "failed authentications" in error_of(r)["message"]
        assert guesser.get(JOB).status_code == 429  # no key at all counts the same
        # blocked means blocked: a right guess from that address is refused too, until the minute ends
        assert guesser.get(JOB, headers={"X-API-Key": "right"}).status_code == 429
        # other addresses are not affected
        assert other.get(JOB, headers={"X-API-Key": "right"}).status_code == 404
        assert other.get(JOB, headers={"X-API-Key": "wrong"}).status_code == 401


def test_failed_authentication_limit_is_on_by_default(env):
    app = create_app(env.settings(api_keys="right"))
    limit = app.state.svc.settings.auth_failures_per_minute
    assert 0 < limit <= 60
    _fresh_minute()
    with TestClient(app) as c:
        codes = [c.get(JOB, headers={"X-API-Key": "wrong"}).status_code for _ in range(limit + 2)]
    assert codes[:limit] == [401] * limit and codes[limit:] == [429, 429]


def test_without_keys_there_is_nothing_to_fail(env):
    app = create_app(env.settings(auth_failures_per_minute=1, rate_limit_per_minute=0))
    with TestClient(app) as c:
        assert [c.get(JOB, headers={"X-API-Key": "x"}).status_code for _ in range(4)] == [404] * 4


# --- the embedded Redis ------------------------------------------------------------------------------------
def test_embedded_redis_requires_its_random_password(tmp_path):
    from jobstore.embedded import EmbeddedRedis

    with EmbeddedRedis(tmp_path / "r") as srv, EmbeddedRedis(tmp_path / "r2", persist=False) as other:
        assert redis.Redis.from_url(srv.url).ping()  # the URL carries the password
        password = redis.connection.parse_url(srv.url)["password"]
        assert len(password) >= 32 and password != redis.connection.parse_url(other.url)["password"]
        anonymous = redis.Redis(host="127.0.0.1", port=srv.port, socket_connect_timeout=2)
        with pytest.raises(redis.AuthenticationError):
            anonymous.ping()
        with pytest.raises(redis.AuthenticationError):
            anonymous.config_set("dir", str(tmp_path))  # the attack: write files where Redis likes
        with pytest.raises(redis.AuthenticationError):
            redis.Redis(host="127.0.0.1", port=srv.port, password="guess").ping()
        # the password is not on the command line (any local user can read that) and its files are private
        cmdline = Path(f"/proc/{srv.proc.pid}/cmdline").read_bytes()
        assert password.encode() not in cmdline
        assert (tmp_path / "r").stat().st_mode & 0o777 == 0o700
        for f in (tmp_path / "r").iterdir():
            assert f.stat().st_mode & 0o077 == 0, f


# --- listening beyond loopback -----------------------------------------------------------------------------
def _serve(tmp_path, host: str, port: int, out, **env_extra) -> subprocess.Popen:
    """`nficp serve` with nothing configured but ``env_extra``, its API alone (no worker)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NFICP_") and k != "REDIS_URL"}
    env.update(NFICP_DATA_DIR=str(tmp_path / "data"), NFICP_SERVE_WORKERS="0", **env_extra)
    code = f"from nficp.serve import serve_main; raise SystemExit(serve_main({host!r}, {port}))"
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=out,
                            stderr=subprocess.STDOUT, text=True)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7", "example.org"])
def test_serve_refuses_public_listen_without_keys(tmp_path, host):
    proc = _serve(tmp_path, host, free_port(), subprocess.PIPE)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2, out
    assert "NFICP_API_KEYS" in out and "NFICP_ALLOW_UNAUTHENTICATED_PUBLIC" in out and host in out
    assert not (tmp_path / "data" / "redis").exists()  # refused before anything started


@pytest.mark.timeout(120)
@pytest.mark.parametrize("host, extra, warns", [
    ("127.0.0.1", {}, False),
    ("0.0.0.0", {"NFICP_API_KEYS": "k1"}, False),
    ("0.0.0.0", {"NFICP_ALLOW_UNAUTHENTICATED_PUBLIC": "1"}, True),
])
def test_serve_starts_where_allowed_and_uses_the_password(tmp_path, host, extra, warns):
    """API + embedded Redis (no worker): it answers through the password-protected Redis, which refuses
    an anonymous connection; an opted-in public listen says so in the log."""
    port = free_port()
    log = tmp_path / "serve.log"
    with open(log, "w") as fh:
        proc = _serve(tmp_path, host, port, fh, **extra)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                r = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2)
                if r.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, log.read_text()
            time.sleep(0.3)
        assert re.search(r"^nficp_broker_up 1\.0$", r.text, re.M), r.text[-2000:]
        text = log.read_text()
        assert ("NFICP_ALLOW_UNAUTHENTICATED_PUBLIC" in text) is warns, text
        redis_port = int(re.search(r"embedded Redis on 127\.0\.0\.1:(\d+)", text).group(1))
        with pytest.raises(redis.AuthenticationError):
            redis.Redis(port=redis_port, socket_connect_timeout=2).ping()
        password = (tmp_path / "data" / "redis" / "redis.conf").read_text().split("requirepass ")[1].split()[0]
        assert password not in text  # never logged
    finally:
        proc.terminate()
        proc.wait(60)


# --- the same rule wherever the app starts: uvicorn itself, pre-bound sockets, servers it cannot tell --------
def _uvicorn(env, args: list[str], out, pass_fds=(), **env_extra) -> subprocess.Popen:
    e = env.env()
    e.update(env_extra)
    return subprocess.Popen([sys.executable, "-m", "uvicorn", "service.main:app", *args, "--log-level", "warning"],
                            cwd=ROOT, env=e, stdout=out, stderr=subprocess.STDOUT, text=True, pass_fds=pass_fds,
                            start_new_session=True)


def _connects(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _wait_healthy(proc: subprocess.Popen, port: int, log: Path, timeout_s: float = 90) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        assert proc.poll() is None, log.read_text()
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.2)


def _outside_address() -> str | None:
    """A non-loopback address of this machine (the one a route out would use), or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the interface
            addr = s.getsockname()[0]
        except OSError:
            return None
    return None if addr.startswith("127.") else addr


@pytest.mark.timeout(120)
@pytest.mark.parametrize("how", ["--host 0.0.0.0", "--host ::", "--fd (a socket bound to 0.0.0.0)",
                                 "--host 0.0.0.0 --workers 2"])
def test_uvicorn_refuses_public_listen_without_keys(env, how):
    """`uvicorn service.main:app --host 0.0.0.0` (or on a socket a supervisor bound, or with worker
    processes) never serves: the app's start refuses, says why, and uvicorn exits without answering."""
    port, fds, sock = free_port(), (), None
    if how.startswith("--fd"):
        sock = socket.socket()
        sock.bind(("0.0.0.0", port))
        sock.listen()
        fds, args = (sock.fileno(),), ["--fd", str(sock.fileno())]
    else:
        args = how.split() + ["--port", str(port)]
    proc = _uvicorn(env, args, subprocess.PIPE, pass_fds=fds)
    try:
        answered = False
        deadline = time.monotonic() + 90
        while proc.poll() is None and time.monotonic() < deadline:
            if not how.startswith("--fd"):  # a pre-bound socket accepts in the kernel: ask HTTP instead
                answered |= _connects(port)
            try:
                answered |= httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=0.5).status_code == 200
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        if proc.poll() is None:  # still serving: stop it (and its worker processes), then fail below
            os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
    finally:
        if sock is not None:
            sock.close()
    assert proc.returncode in (0, 3) and not answered, out[-3000:]  # --workers: its parent stops with 0
    assert "refusing to listen on" in out and "NFICP_API_KEYS" in out and "NFICP_ALLOW_UNAUTHENTICATED_PUBLIC" in out


@pytest.mark.timeout(120)
@pytest.mark.parametrize("host, extra, warns", [
    ("127.0.0.1", {}, False),
    ("0.0.0.0", {"NFICP_API_KEYS": "k1"}, False),
    ("0.0.0.0", {"NFICP_ALLOW_UNAUTHENTICATED_PUBLIC": "1"}, True),
])
def test_uvicorn_serves_where_allowed(env, tmp_path, host, extra, warns):
    port = free_port()
    log = tmp_path / "api.log"
    with open(log, "w") as fh:
        proc = _uvicorn(env, ["--host", host, "--port", str(port)], fh, **extra)
    try:
        _wait_healthy(proc, port, log)
        text = log.read_text()
        assert ("NFICP_ALLOW_UNAUTHENTICATED_PUBLIC=1" in text) is warns, text
        assert "refusing" not in text
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)


@pytest.mark.timeout(120)
def test_a_server_the_app_cannot_tell_apart_still_refuses_outside_requests(env, tmp_path):
    """uvicorn run from a thread (so its signal handler, through which the app finds the address, is not
    installed) on 0.0.0.0 with no keys: the start cannot tell where it listens, so every request that
    arrives on a non-loopback address is 403; loopback ones are served."""
    outside = _outside_address()
    if outside is None:
        pytest.skip("this machine has no non-loopback address to send a request to")
    port = free_port()
    code = ("import threading, uvicorn; t = threading.Thread(target=uvicorn.run, args=('service.main:app',), "
            f"kwargs=dict(host='0.0.0.0', port={port}, log_level='warning')); t.start(); t.join()")
    log = tmp_path / "api.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env.env(), stdout=fh,
                                stderr=subprocess.STDOUT)
    try:
        _wait_healthy(proc, port, log)
        r = httpx.get(f"http://{outside}:{port}/healthz", timeout=5)
        assert r.status_code == 403 and error_of(r)["code"] == "public_listen_refused", r.text
        assert httpx.post(f"http://{outside}:{port}/v1/jobs", timeout=5).status_code == 403
        assert httpx.get(f"http://127.0.0.1:{port}/v1/jobs", timeout=5).status_code == 200
        assert "cannot tell which address" in log.read_text()
    finally:
        proc.terminate()
        proc.wait(30)


def test_the_rule_itself():
    from jobstore.settings import Settings
    from service.listen_guard import is_loopback, refusal

    assert all(is_loopback(h) for h in ("127.0.0.1", "127.8.9.1", "::1", "[::1]", "localhost", "::ffff:127.0.0.1"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "", "10.0.0.1", "example.org", "::ffff:10.0.0.1"))
    none, keys = Settings(api_keys=""), Settings(api_keys="k")
    opted = Settings(api_keys="", allow_unauthenticated_public=True)
    assert refusal("0.0.0.0", none) and refusal("0.0.0.0", keys) is None and refusal("0.0.0.0", opted) is None
    assert refusal("127.0.0.1", none) is None
