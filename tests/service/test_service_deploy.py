"""docker-compose.yml and the Dockerfile (Docker cannot run here): parsed and checked for consistency with
the settings, the README's setup and the CLI; and `nficp serve` itself, end to end, with nothing configured."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
import yaml

from jobstore.settings import Settings
from svc_helpers import ROOT, body_scan_bytes, require_shipped_checkpoint, free_port, needs_pipeline, wait_status

COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
DOCKERFILE = (ROOT / "Dockerfile").read_text()


def _env(svc: dict) -> dict:
    return {k: str(v) for k, v in (svc.get("environment") or {}).items()}


def test_compose_services_and_roles():
    s = COMPOSE["services"]
    assert {"redis", "api", "worker", "worker-gpu"} <= set(s)
    assert s["api"]["command"][:2] == ["nficp", "serve"]
    assert s["worker"]["command"] == ["nficp", "worker"] == s["worker-gpu"]["command"]
    assert s["worker-gpu"]["profiles"] == ["gpu"] and "profiles" not in s["worker"]
    gpu = s["worker-gpu"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert "gpu" in gpu["capabilities"]
    assert _env(s["worker-gpu"])["NFICP_DEVICE"] == "cuda" and _env(s["worker"])["NFICP_DEVICE"] == "cpu"
    # the API container serves only: its workers are the worker services
    assert _env(s["api"])["NFICP_SERVE_WORKERS"] == "0"
    assert any(p.endswith(":8000") for p in s["api"]["ports"]) and "8000" in s["api"]["command"]


def test_compose_redis_persists_and_everyone_uses_it():
    s = COMPOSE["services"]
    cmd = " ".join(s["redis"]["command"])
    assert "--appendonly yes" in cmd
    assert any(v.endswith(":/data") for v in s["redis"]["volumes"])
    for name in ("api", "worker", "worker-gpu"):
        env = _env(s[name])
        url = env.get("REDIS_URL") or env.get("NFICP_BROKER_URL")
        assert url and url.startswith("redis://redis:6379"), name
        assert s[name]["depends_on"]["redis"]["condition"] == "service_healthy"
        # every role sees the same data volume at the configured data dir
        assert f"nficp-data:{env['NFICP_DATA_DIR']}" in s[name]["volumes"], name
        # every NFICP_ variable is a real setting (a typo would be silently ignored)
        fields = {f"NFICP_{k.upper()}" for k in Settings.model_fields} | {"NFICP_BROKER_URL"}
        assert {k for k in env if k.startswith("NFICP_")} <= fields, name
    assert set(COMPOSE["volumes"]) >= {"redis-data", "nficp-data"}
    images = {s[n].get("image") for n in ("api", "worker", "worker-gpu")}
    assert len(images) == 1 and "build" in s["api"]


def test_dockerfile_mirrors_the_readme_setup():
    readme = (ROOT / "README.md").read_text()
    assert "pip install torch==2.13.0" in readme
    lines = [ln.strip() for ln in DOCKERFILE.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    runs = [ln for ln in lines if ln.startswith("RUN ")]
    torch_at = next(i for i, r in enumerate(runs) if "pip install torch==2.13.0" in r)
    proj_at = next(i for i, r in enumerate(runs) if "pip install ." in r)
    assert torch_at < proj_at, "torch first, then the project (the README's order)"
    assert "EXPOSE 8000" in lines
    cmd = next(ln for ln in lines if ln.startswith("CMD "))
    assert json.loads(cmd[4:])[:2] == ["nficp", "serve"]
    env_line = " ".join(ln for ln in lines if ln.startswith("ENV") or ln.startswith("NFICP") or "=" in ln)
    assert "NFICP_DATA_DIR=/data" in env_line
    assert _env(COMPOSE["services"]["worker"])["NFICP_DATA_DIR"] == "/data"


@needs_pipeline
@pytest.mark.timeout(400)
def test_nficp_serve_with_nothing_configured(tmp_path):
    """The one-command default: no REDIS_URL, so an embedded Redis; API and worker; then a clean stop."""
    require_shipped_checkpoint()
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NFICP_") and k != "REDIS_URL"}
    env.update(NFICP_DATA_DIR=str(tmp_path / "data"), NFICP_DEVICE="cpu", NFICP_HEARTBEAT_SECONDS="1",
               NFICP_READINESS_CACHE_SECONDS="0.5", OMP_NUM_THREADS="1")
    code = f"from nficp.serve import serve_main; raise SystemExit(serve_main('127.0.0.1', {port}))"
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 240
        ready = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                ready = httpx.get(url + "/readyz", timeout=2)
                if ready.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        assert ready is not None and ready.status_code == 200, (tmp_path / "serve.log").read_text()[-3000:]
        with httpx.Client(base_url=url, timeout=30) as c:
            r = c.post("/v1/jobs", files={"scan": ("s.ply", body_scan_bytes(0))},
                       data={"options": json.dumps({"refinement": "none", "nficp_steps": 2})})
            assert r.status_code == 202, r.text
            fin = wait_status(c.get, r.json()["id"], {"succeeded", "failed"})
            assert fin["status"] == "succeeded", fin
        assert (tmp_path / "data" / "redis" / "appendonly.aof").exists()  # persisted in the data dir
        assert (tmp_path / "data" / "jobs" / fin["id"] / "registered.ply").exists()
    finally:
        # SIGTERM to `nficp serve` alone (what `docker stop`, systemd or `kill` send), not to its group:
        # it must stop its worker and its Redis itself
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc = None
        log.close()
    assert rc is not None, "serve did not stop on SIGTERM"
    # nothing left behind: the embedded redis-server and the worker stopped with it
    left = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert left == [], left
