"""The batch client and the job list (issue 9, item 5): ``GET /v1/jobs`` paginates a key's jobs and
hides other keys'; ``nficp submit`` registers a folder of three scans against a real ``nficp serve`` and
a real worker, and finishes although the API is killed and restarted mid-batch."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import httpx
import pytest

from svc_helpers import Proc, blob_points, body_scan_bytes, error_of, free_port, needs_pipeline, ply_bytes


def _submit(client, key: str, seed: int):
    r = client.post("/v1/jobs", files={"scan": (f"s{seed}.ply", ply_bytes(blob_points(500, seed)))},
                    headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_the_list_paginates_newest_first_and_hides_other_keys(make_client):
    client = make_client(api_keys="key-a,key-b")
    a, b = {"X-API-Key": "key-a"}, {"X-API-Key": "key-b"}
    mine = [_submit(client, "key-a", i) for i in range(4)]
    r = client.post("/v1/batches", headers=a, files=[("scan", (f"b{i}.ply", ply_bytes(blob_points(500, 10 + i))))
                                                     for i in range(3)])
    assert r.status_code == 202, r.text
    batch = [j["id"] for j in r.json()["jobs"]]  # created in one instant: the cursor must order them by id
    theirs = [_submit(client, "key-b", 20 + i) for i in range(2)]

    pages, cursor = [], None
    while True:
        r = client.get("/v1/jobs", params={"limit": 3, **({"cursor": cursor} if cursor else {})}, headers=a)
        assert r.status_code == 200, r.text
        pages.append([j["id"] for j in r.json()["jobs"]])
        cursor = r.json()["next_cursor"]
        if not cursor:
            break
    assert [len(p) for p in pages] == [3, 3, 1]
    listed = [i for p in pages for i in p]
    assert sorted(listed) == sorted(mine + batch)                     # each once, none of key-b's
    assert listed[:3] == sorted(batch, reverse=True) and listed[3:] == mine[::-1]  # newest first

    r = client.get("/v1/jobs", headers=b).json()
    assert [j["id"] for j in r["jobs"]] == theirs[::-1] and r["next_cursor"] is None
    client.delete(f"/v1/jobs/{mine[0]}", headers=a)                   # canceled, still listed
    canceled = client.get("/v1/jobs", params={"status": "canceled"}, headers=a).json()
    assert [j["id"] for j in canceled["jobs"]] == [mine[0]] and canceled["next_cursor"] is None
    queued = client.get("/v1/jobs", params={"status": "queued", "limit": 200}, headers=a).json()
    assert len(queued["jobs"]) == 6
    client.app.state.svc.store.delete(mine[1])                          # expired: gone from the list too
    assert mine[1] not in [j["id"] for j in client.get("/v1/jobs", headers=a).json()["jobs"]]

    assert error_of(client.get("/v1/jobs", params={"cursor": "!!"}, headers=a))["code"] == "bad_request"
    assert client.get("/v1/jobs", params={"limit": 0}, headers=a).status_code == 422
    assert client.get("/v1/jobs", params={"status": "nope"}, headers=a).status_code == 422
    assert client.get("/v1/jobs").status_code == 401


def _start_serve(env, port: int) -> Proc:
    p = Proc([sys.executable, "-m", "nficp.cli", "serve", "--port", str(port)], env.env(),
             env.data_dir / f"serve-{len(env.procs)}.log")
    env.procs.append(p)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert p.alive(), p.tail()
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return p
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError("nficp serve did not start:\n" + p.tail())


@needs_pipeline
def test_submit_registers_a_folder_and_survives_an_api_restart(env, tmp_path):
    env.vars.update(NFICP_API_KEYS="k1", NFICP_SERVE_WORKERS="0")   # nficp serve runs the API; the worker apart
    worker = env.start_worker()
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        (scans / f"person{i}.ply").write_bytes(body_scan_bytes(seed=i, n_points=2000))
    (scans / "notes.txt.bak").write_text("not a scan")
    port = free_port()
    api = _start_serve(env, port)
    env.wait_worker_ready(worker)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "nficp.cli", "submit", str(scans), "--url", f"http://127.0.0.1:{port}",
           "--api-key", "k1", "--out", str(out), "--poll", "0.5", "--retry-for", "120",
           "--options", json.dumps({"refinement": "none", "nficp_steps": 5})]
    t0 = time.monotonic()
    client = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env.env())
    r = env.redis()
    owner_keys = lambda: list(r.scan_iter(match=f"{env.prefix}:owner:*"))  # noqa: E731
    while not (owner_keys() and r.zcard(owner_keys()[0]) >= 1):            # the first job exists
        assert client.poll() is None and time.monotonic() - t0 < 60, client.communicate()
        time.sleep(0.02)
    api.kill()                                                              # SIGKILL, mid-batch
    time.sleep(2.0)
    _start_serve(env, port)
    stdout, stderr = client.communicate(timeout=300)
    took = time.monotonic() - t0
    assert client.returncode == 0, stderr[-3000:]
    assert "retrying" in stderr, stderr[-3000:]                            # it did hit the restart
    report = json.loads(stdout)
    assert len(report) == 3 and all(v["status"] == "succeeded" for v in report.values()), report
    for i in range(3):
        d = out / f"person{i}"
        names = {f.name for f in d.iterdir()}
        assert {"result.json", "registered.ply", "correspondences.npz", "view.html"} <= names, names
        assert json.loads((d / "result.json").read_text())["metrics"]["quality"]
    assert not list(out.glob(".*"))                                        # no partial downloads left
    # one job per scan, whatever the retries: the Idempotency-Keys named the jobs already created
    listed = httpx.get(f"http://127.0.0.1:{port}/v1/jobs", headers={"X-API-Key": "k1"}).json()
    assert len(listed["jobs"]) == 3, listed
    # a rerun resumes: everything is downloaded already, nothing is submitted again
    again = subprocess.run(cmd, capture_output=True, text=True, env=env.env(), timeout=120)
    assert again.returncode == 0 and "already downloaded" in again.stderr
    assert len(httpx.get(f"http://127.0.0.1:{port}/v1/jobs", headers={"X-API-Key": "k1"}).json()["jobs"]) == 3
    print(f"batch of 3 with an API restart: {took:.1f} s")


def test_scan_files_and_result_names(tmp_path):
    from nficp.client import result_names, scan_files

    for n in ("a.ply", "a.obj", "b.xyz", "c.txt.bak"):
        (tmp_path / n).write_text("x")
    files = scan_files([str(tmp_path), str(tmp_path / "b.xyz")])
    assert [f.name for f in files] == ["a.obj", "a.ply", "b.xyz"]
    assert sorted(result_names(files).values()) == ["a-obj", "a-ply", "b"]
    assert [f.name for f in scan_files([str(tmp_path / "*.ply")])] == ["a.ply"]
    with pytest.raises(FileNotFoundError):
        scan_files([str(tmp_path / "none-*.ply")])
