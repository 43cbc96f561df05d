"""Shared plumbing of the upload routes: idempotency reservation, streamed parse, threadpool finalize."""

from __future__ import annotations

from typing import Callable

from fastapi import Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from ..errors import APIError
from ..jobs import view
from ..state import ServiceState
from ..uploads import parse_multipart

# While an upload is in flight its key is held briefly; once the job exists the key lasts a day.
_RESERVE_S, _KEEP_S = 300, 86400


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
    s = state.settings
    return parse_multipart(
        request, incoming=state.artifacts.root / "incoming", file_fields=file_fields, text_fields=text_fields,
        max_files=max_files, max_file_bytes=s.max_upload_bytes,
        max_total_bytes=s.max_upload_bytes * max_files + 1_000_000)


async def with_idempotency(state: ServiceState, request: Request, principal: str, target_id: str,
                           replay: Callable[[str], object], work: Callable[[], object]):
    """Run ``work`` once per Idempotency-Key: a retry of a created resource gets ``replay(existing_id)``."""
    key = idempotency_key(request)
    if key is None:
        return await work()
    existing = await run_in_threadpool(state.store.reserve_idempotency, principal, key, target_id, _RESERVE_S)
    if existing is not None:
        found = await run_in_threadpool(replay, existing)
        if found is not None:
            return found
        # Nothing to replay: either the first request is still in flight, or what it created has since
        # expired (retention), in which case the key is free again and this request goes ahead.
        if not await run_in_threadpool(state.store.reclaim_idempotency, principal, key, existing, target_id,
                                       _RESERVE_S, _RESERVE_S):
            raise APIError(409, "in_progress", "a request with this Idempotency-Key is still being handled")
    try:
        out = await work()
    except BaseException:
        await run_in_threadpool(state.store.release_idempotency, principal, key, target_id)
        raise
    await run_in_threadpool(state.store.r.expire, state.store.k("idem", principal, key), _KEEP_S)
    return out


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
