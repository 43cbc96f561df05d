"""Load test of the registration service (plain httpx + asyncio).

Five modes:

  submit        N concurrent clients (default 20) each upload R scans of ~5 MB (a generated binary PLY
                point cloud) to POST /v1/jobs; reports submit latency p50/p90/p99/max and failed requests.
                Closed loop by default (each client sends its next upload when the last is answered);
                ``--interval S``: each client starts an upload every S seconds instead (paced clients).
  sweep         ``submit`` runs, closed loop and paced (``--intervals``), against the service and the floor
                server (``--floor-url``), alternating, ``--repeats`` each; prints a markdown table of medians.
  throughput    submit J small jobs, wait for all of them, report jobs per minute per worker (the worker
                count is read from /readyz).
  floor-server  serve the least a server can do with an upload (write the body to a file, answer 202)
                under the same uvicorn as the service: ``submit`` against it gives this machine's floor.
  stalls        watch a process that only sleeps 1 ms at a time and report the gaps over 20 ms: pauses
                of the machine itself, which no server can hide from its latency percentiles.

  python scripts/load_test.py submit --url http://127.0.0.1:8000 --clients 20 --requests 5 --mb 5
  python scripts/load_test.py throughput --url http://127.0.0.1:8000 --jobs 8 --scan examples/scan.ply
  python scripts/load_test.py floor-server --port 8799 --dir data/floor &
  python scripts/load_test.py sweep --url http://127.0.0.1:8000 --floor-url http://127.0.0.1:8799 --client raw

Only talks to the URL given (keep it on this machine). Jobs it creates are deleted at the end
unless --keep. Exit code 1 if any request failed or a latency target (--p99-ms) was missed.

The submit mode encodes the multipart body once (httpx's own encoder) and sends those same bytes on
every request, so the load generator spends little CPU of its own: on a machine it shares with the
server, that CPU would otherwise be taken from the server being measured. ``--client raw`` goes further:
each client keeps one HTTP/1.1 connection and sends the whole pre-serialised request (request line,
headers, that body) straight from one bytes object, reading back the status and the Content-Length
body (plain http only); the server sees the same bytes either way. It reports its own CPU per request,
and with ``--pids`` (the server's processes; their children are counted too, e.g. uvicorn ``--workers``,
and a Redis) theirs, from /proc: with C ms of CPU per request in all on K cores, N closed-loop clients
cannot see a mean latency below about N x C / K (``cpu_bound_latency_ms``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import socket
import statistics
import sys
import time
import urllib.parse
from pathlib import Path

import httpx
import numpy as np


def make_ply(mb: float, seed: int = 0) -> bytes:
    """A binary PLY point cloud of about ``mb`` megabytes (12 bytes a point): a person-sized ellipsoid."""
    n = int(mb * 1_000_000 / 12)
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    pts = (v * np.array([0.25, 0.85, 0.15]) + np.array([0.0, 0.85, 0.0])).astype("<f4")
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n").encode()
    return head + pts.tobytes()


def _proc_cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of these processes and their children, threads included (Linux /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    seen, todo, total = set(), list(pids), 0
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        try:
            with open(f"/proc/{pid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15 of stat)
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except (OSError, ValueError, IndexError):
            continue
    return total / tick


def _self_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class RawConnection:
    """One keep-alive HTTP/1.1 connection sending a pre-serialised request as is (the socket sends from
    the bytes object, no copy) and reading the status and Content-Length body of the answer."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.sock: socket.socket | None = None
        self.buf = b""

    async def request(self, raw: bytes) -> tuple[int, bytes]:
        loop = asyncio.get_running_loop()
        if self.sock is None:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.setblocking(False)
            await loop.sock_connect(self.sock, (self.host, self.port))
            self.buf = b""
        try:
            await loop.sock_sendall(self.sock, raw)
            buf = self.buf
            while b"\r\n\r\n" not in buf:
                buf += await self._recv(loop)
            head, _, rest = buf.partition(b"\r\n\r\n")
            lines = head.split(b"\r\n")
            status, length, close = int(lines[0].split()[1]), 0, False
            for line in lines[1:]:
                k, _, v = line.partition(b":")
                k = k.strip().lower()
                if k == b"content-length":
                    length = int(v)
                elif k == b"connection" and v.strip().lower() == b"close":
                    close = True
                elif k == b"transfer-encoding":
                    raise ConnectionError("chunked answers are not supported by the raw client")
            while len(rest) < length:
                rest += await self._recv(loop)
        except BaseException:
            self.close()
            raise
        body, self.buf = rest[:length], rest[length:]
        if close:
            self.close()
        return status, body

    async def _recv(self, loop) -> bytes:
        chunk = await loop.sock_recv(self.sock, 1 << 16)
        if not chunk:
            raise ConnectionError("the server closed the connection")
        return chunk

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, int(round(p / 100 * len(xs) + 0.5)) - 1))
    return xs[k]


