"""Completion callbacks: a signed POST to a job's ``callback_url`` once the job ends (succeeded, failed or
canceled), retried with backoff, only ever to hosts the operator allows.

Who sends: the worker, right after it wrote the job's final state (:func:`job_ended` wakes a dispatcher
thread of that process, so the task does not wait on the receiver), and every API process's
housekeeping round (:func:`deliver_due`, every 30 s), which also covers jobs that ended elsewhere
(canceled through the API, failed by the reaper). Pending callbacks are the ``callbacks`` sorted set of
the job store (score: when to look next); a delivery holds a short lock per job and the entry leaves the
set on the receiver's 2xx, so any number of senders deliver each callback once (should a sender die
between the receiver's 2xx and its bookkeeping, the callback is sent again: receivers dedupe on
``X-Nficp-Delivery``, the job id).

The request: ``POST <callback_url>`` with a JSON body ``{"event": "job.<status>", "job": {...}}`` and

- ``X-Nficp-Event``: ``job.succeeded``, ``job.failed`` or ``job.canceled``
- ``X-Nficp-Delivery``: the job id (the same on every retry)
- ``X-Nficp-Timestamp``: Unix seconds when this try was signed
- ``X-Nficp-Signature``: ``sha256=`` + hex HMAC-SHA256, keyed with ``NFICP_CALLBACK_SECRET``, of
  ``<timestamp>.<body>`` (the timestamp's digits, a dot, the raw body bytes). Check it with
  :func:`verify_signature`, and refuse old timestamps (replays).

Which hosts: ``NFICP_CALLBACK_HOSTS`` (names, IPs or ``*.example.com``); any other is refused at submit
(422 ``callback_not_allowed``), and so is an allowed host that resolves to a private, loopback,
link-local or otherwise non-public address unless ``NFICP_CALLBACK_ALLOW_PRIVATE`` is set. The check is
made again before every try (DNS may have changed); redirects are not followed.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import json
import logging
import os
import secrets
import socket
import threading
import time
from urllib.parse import urlsplit

from .records import TERMINAL, JobStore

log = logging.getLogger("nficp.callbacks")

MAX_URL = 2000
LOCK_EXTRA_S = 5.0  # a delivery's lock outlives its request timeout by this much
RECHECK_S = 30.0    # a pending job not ended yet is looked at again after this (the worker wakes it sooner)


class CallbackRefused(ValueError):
    """A callback URL this service will not call: ``code`` is ``bad_callback_url`` or ``callback_not_allowed``."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def _host_allowed(host: str, allowed: list[str]) -> bool:
    host = host.lower().rstrip(".")
    for pat in allowed:
        pat = pat.lower().rstrip(".")
        if host == pat or (pat.startswith("*.") and host.endswith(pat[1:]) and len(host) > len(pat) - 1):
            return True
    return False


def _addresses(host: str, port: int) -> list[str]:
    try:
        return sorted({info[4][0] for info in socket.getaddrinfo(host, port, proto=socket.IPPROTO_TCP)})
    except (socket.gaierror, UnicodeError) as e:
        raise CallbackRefused("callback_not_allowed", f"the callback host {host!r} does not resolve ({e})") from None


def check_url(url: str, settings) -> str:
    """``url`` if this service may call it, else :class:`CallbackRefused` (blocking: it resolves the host)."""
    url = (url or "").strip()
    if not url or len(url) > MAX_URL or not url.isprintable():
        raise CallbackRefused("bad_callback_url", f"callback_url must be 1-{MAX_URL} printable characters")
    try:
        parts = urlsplit(url)
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError as e:
        raise CallbackRefused("bad_callback_url", f"callback_url is not a URL ({e})") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise CallbackRefused("bad_callback_url", "callback_url must be an http:// or https:// URL with a host")
    if parts.username is not None or parts.password is not None:
        raise CallbackRefused("bad_callback_url", "callback_url must not carry credentials (user:password@)")
    allowed = settings.callback_host_list
    if not allowed:
        raise CallbackRefused("callback_not_allowed", "this service sends no callbacks (NFICP_CALLBACK_HOSTS is "
                              "empty)")
    if not _host_allowed(parts.hostname, allowed):
        raise CallbackRefused("callback_not_allowed", f"callbacks to {parts.hostname!r} are not allowed by this "
                              "service (NFICP_CALLBACK_HOSTS)")
    if not settings.callback_allow_private:
        inner = [a for a in _addresses(parts.hostname, port) if not ipaddress.ip_address(a.split("%")[0]).is_global]
        if inner:
            raise CallbackRefused("callback_not_allowed", f"the callback host {parts.hostname!r} resolves to a "
                                  f"non-public address ({inner[0]}); NFICP_CALLBACK_ALLOW_PRIVATE allows that")
    return url


def sign(secret: str, timestamp: int, body: bytes) -> str:
    mac = hmac.new(secret.encode(), str(int(timestamp)).encode() + b"." + body, hashlib.sha256)
    return "sha256=" + mac.hexdigest()


def verify_signature(secret: str, timestamp: str, body: bytes, signature: str, tolerance_s: float = 300.0,
                     now: float | None = None) -> bool:
    """What a receiver checks: the signature matches and the timestamp is recent."""
    try:
        ts = int(timestamp)
    except (TypeError, ValueError):
        return False
    if abs((time.time() if now is None else now) - ts) > tolerance_s:
        return False
    return hmac.compare_digest(sign(secret, ts, body), signature or "")


def payload(job) -> dict:
    return {"event": f"job.{job.status}", "job": {
        "id": job.id, "kind": job.kind, "status": job.status, "created_at": job.created_at,
        "finished_at": job.finished_at, "error": job.error, "timings": job.timings, "result": job.result,
        "checkpoint_id": job.checkpoint_id, "batch_id": job.batch_id, "url": f"/v1/jobs/{job.id}"}}


