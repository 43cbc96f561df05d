"""API keys and per-key rate limiting for /v1 (a FastAPI dependency on the v1 router)."""

from __future__ import annotations

import hashlib
import hmac
import time

import redis
from fastapi import Request

from .errors import APIError


def _digest(s: str) -> str:
    return hashlib.sha256(s.encode()).hexdigest()[:24]


def principal_of(request: Request) -> str:
    """Who is calling: a hash of their API key (keys are never stored), or their address without auth."""
    state = request.app.state.svc
    keys = state.settings.api_key_list
    if not keys:
        return "addr:" + _digest(request.client.host if request.client else "unknown")
    given = request.headers.get("x-api-key")
    auth = request.headers.get("authorization", "")
    if not given and auth.lower().startswith("bearer "):
        given = auth[7:].strip()
    if not given or not any(hmac.compare_digest(given.encode(), k.encode()) for k in keys):
        raise APIError(401, "unauthorized", "a valid API key is required (X-API-Key or Authorization: Bearer)",
                       headers={"WWW-Authenticate": "Bearer"})
    return "key:" + _digest(given)


def rate_limit(state, principal: str) -> None:
    limit = state.settings.rate_limit_per_minute
    if limit <= 0:
        return
    window = int(time.time() // 60)
    key = state.store.k("rl", principal, str(window))
    try:
        pipe = state.redis.pipeline(transaction=False)
        pipe.incr(key)
        pipe.expire(key, 120)
        count = int(pipe.execute()[0])
    except redis.RedisError:
        return  # the broker being down is reported by the route itself; do not turn it into a 429
    if count > limit:
        retry = 60 - int(time.time()) % 60
        raise APIError(429, "rate_limited", f"more than {limit} requests per minute",
                       headers={"Retry-After": str(retry)})


def require_principal(request: Request) -> str:
    principal = principal_of(request)
    rate_limit(request.app.state.svc, principal)
    request.state.principal = principal
    return principal
