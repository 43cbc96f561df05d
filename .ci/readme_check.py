"""CI: the README's install, exactly, serves and runs every README command (stdlib only; curl for HTTP).

1. A fresh venv built by the README's first command, word for word (no dev extras), then the rest of that
   command: ``nficp register examples/scan.ply --out ...`` and its three files.
2. From that venv, the README's other commands: ``--help`` of every command in its table, ``view`` of
   that result, ``correspond``, a one-step ``train`` (and its resume), ``evaluate`` on one scan,
   ``build-body-model`` into a temp file.
3. ``nficp serve`` from that venv with nothing configured (no NFICP_*/REDIS_URL: embedded Redis, the
   default data dir inside a temp working directory, a free port), then the README's curl commands:
   submit examples/scan.ply, poll until it succeeds, download the mesh (a PLY), result and correspondences;
   then ``nficp submit`` (the batch client) of the same scan against it, to a downloaded result.
   The server is always stopped (SIGTERM, then SIGKILL to its process group) and must leave nothing running.

Exits non-zero, saying which step failed and with the tail of its log, on any failure.
Usage: python3 .ci/readme_check.py [--venv DIR] [--skip-install] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
SETUP = "python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 && .venv/bin/pip install -e ."
REGISTER = ".venv/bin/nficp register examples/scan.ply --out out/"
# the README's commands this check runs for real (beyond --help)
RUN = {"register", "correspond", "serve", "worker", "view", "submit", "train", "evaluate", "build-body-model"}
JOB_WAIT_S = 600  # a registration takes ~30-60 s on an idle 2-core CPU, minutes on a busy one
READY_WAIT_S = 300


class Failed(Exception):
    pass


def step(name: str):
    print(f"readme-check: {name}", flush=True)


def tail(path: Path, n: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


def sh(cmd: str, log: Path, cwd: Path = ROOT, env: dict | None = None, timeout: float = 1800) -> None:
    """Run one shell command line, its output into ``log``; fail with the log's tail."""
    t0 = time.monotonic()
    with open(log, "ab") as fh:
        fh.write(f"$ {cmd}\n".encode())
        fh.flush()
        try:
            rc = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    print(f"readme-check:   {cmd}  ({time.monotonic() - t0:.0f} s)", flush=True)
    if rc != 0:
        raise Failed(f"`{cmd}` exited {rc}\n{tail(log)}")


