"""A Python client of the registration service's HTTP API (v1), on httpx; ``nficp submit`` is built on it.

    from nficp.client import Client, submit_many
    c = Client("http://127.0.0.1:8000", api_key="...")
    job = c.wait(c.submit("scan.ply")["id"])
    c.download(job, "out/scan")                      # result.json, registered.ply, correspondences.npz...
    submit_many(c, ["scans/"], "out")                # a folder or globs: upload all, wait, download all

Every request is retried, with backoff, on connection errors, 429/502/503/504 (``Retry-After`` honoured)
and 409 ``in_progress``, for up to ``retry_for`` seconds: a batch survives the API restarting. A submit
carries an ``Idempotency-Key`` derived from the file (its path and a hash of its bytes), so a retry, or a
rerun of the same batch within a day, names the job already created instead of a second one.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import random
import re
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Iterator

import httpx

from jobstore.storage import SCAN_TYPES

TERMINAL = ("succeeded", "failed", "canceled")
RETRY_STATUS = (429, 502, 503, 504)
NOT_ARTIFACTS = ("self", "batch")  # links of a job view that are not files to download


class APIError(Exception):
    """A refusal of the API (its ``{"error": {"code", "message"}}``), or no answer within ``retry_for``."""

    def __init__(self, status: int, code: str, message: str):
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message = status, code, message


def idempotency_key(path: Path) -> str:
    """A stable key per file: SHA-256 of its absolute path and of its bytes (same file, same key)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return "nficp-submit-" + hashlib.sha256(f"{Path(path).resolve()}\0{h.hexdigest()}".encode()).hexdigest()[:48]


class Client:
    def __init__(self, url: str, api_key: str | None = None, *, timeout: float = 120.0, retry_for: float = 300.0,
                 transport: httpx.BaseTransport | None = None, on_retry: Callable[[str], None] | None = None):
        headers = {"X-API-Key": api_key} if api_key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout, transport=transport)
        self.retry_for = retry_for
        self.on_retry = on_retry  # told why, before each wait

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- transport -------------------------------------------------------------------------------------
    def request(self, method: str, path: str, *, body: Callable[[], dict] | None = None, **kw) -> httpx.Response:
        """One API call, retried as the module says; ``body()`` gives fresh request arguments (files
        reopened) for each try. Returns the 2xx response; raises :class:`APIError` otherwise."""
        deadline, delay = time.monotonic() + self.retry_for, 0.5
        while True:
            wait = None
            try:
                resp = self.http.request(method, path, **kw, **(body() if body else {}))
            except httpx.TransportError as e:  # refused, reset, timed out: the API may be restarting
                wait, why = delay, f"{type(e).__name__}: {e}"
            else:
                if resp.status_code < 400:
                    return resp
                err = _error_of(resp)
                if resp.status_code not in RETRY_STATUS and not (resp.status_code == 409 and err.code == "in_progress"):
                    raise err
                wait, why = _retry_after(resp, delay), str(err)
            if time.monotonic() + wait > deadline:
                raise APIError(0, "unreachable", f"{method} {path}: gave up after {self.retry_for:.0f} s ({why})")
            if self.on_retry:
                self.on_retry(f"{method} {path}: {why}; retrying in {wait:.1f} s")
            time.sleep(wait * random.uniform(0.8, 1.2))
            delay = min(delay * 2, 10.0)

    # --- jobs ------------------------------------------------------------------------------------------
    def submit(self, scan: str | os.PathLike, options: dict | None = None, callback_url: str | None = None,
               key: str | None = None) -> dict:
        """Upload one scan; returns the job (``202``). ``key``: the Idempotency-Key (default: from the file)."""
        path = Path(scan)
        fields = {}
        if options:
            fields["options"] = json.dumps(options)
        if callback_url:
            fields["callback_url"] = callback_url
        handles = []

        def body():
            for fh in handles:
                fh.close()
            handles[:] = [open(path, "rb")]
            return {"files": {"scan": (path.name, handles[0], "application/octet-stream")}, "data": fields}
        try:
            return self.request("POST", "/v1/jobs", body=body,
                                headers={"Idempotency-Key": key or idempotency_key(path)}).json()
        finally:
            for fh in handles:
                fh.close()

    def job(self, job_id: str) -> dict:
        return self.request("GET", f"/v1/jobs/{job_id}").json()

    def wait(self, job_id: str, poll_s: float = 2.0, timeout_s: float | None = None) -> dict:
        """Poll until the job has ended (succeeded, failed or canceled); returns its view."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            job = self.job(job_id)
            if job["status"] in TERMINAL:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s} s")
            time.sleep(poll_s)

    def download(self, job: dict, out_dir: str | os.PathLike) -> list[Path]:
        """Every artifact the succeeded job links to (result, mesh, correspondences, view...) into
        ``out_dir``, each under the name the API gives it; written to a temporary name, then moved."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = []
        for name, link in job["links"].items():
            if name in NOT_ARTIFACTS:
                continue
            resp = self.request("GET", link)
            fname = _filename(resp) or f"{name}{_suffix(resp)}"
            tmp = out / f".{fname}.part"
            tmp.write_bytes(resp.content)
            os.replace(tmp, out / fname)
            written.append(out / fname)
        return written

    def jobs(self, status: str | None = None, limit: int = 50, cursor: str | None = None) -> dict:
        """One page of ``GET /v1/jobs``: ``{"jobs": [...], "next_cursor": ...}``."""
        params = {k: v for k, v in {"status": status, "limit": limit, "cursor": cursor}.items() if v is not None}
        return self.request("GET", "/v1/jobs", params=params).json()

    def iter_jobs(self, status: str | None = None, page_size: int = 100) -> Iterator[dict]:
        """All the caller's jobs, newest first, page by page."""
        cursor = None
        while True:
            page = self.jobs(status, page_size, cursor)
            yield from page["jobs"]
            cursor = page["next_cursor"]
            if not cursor:
                return


