"""docker-compose.yml and the Dockerfile (Docker cannot run here): parsed and checked for consistency with
the settings, the README's setup and the CLI; and `nficp serve` itself, end to end, with nothing configured."""

from __future__ import annotations

import json
import os
import re
import shutil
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
# read from the environment by the engine itself (model/runtime.py), not a Settings field
ENGINE_VARS = {"NFICP_THREADS"}


def _env(svc: dict) -> dict:
    return {k: str(v) for k, v in (svc.get("environment") or {}).items()}


def _instructions() -> list[tuple[str, str]]:
    """The Dockerfile's instructions (continuation lines joined, comments dropped) as (INSTRUCTION, rest)."""
    out, pending = [], ""
    for line in DOCKERFILE.splitlines():
        if not pending and (not line.strip() or line.strip().startswith("#")):
            continue
        pending += line.rstrip()
        if pending.endswith("\\"):
            pending = pending[:-1] + " "
            continue
        word, _, rest = pending.strip().partition(" ")
        out.append((word.upper(), " ".join(rest.split())))
        pending = ""
    return out


def _compose_default(value: str, given: dict | None = None) -> str:
    """What compose makes of ``${VAR:-default}`` / ``${VAR?error}`` with the variables ``given``."""
    m = re.fullmatch(r"\$\{(\w+)(:-|\?)([^}]*)\}", value)
    if not m:
        return value
    name, op, arg = m.groups()
    given = given or {}
    if op == "?" and name not in given:
        raise LookupError(arg)
    return given.get(name, arg) if op == ":-" else given[name]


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
        fields = {f"NFICP_{k.upper()}" for k in Settings.model_fields} | {"NFICP_BROKER_URL"} | ENGINE_VARS
        assert {k for k in env if k.startswith("NFICP_")} <= fields, name
    assert set(COMPOSE["volumes"]) >= {"redis-data", "nficp-data"}
    # the API and the CPU worker share the CPU image; the GPU worker has the CUDA build of the same Dockerfile
    assert s["api"]["image"] == s["worker"]["image"] != s["worker-gpu"]["image"]
    assert "build" in s["api"] and "build" not in s["worker"] and s["worker-gpu"]["build"]["context"] == "."


def test_compose_redis_refuses_writes_when_full_instead_of_evicting():
    cmd = [_compose_default(str(a)) for a in COMPOSE["services"]["redis"]["command"]]
    assert cmd[cmd.index("--maxmemory-policy") + 1] == "noeviction"
    assert re.fullmatch(r"\d+(gb|mb)", cmd[cmd.index("--maxmemory") + 1])


def test_compose_api_needs_keys_or_the_explicit_opt_in():
    """The API listens on 0.0.0.0 in its container, published on every interface: compose refuses to start
    without NFICP_API_KEYS, and with them empty `nficp serve` refuses unless the opt-in is set."""
    from service.listen_guard import refusal

    api = COMPOSE["services"]["api"]
    host = api["command"][api["command"].index("--host") + 1]
    env = _env(api)

    def settings(given: dict) -> Settings:
        resolved = {k: _compose_default(v, given) for k, v in env.items() if k.startswith("NFICP_")}
        return Settings(**{k[len("NFICP_"):].lower(): v for k, v in resolved.items()})

    with pytest.raises(LookupError, match="NFICP_API_KEYS"):
        settings({})
    assert refusal(host, settings({"NFICP_API_KEYS": "k1,k2"})) is None
    assert "NFICP_API_KEYS" in refusal(host, settings({"NFICP_API_KEYS": ""}))
    assert refusal(host, settings({"NFICP_API_KEYS": "", "NFICP_ALLOW_UNAUTHENTICATED_PUBLIC": "1"})) is None
    assert "NFICP_ALLOW_UNAUTHENTICATED_PUBLIC=1" in (ROOT / "docker-compose.yml").read_text()


def test_compose_health_stop_grace_and_threads():
    s = COMPOSE["services"]
    check = " ".join(s["api"]["healthcheck"]["test"])
    assert "http://127.0.0.1:8000/healthz" in check and s["api"]["healthcheck"]["retries"] >= 1
    for name in ("worker", "worker-gpu"):
        w = s[name]
        assert w["healthcheck"] == {"disable": True}, name  # the image's check probes the API's HTTP port
        # `docker stop` must let the running job end: longer than a job may run (its hard time limit)
        grace = w["stop_grace_period"]
        seconds = int(grace[:-1]) * {"s": 1, "m": 60, "h": 3600}[grace[-1]]
        limit = Settings(**{k[len("NFICP_"):].lower(): v for k, v in _env(w).items()
                            if k.startswith("NFICP_") and k not in ENGINE_VARS and k != "NFICP_BROKER_URL"})
        assert seconds > limit.task_time_limit, name
        # each worker uses a set number of cores, so scaled workers do not oversubscribe them
        env = _env(w)
        assert int(_compose_default(env["NFICP_THREADS"])) >= 1
        assert env["OMP_NUM_THREADS"] == env["NFICP_THREADS"], name
    assert 'os.environ.get("NFICP_THREADS")' in (ROOT / "model" / "runtime.py").read_text()  # the engine reads it
    # (model.runtime.cpu_threads; its behaviour: tests/test_nearest.py, without torch in this process)