async def submit_mode(args) -> int:
    out, failures = await run_submit(args)
    print(json.dumps(out, indent=2))
    for f in failures[:5]:
        print("failure:", f, file=sys.stderr)
    return 1 if failures or (args.p99_ms and out["p99_ms"] > args.p99_ms) else 0


async def run_submit(args) -> tuple[dict, list[str]]:
    """One submit run: the figures, and the failures' descriptions."""
    data = make_ply(args.mb)
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    # One multipart body, encoded by httpx, sent as is by every request (see the module docstring).
    encoded = httpx.Request("POST", args.url + "/v1/jobs", files={"scan": ("load.ply", data)},
                            data={"options": json.dumps({"refinement": "none"})})
    body = encoded.read()
    post_headers = {"content-type": encoded.headers["content-type"]}
    url = urllib.parse.urlsplit(args.url)
    if args.client == "raw":
        if url.scheme != "http":
            print("--client raw speaks plain http only", file=sys.stderr)
            return 2
        head = (f"POST {url.path.rstrip('/')}/v1/jobs HTTP/1.1\r\nHost: {url.netloc}\r\n"
                f"Content-Type: {post_headers['content-type']}\r\nContent-Length: {len(body)}\r\n"
                + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n")
        raw_request = head.encode("latin-1") + body
        raw_conns = [RawConnection(url.hostname or "127.0.0.1", url.port or 80) for _ in range(args.clients)]
    pids = [int(p) for p in args.pids.split(",") if p.strip()] if args.pids else []
    lat: list[float] = []
    failures: list[str] = []
    ids: list[str] = []
    limits = httpx.Limits(max_connections=args.clients, max_keepalive_connections=args.clients)
    async with httpx.AsyncClient(base_url=args.url, timeout=120, limits=limits, headers=headers) as client:
        # connection warm-up is not part of the measurement: open every connection first
        if args.client == "raw":
            probe = f"GET {url.path.rstrip('/')}/healthz HTTP/1.1\r\nHost: {url.netloc}\r\n\r\n".encode()
            await asyncio.gather(*(c.request(probe) for c in raw_conns))
        else:
            await asyncio.gather(*(client.get("/healthz") for _ in range(args.clients)))

        async def post(c: int) -> tuple[int, bytes]:
            if args.client == "raw":
                return await raw_conns[c].request(raw_request)
            r = await client.post("/v1/jobs", content=body, headers=post_headers)
            return r.status_code, r.content

        async def one_client(c: int) -> None:
            # Paced clients (--interval) start their uploads on a fixed schedule, spread over the interval
            # so the 20 clients do not fire in step; an upload that runs late delays only that client.
            start = time.perf_counter() + (c / args.clients) * args.interval
            for i in range(args.requests):
                if args.interval > 0:
                    await asyncio.sleep(max(0.0, start + i * args.interval - time.perf_counter()))
                t0 = time.perf_counter()
                try:
                    status, answer = await post(c)
                    dt = time.perf_counter() - t0
                    if status == 202:
                        lat.append(dt)
                        ids.append(json.loads(answer)["id"])
                    else:
                        failures.append(f"{status} {answer[:200]!r}")
                except (httpx.HTTPError, OSError, ValueError) as e:
                    failures.append(f"{e.__class__.__name__}: {e}")

        cpu0, srv0 = _self_cpu_s(), _proc_cpu_s(pids)
        t0 = time.perf_counter()
        await asyncio.gather(*(one_client(c) for c in range(args.clients)))
        wall = time.perf_counter() - t0
        client_cpu, server_cpu = _self_cpu_s() - cpu0, _proc_cpu_s(pids) - srv0
        if args.client == "raw":
            for c in raw_conns:
                c.close()
        if not args.keep:
            for j in ids:
                await client.delete(f"/v1/jobs/{j}")
    out = {
        "mode": "submit", "client": args.client, "clients": args.clients, "requests": args.clients * args.requests,
        "interval_s": args.interval or None,
        "offered_per_s": round(args.clients / args.interval, 1) if args.interval > 0 else None,
        "scan_bytes": len(data), "ok": len(lat), "failed": len(failures),
        "p50_ms": round(1000 * pct(lat, 50), 1), "p90_ms": round(1000 * pct(lat, 90), 1),
        "p99_ms": round(1000 * pct(lat, 99), 1), "max_ms": round(1000 * max(lat), 1) if lat else None,
        "mean_ms": round(1000 * statistics.fmean(lat), 1) if lat else None,
        "wall_s": round(wall, 2), "upload_MB_per_s": round(len(lat) * len(data) / 1e6 / wall, 1),
        "requests_per_s": round(len(lat) / wall, 1),
    }
    n_req = max(1, args.clients * args.requests)
    out["client_cpu_ms_per_request"] = round(1000 * client_cpu / n_req, 1)
    if pids:
        out["server_cpu_ms_per_request"] = round(1000 * server_cpu / n_req, 1)
        cores = os.cpu_count() or 1
        per = (client_cpu + server_cpu) / n_req
        out["cpu_bound_latency_ms"] = round(1000 * args.clients * per / cores, 1)
        out["cores"] = cores
    try:
        out["load_average_1m"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return out, failures


async def sweep_mode(args) -> int:
    """Closed-loop and paced runs against the service and, with --floor-url, the floor server, alternating
    targets run by run so both see the same minutes of this machine; a markdown table of medians."""
    targets = [("service", args.url, args.pids)] + ([("floor", args.floor_url, args.floor_pids)]
                                                     if args.floor_url else [])
    intervals = [float(x) for x in args.intervals.split(",")]
    rows: dict = {}
    for interval in intervals:
        # closed loop: --requests per client; paced: enough uploads for --paced-seconds per client
        per_client = args.requests if interval == 0 else max(args.requests, int(args.paced_seconds / interval))
        for rep in range(args.repeats):
            for name, url, pids in targets:
                run = argparse.Namespace(**{**vars(args), "url": url, "pids": pids, "interval": interval,
                                            "requests": per_client})
                out, failures = await run_submit(run)
                rows.setdefault((interval, name), []).append(out)
                print(f"# {name} interval={interval} run {rep + 1}: p50 {out['p50_ms']} p99 {out['p99_ms']} "
                      f"failed {out['failed']}", file=sys.stderr)
    print(f"| load ({args.clients} clients, {args.mb:g} MB uploads) | server | uploads/s | p50 ms | "
          f"p99 ms, median (runs) | failed | server CPU ms/upload |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    worst = 0
    for (interval, name), outs in rows.items():
        med = lambda k: statistics.median(o[k] for o in outs if o.get(k) is not None)  # noqa: E731
        load = "closed loop" if interval == 0 else f"one upload per client every {interval:g} s"
        cpu = med("server_cpu_ms_per_request") if all("server_cpu_ms_per_request" in o for o in outs) else "-"
        p99s = ", ".join(f"{o['p99_ms']:g}" for o in outs)
        failed = sum(o["failed"] for o in outs)
        worst = max(worst, failed)
        print(f"| {load} | {name} | {med('requests_per_s'):g} | {med('p50_ms'):g} | {med('p99_ms'):g} ({p99s}) "
              f"| {failed} | {cpu} |")
    return 1 if worst else 0


async def throughput_mode(args) -> int:
    data = Path(args.scan).read_bytes()
    name = Path(args.scan).name
    headers = {"X-API-Key": args.api_key} if args.api_key else {}
    async with httpx.AsyncClient(base_url=args.url, timeout=60, headers=headers) as client:
        ready = (await client.get("/readyz")).json()
        workers = int(ready.get("workers") or 0)
        if not workers:
            print("no worker with the engine loaded: start one (nficp worker)", file=sys.stderr)
            return 1
        t0 = time.perf_counter()
        ids = []
        for i in range(args.jobs):
            r = await client.post("/v1/jobs", files={"scan": (name, data)}, data={"options": args.options})
            r.raise_for_status()
            ids.append(r.json()["id"])
        pending, runs, failed = set(ids), [], 0
        deadline = t0 + args.timeout
        while pending and time.perf_counter() < deadline:
            for j in list(pending):
                job = (await client.get(f"/v1/jobs/{j}")).json()
                if job["status"] in ("succeeded", "failed", "canceled"):
                    pending.discard(j)
                    failed += job["status"] != "succeeded"
                    runs.append(job.get("timings", {}).get("run_s"))
            await asyncio.sleep(0.5)
        wall = time.perf_counter() - t0
        if not args.keep:
            for j in ids:
                await client.delete(f"/v1/jobs/{j}")
    done = len(ids) - len(pending)
    runs = [r for r in runs if r]
    out = {"mode": "throughput", "workers": workers, "jobs": len(ids), "finished": done, "failed": failed,
           "wall_s": round(wall, 1), "jobs_per_minute": round(60 * done / wall, 2),
           "jobs_per_minute_per_worker": round(60 * done / wall / workers, 2),
           "median_run_s": round(statistics.median(runs), 2) if runs else None, "options": json.loads(args.options)}
    print(json.dumps(out, indent=2))
    return 1 if pending or failed else 0


def make_floor_app(directory: Path):
    """The least a server can do with an upload: an ASGI app that writes each POSTed body to a file
    under ``directory`` and answers 202 with an id (DELETE /v1/jobs/{id} removes the file, GET answers
    200). No multipart parsing, validation, records or queue. Served by the same uvicorn (httptools,
    uvloop) as the service and measured by the same client, it shows what this machine allows at all."""
    import secrets

    directory.mkdir(parents=True, exist_ok=True)

    async def app(scope, receive, send):
        if scope["type"] == "lifespan":
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})
            return
        status, answer = 200, {}
        fh = None
        if scope["method"] == "POST":
            status, answer = 202, {"id": secrets.token_hex(16)}
            fh = open(directory / answer["id"], "wb", buffering=0)
        elif scope["method"] == "DELETE":
            name = scope["path"].rsplit("/", 1)[-1]
            if len(name) == 32 and name.isalnum():
                (directory / name).unlink(missing_ok=True)
        while True:
            message = await receive()
            if fh is not None and message.get("body"):
                fh.write(message["body"])
            if not message.get("more_body"):
                break
        if fh is not None:
            fh.close()
        body = json.dumps(answer).encode()
        await send({"type": "http.response.start", "status": status, "headers": [
            (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})

    return app


def stalls_mode(args) -> int:
    """How often this machine stops running a process that only sleeps 1 ms at a time: the gaps over
    20 ms in --seconds. Any request in flight across such a gap takes at least that long, whatever the
    server does, so their size and frequency bound the p99 a service on this machine can show."""
    gaps, end = [], time.perf_counter() + args.seconds
    last = time.perf_counter()
    while last < end:
        time.sleep(0.001)
        now = time.perf_counter()
        if now - last > 0.020:
            gaps.append(round(1000 * (now - last), 1))
        last = now
    print(json.dumps({"mode": "stalls", "seconds": args.seconds, "gaps_over_20ms": len(gaps),
                      "gaps_over_100ms": sum(g > 100 for g in gaps), "max_gap_ms": max(gaps, default=0.0),
                      "stalled_share": round(sum(gaps) / 1000 / args.seconds, 4), "gaps_ms": sorted(gaps)}))
    return 0


def floor_server_mode(args) -> int:
    import uvicorn

    uvicorn.run(make_floor_app(Path(args.dir)), host="127.0.0.1", port=args.port, log_level="warning",
                access_log=False)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=["submit", "sweep", "throughput", "floor-server", "stalls"])
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--api-key", default=None)
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--requests", type=int, default=5, help="uploads per client (submit mode)")
    p.add_argument("--mb", type=float, default=5.0, help="size of each generated scan (submit mode)")
    p.add_argument("--p99-ms", type=float, default=100.0, help="fail if p99 exceeds this (0: no target)")
    p.add_argument("--client", choices=["httpx", "raw"], default="httpx",
                   help="httpx.AsyncClient, or one raw keep-alive socket per client (submit mode)")
    p.add_argument("--interval", type=float, default=0.0, help="seconds between the starts of one client's "
                   "uploads (submit mode; 0: closed loop, the next upload as soon as the last is answered)")
    p.add_argument("--pids", default="", help="comma-separated server process ids (children included) whose "
                   "CPU per request to report (submit mode, Linux)")
    p.add_argument("--jobs", type=int, default=8, help="jobs to run (throughput mode)")
    p.add_argument("--scan", default="examples/scan.ply", help="scan to register (throughput mode)")
    p.add_argument("--options", default=json.dumps({"refinement": "chamfer"}), help="job options JSON")
    p.add_argument("--timeout", type=float, default=1800)
    p.add_argument("--keep", action="store_true", help="do not delete the jobs created")
    p.add_argument("--floor-url", default="", help="the floor server to compare with (sweep mode)")
    p.add_argument("--floor-pids", default="", help="the floor server's process ids (sweep mode)")
    p.add_argument("--intervals", default="0,0.5,1,2", help="comma-separated --interval values (sweep mode)")
    p.add_argument("--repeats", type=int, default=3, help="runs per load and server (sweep mode)")
    p.add_argument("--paced-seconds", type=float, default=10.0, help="how long each paced run lasts (sweep mode)")
    p.add_argument("--seconds", type=float, default=20.0, help="how long to watch (stalls mode)")
    p.add_argument("--port", type=int, default=8799, help="port of the floor server (floor-server mode)")
    p.add_argument("--dir", default="data/floor", help="where the floor server writes uploads (floor-server mode)")
    args = p.parse_args(argv)
    if args.mode == "floor-server":
        return floor_server_mode(args)
    if args.mode == "stalls":
        return stalls_mode(args)
    modes = {"submit": submit_mode, "sweep": sweep_mode, "throughput": throughput_mode}
    return asyncio.run(modes[args.mode](args))


if __name__ == "__main__":
    raise SystemExit(main())