def clean_env() -> dict:
    """The environment of a user who configured nothing: no NFICP_* and no Redis URL."""
    return {k: v for k, v in os.environ.items() if not k.startswith("NFICP_") and k != "REDIS_URL"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def curl(*args: str, timeout: float = 60) -> tuple[int, bytes]:
    """curl ARGS; returns (HTTP status, body). Network errors give status 0."""
    out = subprocess.run(["curl", "-sS", "--max-time", str(int(timeout)), "-w", "\n%{http_code}", *args],
                         capture_output=True)
    body, _, code = out.stdout.rpartition(b"\n")
    return int(code or 0), body


def check_register_outputs(out: Path) -> None:
    result = json.loads((out / "result.json").read_text())
    if "quality" not in result.get("metrics", {}):
        raise Failed(f"{out}/result.json has no metrics.quality: {sorted(result)}")
    check_ply((out / "registered.ply").read_bytes(), out / "registered.ply")
    check_npz(out / "correspondences.npz", {"scan_to_template", "template_to_scan"})


def check_ply(data: bytes, what) -> None:
    if not data.startswith(b"ply\n") or b"end_header" not in data[:4096] or len(data) < 1000:
        raise Failed(f"{what} is not a PLY: {data[:200]!r}")


def check_npz(path: Path, keys: set[str]) -> None:
    with zipfile.ZipFile(path) as z:
        names = {n.removesuffix(".npy") for n in z.namelist()}
    if not keys <= names:
        raise Failed(f"{path} lacks {sorted(keys - names)} (has {sorted(names)})")


def install(venv: Path, log: Path) -> None:
    if SETUP not in README or REGISTER not in README:
        raise Failed("the README's first command changed: update .ci/readme_check.py to match it")
    step(f"the README's setup, exactly, into {venv}")
    shutil.rmtree(venv, ignore_errors=True)
    sh(SETUP.replace(".venv", str(venv)), log)
    # exactly the README's: no dev extras; pytest (a dev extra) must not be there to hide a missing dependency
    sh(f"! {venv}/bin/python -c 'import pytest' 2>/dev/null", log)


def commands(venv: Path, work: Path, log: Path, quick: bool) -> None:
    nficp = f"{venv}/bin/nficp"
    step("the README's commands from that install")
    sh(f"{nficp} --help", log)
    listed = re.findall(r"^\| `nficp ([a-z-]+)", README, re.M)  # the README's table of commands
    for cmd in listed:
        sh(f"{nficp} {cmd} --help", log)
    if set(listed) - RUN:
        print(f"readme-check:   only --help for {sorted(set(listed) - RUN)}: add a run to .ci/readme_check.py")
    if RUN - set(listed):
        raise Failed(f"README no longer lists {sorted(RUN - set(listed))}: update .ci/readme_check.py")
    env = clean_env()
    out = work / "out"
    sh(REGISTER.replace(".venv/bin/nficp", nficp).replace("out/", str(out)), log, env=env)
    check_register_outputs(out)
    sh(f"{nficp} view {out} --scan examples/scan.ply --out {work / 'view.html'}", log, env=env)
    page = (work / "view.html").read_text()
    if "<html" not in page.lower() or len(page) < 10_000:
        raise Failed(f"nficp view wrote no page: {page[:300]!r}")
    if quick:
        return
    sh(f"{nficp} correspond examples/scan.ply examples/scan.ply --out {work / 'match'}", log, env=env)
    check_npz(work / "match" / "matches.npz", {"a_to_b", "b_to_a"})
    run = work / "train"
    sh(f"{nficp} train --out {run} --steps 1 --batch 1 --ema 0.5 > {work / 'train1.json'}", log, env=env)
    sh(f"{nficp} train --out {run} --steps 2 --batch 1 --ema 0.5 > {work / 'train2.json'}", log, env=env)
    resumed = json.loads((work / "train2.json").read_text())
    if resumed.get("steps") != 2 or resumed.get("ema") != 0.5 or not (run / "lvd16.pt").is_file():  # resumed at step 1, averaging
        raise Failed(f"nficp train did not resume to step 2: {resumed}")
    sh(f"{nficp} evaluate --scans 1 --kinds clean --json > {work / 'eval.json'}", log, env=env)
    json.loads((work / "eval.json").read_text())
    sh(f"{nficp} build-body-model --out {work / 'body.npz'} --samples 64", log, env=env)
    check_npz(work / "body.npz", {"v_template", "shapedirs", "J_regressor", "weights", "f"})


def serve(venv: Path, work: Path, log: Path) -> None:
    """`nficp serve` with nothing configured, then the README's curl commands against it."""
    port = free_port()
    home = work / "serve"  # the default data dir (`data`) lands here
    home.mkdir()
    scan = ROOT / "examples" / "scan.ply"
    url = f"http://127.0.0.1:{port}"
    step(f"nficp serve --port {port} from that install, nothing configured")
    fh = open(log, "ab")
    proc = subprocess.Popen([f"{venv}/bin/nficp", "serve", "--port", str(port)], cwd=home, env=clean_env(),
                            stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    t0 = time.monotonic()
    try:
        while True:
            code, _ = curl(f"{url}/readyz", timeout=5)
            if code == 200:
                break
            if proc.poll() is not None:
                raise Failed(f"nficp serve exited {proc.returncode} before it was ready\n{tail(log)}")
            if time.monotonic() - t0 > READY_WAIT_S:
                raise Failed(f"/readyz not 200 after {READY_WAIT_S} s (last {code})\n{tail(log)}")
            time.sleep(1)
        print(f"readme-check:   ready after {time.monotonic() - t0:.0f} s", flush=True)
        # the README's curl commands, as written there (but for the port)
        code, body = curl("-F", f"scan=@{scan}", "-F", 'options={"refinement": "chamfer"}', f"{url}/v1/jobs")
        if code != 202:
            raise Failed(f"POST /v1/jobs answered {code}: {body[:500]!r}")
        job_id = json.loads(body)["id"]
        t1 = time.monotonic()
        while True:
            code, body = curl(f"{url}/v1/jobs/{job_id}", timeout=10)
            status = json.loads(body).get("status") if code == 200 else None
            if status == "succeeded":
                break
            if status in ("failed", "canceled") or code not in (200, 0):
                raise Failed(f"job {job_id}: HTTP {code}: {body[:1000]!r}\n{tail(log)}")
            if time.monotonic() - t1 > JOB_WAIT_S:
                raise Failed(f"job {job_id} still {status} after {JOB_WAIT_S} s\n{tail(log)}")
            time.sleep(2)
        print(f"readme-check:   job succeeded after {time.monotonic() - t1:.0f} s", flush=True)
        mesh = work / "registered.ply"
        code, _ = curl("-o", str(mesh), f"{url}/v1/jobs/{job_id}/mesh")
        if code != 200:
            raise Failed(f"GET /v1/jobs/{job_id}/mesh answered {code}")
        check_ply(mesh.read_bytes(), "the downloaded mesh")
        code, body = curl(f"{url}/v1/jobs/{job_id}/result")
        if code != 200 or "quality" not in json.loads(body).get("metrics", {}):
            raise Failed(f"GET /v1/jobs/{job_id}/result answered {code}: {body[:300]!r}")
        code, _ = curl("-o", str(work / "corr.npz"), f"{url}/v1/jobs/{job_id}/correspondences")
        if code != 200:
            raise Failed(f"GET /v1/jobs/{job_id}/correspondences answered {code}")
        check_npz(work / "corr.npz", {"scan_to_template", "template_to_scan"})
        # the README's batch client against the same server
        sh(f"{venv}/bin/nficp submit {scan} --url {url} --out {work / 'submitted'} "
           f"--options '{{\"refinement\": \"none\"}}' --retry-for 60", log, env=clean_env(), timeout=JOB_WAIT_S)
        check_register_outputs(work / "submitted" / "scan")
    finally:
        proc.send_signal(signal.SIGTERM)  # serve alone: it must stop its worker and its Redis itself
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            pass
        left = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True).stdout.split()
        if left or proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        fh.close()
    if left:
        raise Failed(f"nficp serve left processes running after SIGTERM: {left}\n{tail(log)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--venv", default="/tmp/nficp-readme-venv")
    ap.add_argument("--skip-install", action="store_true", help="reuse --venv as it is")
    ap.add_argument("--quick", action="store_true", help="register and serve only")
    args = ap.parse_args()
    venv = Path(args.venv)
    work = Path(tempfile.mkdtemp(prefix="nficp-readme-"))
    log = work / "log.txt"
    t0 = time.monotonic()
    try:
        if not args.skip_install:
            install(venv, log)
        commands(venv, work, log, args.quick)
        serve(venv, work, log)
    except Failed as e:
        print(f"readme-check: FAILED after {time.monotonic() - t0:.0f} s: {e}", file=sys.stderr, flush=True)
        return 1
    print(f"readme-check: passed in {time.monotonic() - t0:.0f} s (log {log})", flush=True)
    shutil.rmtree(work / "serve", ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