def _error_of(resp: httpx.Response) -> APIError:
    try:
        err = resp.json()["error"]
        return APIError(resp.status_code, str(err["code"]), str(err["message"]))
    except (ValueError, KeyError, TypeError):
        return APIError(resp.status_code, "http_error", resp.text[:200])


def _retry_after(resp: httpx.Response, default: float) -> float:
    try:
        return max(0.1, min(float(resp.headers.get("retry-after", default)), 60.0))
    except ValueError:
        return default


def _filename(resp: httpx.Response) -> str | None:
    m = re.search(r'filename="?([^";]+)"?', resp.headers.get("content-disposition", ""))
    name = Path(m.group(1)).name if m else None
    return name if name and not name.startswith(".") else None


def _suffix(resp: httpx.Response) -> str:
    ctype = resp.headers.get("content-type", "")
    return ".html" if "html" in ctype else ".json" if "json" in ctype else ".bin"


# --- batches -------------------------------------------------------------------------------------------
def scan_files(patterns: Iterable[str]) -> list[Path]:
    """Files named, folders (their scans, by extension, not recursive) and globs, in order, without repeats."""
    out: list[Path] = []
    for pat in patterns:
        p = Path(pat)
        if p.is_dir():
            found = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower().lstrip(".") in SCAN_TYPES)
        elif p.is_file():
            found = [p]
        else:
            found = sorted(Path(f) for f in glob.glob(pat, recursive=True) if Path(f).is_file())
            if not found:
                raise FileNotFoundError(f"no scan matches {pat!r}")
        out += [f for f in found if f.resolve() not in {o.resolve() for o in out}]
    return out


def result_names(files: list[Path]) -> dict[Path, str]:
    """The folder of each scan's result: its stem, or stem-ext when two scans share a stem."""
    stems = [f.stem for f in files]
    return {f: f.stem if stems.count(f.stem) == 1 else f"{f.stem}-{f.suffix.lstrip('.').lower()}" for f in files}


class Progress:
    """A one-line progress bar on stderr (a line per change when stderr is not a terminal)."""

    def __init__(self, total: int, stream=None):
        self.total, self.stream = total, stream or sys.stderr
        self.tty = self.stream.isatty()

    def show(self, uploaded: int, done: int, failed: int, note: str = "") -> None:
        width = 24
        filled = int(width * done / max(1, self.total))
        line = (f"[{'#' * filled}{'.' * (width - filled)}] uploaded {uploaded}/{self.total}, "
                f"done {done}/{self.total}" + (f", failed {failed}" if failed else "") + (f"  {note}" if note else ""))
        self.stream.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")


def submit_many(client: Client, patterns: Iterable[str], out_dir: str | os.PathLike, options: dict | None = None,
                callback_url: str | None = None, poll_s: float = 2.0, progress: Progress | None = None) -> dict:
    """Upload every scan, wait for all, download each result into ``out_dir/<scan-name>/``.

    Resumable: a scan whose folder already holds ``result.json`` is skipped, and a rerun's uploads carry
    the same Idempotency-Keys, so they name the jobs already created. Returns ``{scan: {"job", "status",
    "dir" or "error"}}``."""
    files = scan_files(patterns)
    names = result_names(files)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bar = progress or Progress(len(files))
    report: dict[str, dict] = {}
    pending: dict[str, Path] = {}  # job id -> scan
    done = failed = uploaded = 0
    for f in files:
        if (out / names[f] / "result.json").is_file():
            report[str(f)] = {"status": "succeeded", "dir": str(out / names[f]), "skipped": True}
            uploaded, done = uploaded + 1, done + 1
            bar.show(uploaded, done, failed, f"{f.name}: already downloaded")
            continue
        try:
            job = client.submit(f, options, callback_url)
        except APIError as e:
            report[str(f)] = {"status": "refused", "error": f"{e.code}: {e.message}"}
            failed += 1
            bar.show(uploaded, done, failed, f"{f.name}: refused ({e.code})")
            continue
        uploaded += 1
        pending[job["id"]] = f
        report[str(f)] = {"job": job["id"], "status": job["status"]}
        bar.show(uploaded, done, failed, f"{f.name}: job {job['id'][:8]}")
    while pending:
        for job_id, f in list(pending.items()):
            job = client.job(job_id)
            if job["status"] not in TERMINAL:
                continue
            entry = report[str(f)]
            entry["status"] = job["status"]
            if job["status"] == "succeeded":
                final = out / names[f]
                tmp = out / f".{names[f]}.partial"
                client.download(job, tmp)
                if final.exists():
                    import shutil

                    shutil.rmtree(final)
                os.replace(tmp, final)
                entry["dir"] = str(final)
                done += 1
            else:
                entry["error"] = (job.get("error") or {}).get("code", job["status"])
                failed += 1
            del pending[job_id]
            bar.show(uploaded, done, failed, f"{f.name}: {job['status']}")
        if pending:
            time.sleep(poll_s)
    bar.end()
    return report
