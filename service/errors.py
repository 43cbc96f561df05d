"""Every error the API answers is JSON ``{"error": {"code", "message"}}``; nothing bad input does is a 500."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("nficp.api")

_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "conflict", 410: "gone", 413: "too_large",
               415: "unsupported_type", 422: "invalid", 429: "rate_limited", 503: "unavailable",
               507: "insufficient_storage"}


class APIError(Exception):
    def __init__(self, status: int, code: str, message: str, headers: dict | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers


def error_response(status: int, code: str, message: str, headers: dict | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message}}, status_code=status, headers=headers)


def not_found(what: str = "job") -> APIError:
    return APIError(404, "not_found", f"no such {what}")


def install(app: FastAPI) -> None:
    @app.exception_handler(APIError)
    async def _api_error(request: Request, exc: APIError):
        return error_response(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        msg = exc.detail if isinstance(exc.detail, str) else "request refused"
        return error_response(exc.status_code, _HTTP_CODES.get(exc.status_code, "error"), msg,
                              getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        parts = []
        for e in exc.errors()[:5]:
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            parts.append(f"{loc}: {e.get('msg')}" if loc else str(e.get("msg")))
        return error_response(422, "invalid", "; ".join(parts) or "invalid request")

    async def _broker_down(request: Request, exc: Exception):
        log.warning("broker unavailable: %s", exc, extra={"path": request.url.path})
        return error_response(503, "broker_unavailable", "the job store is unreachable; retry later",
                              {"Retry-After": "5"})

    import kombu.exceptions
    import redis

    app.add_exception_handler(redis.RedisError, _broker_down)
    app.add_exception_handler(kombu.exceptions.OperationalError, _broker_down)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        # A bug, not bad input: log it with its traceback, answer JSON all the same.
        log.exception("unhandled error", extra={"path": request.url.path})
        return error_response(500, "internal_error", "internal error")
