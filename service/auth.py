"""API keys, per-key rate limiting and a limit on failed authentications per client address for /v1
(a FastAPI dependency on the v1 routers). The dependency is async: the key check runs on the event loop,
and only the counters (a Redis round trip) go to the threadpool, when there is a limit to count."""

from __future__ import annotations

import hashlib
import hmac
import time

import redis
from fastapi import Request
from starlette.concurrency import run_in_threadpool

from .errors import APIError


def _digest(s: str) -> str:
    return hashlib.sha256(s.encode()).hexdigest()[:24]


def _address(request: Request) -> str:
    return "addr:" + _digest(request.client.host if request.client else "unknown")


def principal_of(request: Request) -> str:
    """Who is calling: a hash of their API key (keys are never stored), or their address without auth."""
    state = request.app.state.svc
    keys = state.settings.api_key_list
    if not keys:
        return _address(request)
    given = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if not given and auth.lower().startswith("bearer "):
        given = auth[7:].strip()
    if not given or not any(hmac.compare_digest(given.encode(), k.encode()) for k in keys):
        raise APIError(401, "unauthorized", "a valid API key is required (X-API-Key or Authorization: Bearer)",
                       headers={"WWW-Authenticate": "Bearer"})
    return "key:" + _digest(given)


def _too_many(message: str) -> APIError:
    return APIError(429, "rate_limited", message, headers={"Retry-After": str(60 - int(time.time()) % 60)})


def _window_counts(state, incr: list[tuple[str, str]], get: list[tuple[str, str]] = ()) -> list[int]:
    """This minute's counters: ``incr`` ones counted up (by this request), ``get`` ones read, in one round
    trip. Redis down: all 0 (the route itself reports the broker; do not turn that into a 429)."""
    window = str(int(time.time() // 60))
    keys_incr = [state.store.k(*name, window) for name in incr]
    keys_get = [state.store.k(*name, window) for name in get]
    try:
        pipe = state.redis.pipeline(transaction=False)
        for key in keys_incr:
            pipe.incr(key)
            pipe.expire(key, 120)
        for key in keys_get:
            pipe.get(key)
        out = pipe.execute()
    except redis.RedisError:
        return [0] * (len(keys_incr) + len(keys_get))
    return [int(v) for v in out[:2 * len(keys_incr):2]] + [int(v or 0) for v in out[2 * len(keys_incr):]]


async def _counts(state, incr: list[tuple[str, str]], get: list[tuple[str, str]] = ()) -> list[int]:
    """:func:`_window_counts` in the threadpool (a Redis round trip), or nothing at all when there is
    nothing to count: a request with no limit to check never leaves the event loop here."""
    if not incr and not get:
        return []
    return await run_in_threadpool(_window_counts, state, incr, get)


async def require_principal(request: Request) -> str:
    """Authenticate (401) and rate limit (429) a /v1 request. Failed authentications are counted per client
    address: past ``auth_failures_per_minute`` every request from it is refused until the minute ends, a
    right key included (so keys cannot be guessed at speed)."""
    state = request.app.state.svc
    s = state.settings
    fail_limit = s.auth_failures_per_minute if s.api_key_list else 0
    failures = ("authfail", _address(request))
    blocked = f"more than {fail_limit} failed authentications per minute from this address"
    try:
        principal = principal_of(request)
    except APIError:
        if fail_limit and (await _counts(state, [failures]))[0] > fail_limit:
            raise _too_many(blocked) from None
        raise
    limit = s.rate_limit_per_minute
    counts = await _counts(state, [("rl", principal)] if limit > 0 else [], [failures] if fail_limit else [])
    if fail_limit and counts[-1] > fail_limit:
        raise _too_many(blocked)
    if limit > 0 and counts[0] > limit:
        raise _too_many(f"more than {limit} requests per minute")
    request.state.principal = principal
    return principal
