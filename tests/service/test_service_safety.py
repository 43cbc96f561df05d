"""Safe defaults (issue 8, item 5): failed authentication is rate limited per client address, the embedded
Redis needs a password, and `nficp serve` refuses to listen beyond loopback without API keys."""

from __future__ import annotations

import os
import re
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
