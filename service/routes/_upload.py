"""Shared plumbing of the upload routes: idempotency reservation, streamed parse, off-loop finalize."""

from __future__ import annotations

import asyncio
import contextlib
import functools
from concurrent.futures import ThreadPoolExecutor
from typing import Awaitable, Callable

from fastapi import Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from ..errors import APIError
from ..jobs import view
from ..state import ServiceState
from ..uploads import parse_multipart

# While a request is in flight its key is held for _RESERVE_S, renewed every third of that for as long
# as the request takes (a slow upload included); once the job exists the key lasts a day.
_RESERVE_S, _KEEP_S = 30, 86400  # short and renewed while in flight: an API killed mid-upload frees the key in 30 s

_POOLS: dict[int, ThreadPoolExecutor] = {}


async def off_loop(state: ServiceState, fn: Callable, *args):
    """Run ``fn(*args)`` on the API's validation threads: parsing an upload may take seconds, and must not
    hold the threadpool that answers ``/healthz``, job polls and the other sync routes."""
    n = state.settings.validation_workers
    pool = _POOLS.get(n)
    if pool is None:
        pool = _POOLS.setdefault(n, ThreadPoolExecutor(max_workers=n, thread_name_prefix="nficp-validate"))
    return await asyncio.get_running_loop().run_in_executor(pool, functools.partial(fn, *args))


def svc(request: Request) -> ServiceState:
    return request.app.state.svc


def idempotency_key(request: Request) -> str | None:
    key = request.headers.get("idempotency-key")
    if key is None:
        return None
    key = key.strip()
    if not key or len(key) > 200 or not key.isprintable():
        raise APIError(400, "bad_request", "Idempotency-Key must be 1-200 printable characters")
    return key


def multipart_form(state: ServiceState, request: Request, *, file_fields: set[str], text_fields: set[str],
                   max_files: int):
    """A reader of the route's multipart body (see :func:`with_idempotency`)."""
    s = state.settings

    def read(fingerprint: bool):
        return parse_multipart(
            request, incoming=state.artifacts.root / "incoming", file_fields=file_fields,
            text_fields=text_fields, max_files=max_files, max_file_bytes=s.max_upload_bytes,
            max_total_bytes=s.max_upload_bytes * max_files + 1_000_000, keep_free_bytes=s.min_free_disk_bytes,
            fingerprint=fingerprint)
    return read


@contextlib.asynccontextmanager
async def _kept_reserved(state: ServiceState, key: str):
    """Renew a reservation's TTL while the body is read and checked, however long that takes."""
    async def renew():
        while True:
            await asyncio.sleep(_RESERVE_S / 3)
            with contextlib.suppress(Exception):  # a Redis blip: the next round tries again
                await run_in_threadpool(state.store.r.expire, key, _RESERVE_S)

    task = asyncio.create_task(renew())
    try:
        yield
    finally:
        task.cancel()


async def with_idempotency(state: ServiceState, request: Request, principal: str, target_id: str,
                           replay: Callable[[str], object], read: Callable[[bool], Awaitable],
                           work: Callable[[object], Awaitable]):
    """Read the body with ``read(fingerprint)`` and run ``work(body)`` once per Idempotency-Key.

    The key remembers a fingerprint of its request (path, fields and bytes): a retry with the same body
    gets ``replay(existing_id)``, one with a different body 422 ``idempotency_mismatch``. While the first
    request is in flight (however slow its upload) a retry gets 409 ``in_progress``."""
    key = idempotency_key(request)
    if key is None:
        return await _read_and_work(read(False), work)
    idem = state.store.k("idem", principal, key)
    existing = await run_in_threadpool(state.store.reserve_idempotency, principal, key, target_id, _RESERVE_S)
    if existing is not None:
        found = await run_in_threadpool(replay, existing)
        if found is not None:
            body = await read(True)
            body.discard()
            stored = await run_in_threadpool(state.store.r.get, idem + ":fp")
            if stored is not None and stored != body.fingerprint:
                raise APIError(422, "idempotency_mismatch", "this Idempotency-Key was used for a different "
                               "request (other body or fields); use a new key for a new request")
            return found
        # Nothing to replay: either the first request is still in flight, or what it created has since
        # expired (retention), in which case the key is free again and this request goes ahead.
        if not await run_in_threadpool(state.store.reclaim_idempotency, principal, key, existing, target_id,
                                       _RESERVE_S, _RESERVE_S):
            raise APIError(409, "in_progress", "a request with this Idempotency-Key is still being handled")
    holder: dict = {}
    try:
        async with _kept_reserved(state, idem):
            out = await _read_and_work(read(True), work, holder)
    except BaseException:
        await run_in_threadpool(state.store.release_idempotency, principal, key, target_id)
        raise

    def keep():
        pipe = state.store.r.pipeline(transaction=False)
        pipe.expire(idem, _KEEP_S)
        pipe.set(idem + ":fp", holder["body"].fingerprint, ex=_KEEP_S)
        pipe.execute()
    await run_in_threadpool(keep)
    return out


async def _read_and_work(reading: Awaitable, work: Callable[[object], Awaitable], holder: dict | None = None):
    """Await the body, then ``work(body)``; the body's files are discarded if anything fails."""
    body = await reading
    if holder is not None:
        holder["body"] = body
    try:
        return await work(body)
    except BaseException:
        body.discard()
        raise


def caller(request: Request) -> str:
    """The principal ``require_principal`` (a dependency of every /v1 router) found for this request."""
    return request.state.principal


def accepted(view_model, status_code: int = 202) -> JSONResponse:
    """A created resource's view, with ``Location`` pointing at it."""
    return JSONResponse(view_model.model_dump(mode="json"), status_code=status_code,
                        headers={"Location": view_model.links["self"]})


def replay_job(state: ServiceState):
    """How an idempotent retry of a job-creating request is answered: the job it created."""
    def replay(existing: str):
        job = state.store.get(existing)
        return accepted(view(job)) if job else None
    return replay