def delivery(job) -> dict | None:
    """What the job view says of a job's callback (``service.schemas.CallbackDelivery``); None without one.
    ``pending``: not tried yet (the job has not ended, or its first try is due)."""
    if not job.callback_url:
        return None
    return {"status": job.callback_status or "pending", "attempts": job.callback_attempts,
            "last_error": job.callback_error, "delivered_at": job.callback_delivered_at}


def _key(store: JobStore, *parts: str) -> str:
    return store.k("callbacks", *parts)


def _deliver(store: JobStore, settings, job_id: str, http) -> str:
    """One try for one job, under its lock: ``delivered``, ``retry``, ``gave_up``, ``busy`` or ``skip``."""
    lock, token = _key(store, "lock", job_id), secrets.token_hex(8)
    if not store.r.set(lock, token, nx=True, px=int((settings.callback_timeout_seconds + LOCK_EXTRA_S) * 1000)):
        return "busy"
    try:
        if store.r.zscore(_key(store), job_id) is None:  # delivered by another sender meanwhile
            return "skip"
        job = store.get(job_id)
        if job is None or not job.callback_url:
            store.r.zrem(_key(store), job_id)
            return "skip"
        if job.status not in TERMINAL:
            store.r.zadd(_key(store), {job_id: time.time() + RECHECK_S})
            return "skip"
        attempt = job.callback_attempts + 1
        outcome, why = _post(settings, job, http)
        if outcome == "delivered":
            store.update(job_id, callback_status="delivered", callback_attempts=attempt,
                         callback_delivered_at=time.time(), callback_error=None)
            store.r.zrem(_key(store), job_id)
            log.info("callback delivered", extra={"job_id": job_id, "attempt": attempt})
            return "delivered"
        if outcome == "refused" or attempt >= settings.callback_max_attempts:
            store.update(job_id, callback_status="failed", callback_attempts=attempt, callback_error=why)
            store.r.zrem(_key(store), job_id)
            log.warning("callback given up: %s", why, extra={"job_id": job_id, "attempt": attempt})
            return "gave_up"
        delay = min(settings.callback_backoff_seconds * 2 ** (attempt - 1), 3600.0)
        store.update(job_id, callback_status="retrying", callback_attempts=attempt, callback_error=why)
        store.r.zadd(_key(store), {job_id: time.time() + delay})
        log.info("callback failed (%s); next try in %.0f s", why, delay, extra={"job_id": job_id})
        return "retry"
    finally:
        store.r.eval("if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end "
                     "return 0", 1, lock, token)


def _post(settings, job, http) -> tuple[str, str]:
    """POST the signed payload: ``("delivered", "")``, ``("retry", why)`` or ``("refused", why)``."""
    try:
        url = check_url(job.callback_url, settings)
    except CallbackRefused as e:
        return "refused", e.message
    body = json.dumps(payload(job), separators=(",", ":"), default=str).encode()
    ts = int(time.time())
    headers = {"Content-Type": "application/json", "User-Agent": "nficp-callback/1",
               "X-Nficp-Event": f"job.{job.status}", "X-Nficp-Delivery": job.id, "X-Nficp-Timestamp": str(ts),
               "X-Nficp-Signature": sign(settings.callback_secret, ts, body)}
    try:
        resp = http.post(url, content=body, headers=headers)
    except Exception as e:  # noqa: BLE001 - unreachable, timed out, reset: all worth another try
        return "retry", f"{type(e).__name__}"
    if 200 <= resp.status_code < 300:
        return "delivered", ""
    return "retry", f"HTTP {resp.status_code}"


def deliver_due(store: JobStore, settings, now: float | None = None, limit: int = 100) -> dict[str, str]:
    """Try every pending callback that is due (and whose job has ended); returns {job id: outcome}."""
    if not settings.callback_host_list:
        return {}
    import httpx

    due = store.r.zrangebyscore(_key(store), "-inf", time.time() if now is None else now, start=0, num=limit)
    if not due:
        return {}
    with httpx.Client(timeout=settings.callback_timeout_seconds, follow_redirects=False) as http:
        return {job_id: _deliver(store, settings, job_id, http) for job_id in due}


class Dispatcher:
    """A thread of one process that delivers due callbacks every ``every_s`` and at once when woken."""

    def __init__(self, store: JobStore, settings, every_s: float = 5.0):
        self.store, self.settings, self.every_s = store, settings, every_s
        self.wake = threading.Event()
        self.thread = threading.Thread(target=self._run, name="callbacks", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while True:
            self.wake.wait(self.every_s)
            self.wake.clear()
            try:
                deliver_due(self.store, self.settings)
            except Exception:  # Redis away: the next round tries again
                log.warning("callback round failed", exc_info=True)


_dispatchers: dict[int, Dispatcher] = {}


def job_ended(store: JobStore, settings, job_id: str) -> None:
    """Called once a job's final state is written: its callback (if any) is due now, and this process's
    dispatcher delivers it in the background (retries included)."""
    if not settings.callback_host_list:
        return
    try:
        if store.r.zscore(_key(store), job_id) is None:
            return  # no callback for this job (or already delivered)
        store.r.zadd(_key(store), {job_id: time.time()}, xx=True)
    except Exception:  # Redis away: the API's housekeeping round delivers it later
        log.warning("could not schedule the callback", extra={"job_id": job_id}, exc_info=True)
        return
    d = _dispatchers.get(os.getpid())
    if d is None or not d.thread.is_alive():
        d = _dispatchers[os.getpid()] = Dispatcher(store, settings)
    d.wake.set()
