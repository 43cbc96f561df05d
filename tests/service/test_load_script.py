"""scripts/load_test.py against a real API subprocess (uvicorn) and a real Redis: both clients, tiny scans.

No worker: the submit mode only needs jobs to be accepted (and deletes them afterwards).
"""

from __future__ import annotations

import importlib.util
import json

import httpx
import pytest

from svc_helpers import ROOT


def _load_script():
    spec = importlib.util.spec_from_file_location("load_test", ROOT / "scripts" / "load_test.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("client", ["httpx", "raw"])
def test_submit_mode_reports_latency_and_cpu(env, capsys, client) -> None:
    api, url = env.start_api()
    lt = _load_script()
    rc = lt.main(["submit", "--url", url, "--clients", "3", "--requests", "2", "--mb", "0.05", "--p99-ms", "0",
                  "--client", client, "--pids", str(api.p.pid)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out
    assert (out["client"], out["requests"], out["ok"], out["failed"]) == (client, 6, 6, 0)
    assert out["p50_ms"] > 0 and out["p99_ms"] >= out["p50_ms"]
    assert out["server_cpu_ms_per_request"] > 0 and out["client_cpu_ms_per_request"] >= 0
    assert out["cpu_bound_latency_ms"] > 0
    # the same bytes as an ordinary multipart upload: the API stored valid scans, and the jobs were deleted
    r = env.redis()
    ids = [k.rsplit(":", 1)[1] for k in r.scan_iter(match=f"{env.prefix}:job:*") if k.count(":") == 2]
    assert len(ids) == 6
    with httpx.Client(base_url=url) as c:
        for j in ids:
            job = c.get(f"/v1/jobs/{j}").json()
            assert job["inputs"][0]["points"] == int(0.05 * 1_000_000 / 12) and job["files_deleted"], job


def test_submit_mode_fails_on_refused_requests_and_missed_target(env, capsys) -> None:
    _, url = env.start_api()
    lt = _load_script()
    # a 1 ms p99 target is missed on any machine: exit code 1, but every request was accepted
    rc = lt.main(["submit", "--url", url, "--clients", "2", "--requests", "1", "--mb", "0.05", "--p99-ms", "0.001",
                  "--client", "raw"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 1 and out["failed"] == 0
    # scans over the API's cap are refused (413): counted as failures, exit code 1
    env.vars["NFICP_MAX_UPLOAD_BYTES"] = "1000"
    _, small = env.start_api()
    rc = lt.main(["submit", "--url", small, "--clients", "2", "--requests", "1", "--mb", "0.05", "--p99-ms", "0"])
    captured = capsys.readouterr()
    assert rc == 1 and json.loads(captured.out)["failed"] == 2 and "413" in captured.err


def test_paced_clients_against_the_floor_server(tmp_path, capsys) -> None:
    """The floor server stores what it is sent and forgets it on DELETE; paced clients keep their schedule."""
    import socket
    import subprocess
    import sys
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    store = tmp_path / "floor"
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "load_test.py"), "floor-server",
                             "--port", str(port), "--dir", str(store)])
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(url + "/healthz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline and proc.poll() is None, "floor server did not start"
            time.sleep(0.2)
        lt = _load_script()
        t0 = time.perf_counter()
        rc = lt.main(["submit", "--url", url, "--clients", "2", "--requests", "3", "--mb", "0.05", "--p99-ms", "0",
                      "--client", "raw", "--interval", "0.2", "--keep"])
        wall = time.perf_counter() - t0
        out = json.loads(capsys.readouterr().out)
        assert rc == 0 and (out["ok"], out["failed"]) == (6, 0), out
        assert out["offered_per_s"] == 10.0 and wall >= 0.4  # three starts 0.2 s apart per client
        kept = sorted(store.iterdir())
        sizes = {f.stat().st_size for f in kept}  # the whole multipart body of each upload, as sent
        assert len(kept) == 6 and len(sizes) == 1 and sizes.pop() > int(0.05 * 1_000_000 / 12) * 12
        for f in kept:
            assert httpx.delete(f"{url}/v1/jobs/{f.name}").status_code == 200
        assert not list(store.iterdir())
        # the sweep: closed loop and paced runs against two servers (here the same one), one table
        rc = lt.main(["sweep", "--url", url, "--floor-url", url, "--clients", "2", "--requests", "2", "--mb", "0.05",
                      "--client", "raw", "--intervals", "0,0.1", "--repeats", "2", "--paced-seconds", "0.3"])
        table = capsys.readouterr().out.strip().splitlines()
        assert rc == 0 and len(table) == 2 + 2 * 2, table  # header, rule, (closed, paced) x (service, floor)
        assert "closed loop" in table[2] and "every 0.1 s" in table[-1] and table[-1].split("|")[2].strip() == "floor"
        assert not list(store.iterdir())  # every run deleted what it uploaded
    finally:
        proc.terminate()
        proc.wait(10)