def test_dockerfile_mirrors_the_readme_setup():
    readme = (ROOT / "README.md").read_text()
    assert "pip install torch==2.13.0" in readme
    ins = _instructions()
    runs = [rest for word, rest in ins if word == "RUN"]
    torch_at = next(i for i, r in enumerate(runs) if "pip install torch==2.13.0" in r)
    proj_at = next(i for i, r in enumerate(runs) if "pip install ." in r)
    assert torch_at < proj_at, "torch first, then the project (the README's order)"
    assert ("EXPOSE", "8000") in ins
    cmd = [rest for word, rest in ins if word == "CMD"]
    assert len(cmd) == 1 and json.loads(cmd[0])[:2] == ["nficp", "serve"]
    env_line = " ".join(rest for word, rest in ins if word == "ENV")
    assert "NFICP_DATA_DIR=/data" in env_line
    assert _env(COMPOSE["services"]["worker"])["NFICP_DATA_DIR"] == "/data"


def test_dockerfile_cpu_torch_by_default_cuda_by_build_arg():
    ins = _instructions()
    args = dict(rest.split("=", 1) for word, rest in ins if word == "ARG")
    assert args["TORCH_INDEX"] == "https://download.pytorch.org/whl/cpu"  # the CPU build, by default
    torch_run = next(rest for word, rest in ins if word == "RUN" and "torch==2.13.0" in rest)
    assert '--index-url "${TORCH_INDEX}"' in torch_run
    arg_at = next(i for i, (w, r) in enumerate(ins) if w == "ARG" and r.startswith("TORCH_INDEX="))
    assert arg_at > next(i for i, (w, _) in enumerate(ins) if w == "FROM")  # in scope of the build stage
    s = COMPOSE["services"]
    assert "args" not in (s["api"]["build"] if isinstance(s["api"]["build"], dict) else {})
    gpu_index = s["worker-gpu"]["build"]["args"]["TORCH_INDEX"]
    assert gpu_index == "https://pypi.org/simple"  # PyPI's Linux torch wheels are the CUDA build


def test_dockerfile_healthcheck_probes_the_api():
    ins = _instructions()
    hc = [rest for word, rest in ins if word == "HEALTHCHECK"]
    assert len(hc) == 1 and "--interval=" in hc[0] and "--start-period=" in hc[0]
    probe = json.loads(hc[0][hc[0].index("CMD ") + 4:])
    assert probe[0] == "python" and "http://127.0.0.1:8000/healthz" in probe[-1]
    assert ("EXPOSE", "8000") in ins


def _ignored(path: str, patterns: list[str]) -> bool:
    """Docker's .dockerignore rule, as far as these patterns go: a path is out when it or a folder above
    it matches a pattern (``**/`` matching any depth)."""
    from fnmatch import fnmatch

    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    return any(fnmatch(p, pat) or (pat.startswith("**/") and fnmatch(p.rsplit("/", 1)[-1], pat[3:]))
               for pat in patterns for p in prefixes)


def test_dockerignore_keeps_the_tree_out_but_not_what_the_install_needs():
    patterns = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    assert not any(p.startswith("!") for p in patterns)
    for out in (".git/HEAD", ".venv/bin/python", "runs/train/last.pt", "data/jobs/x/scan.ply",
                "model/__pycache__/x.pyc", "nficp.egg-info/PKG-INFO", ".pytest_cache/v"):
        assert _ignored(out, patterns), out
    needed = ["pyproject.toml", "README.md", "model/checkpoints/lvd16.pt", "model/assets/anny_smpl.npz"]
    needed += [f"{pkg}/__init__.py" for pkg in ("model", "worker", "service", "jobstore", "nficp")]
    for keep in needed:
        assert (ROOT / keep).exists(), keep
        assert not _ignored(keep, patterns), keep


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose is not installed here")
def test_compose_file_is_valid_and_needs_keys():
    env = {k: v for k, v in os.environ.items() if not k.startswith("NFICP_")}
    cmd = ["docker-compose", "--profile", "gpu", "config"]
    refused = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    assert refused.returncode != 0 and "NFICP_API_KEYS" in refused.stderr
    ok = subprocess.run(cmd, cwd=ROOT, env=dict(env, NFICP_API_KEYS="k1"), capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    resolved = yaml.safe_load(ok.stdout)["services"]
    assert resolved["api"]["environment"]["NFICP_API_KEYS"] == "k1"
    assert {"redis", "api", "worker", "worker-gpu"} <= set(resolved)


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
