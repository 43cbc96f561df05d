"""The FastAPI app. ``create_app()`` builds one from settings; ``app`` is the default for uvicorn.

This process never imports torch: uploads are validated with ``model.scan_io`` (numpy/trimesh) and jobs
are sent to workers by task name.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import time

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from jobstore.logs import configure_logging

from . import errors, listen_guard
from .metrics import build_registry
from .routes import batches, correspondences, health, jobs, listing, view
from .settings import Settings, get_settings
from .state import ServiceState

log = logging.getLogger("nficp.api")

DESCRIPTION = """Registers 3D human scans: upload a scan, poll the job, fetch the registered body model,
mesh and per-point correspondences. Every error is JSON `{"error": {"code", "message"}}`."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    configure_logging(settings.log_level)
    import model.scan_io  # noqa: F401  (the upload validator: load it now, not on the first upload)
    state = ServiceState.build(settings)

    @contextlib.asynccontextmanager
    async def lifespan(_app):
        # Without API keys, never serve beyond loopback unless opted in: raising here makes uvicorn exit
        # (status 3) before it binds, however the app was started.
        listen_guard.check_startup(settings)
        # Everything loaded so far (FastAPI, pydantic, Celery, numpy, trimesh...) lives as long as the
        # process: keep it out of the collector's full passes, which otherwise walk those objects and
        # stall every request in flight for 30-55 ms now and then (measured here under upload load).
        gc.freeze()
        task = asyncio.create_task(_housekeeping(state))
        try:
            yield
        finally:
            task.cancel()

    app = FastAPI(title="nficp registration service", version="1.0.0", description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.svc = state
    app.state.metrics_registry, submit_hist = build_registry(state)
    errors.install(app)
    if settings.cors_origin_list:  # off unless origins are configured
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origin_list,
                           allow_methods=["GET", "POST", "DELETE"], allow_headers=["*"])

    app.add_middleware(AccessLog, submit_hist=submit_hist)
    if listen_guard.refusal("0.0.0.0", settings):  # no keys, no opt-in: refuse what comes in from outside
        app.add_middleware(listen_guard.LocalAddressGuard)

    for r in (jobs.router, listing.router, view.router, batches.router, correspondences.router, health.router):
        app.include_router(r)
    _document_form_schemas(app)
    return app


class AccessLog:
    """Times every request (the ``nficp_submit_seconds`` histogram for accepted submits) and logs it.

    Plain ASGI, not ``@app.middleware("http")``: Starlette's BaseHTTPMiddleware runs every chunk of a
    request body through a task group of its own, which cost ~5 ms of CPU per 5 MB upload here (a third
    of the API's CPU per submit). The duration is taken when the response starts, as ``call_next`` did.
    """

    def __init__(self, app, submit_hist):
        self.app, self.submit_hist = app, submit_hist

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        started: dict = {}

        async def send_timed(message):
            if message["type"] == "http.response.start" and not started:
                started.update(status=message["status"], dt=time.perf_counter() - t0)
            await send(message)

        await self.app(scope, receive, send_timed)
        if not started:
            return
        status, dt = started["status"], started["dt"]
        if scope["method"] == "POST" and status == 202:
            self.submit_hist.observe(dt)
        path = scope["path"]
        if path not in ("/healthz", "/readyz", "/metrics"):
            log.info("request", extra={"method": scope["method"], "path": path, "status_code": status,
                                       "duration_ms": round(dt * 1000, 1)})


async def _housekeeping(state: ServiceState, every_s: float = 30.0) -> None:
    """Jobs recorded by an API process that died before sending their message get it sent here, jobs
    past their retention are deleted (records and files), and so are uploads a crash left half-written;
    running jobs whose run died (lapsed lease) are requeued or failed, as the workers do too."""
    from starlette.concurrency import run_in_threadpool

    from .jobs import expire_finished, sweep_outbox, sweep_partial_uploads

    while True:
        for chore in (sweep_outbox, expire_finished, sweep_partial_uploads, ServiceState.reap_lapsed,
                      ServiceState.deliver_callbacks):
            try:
                await run_in_threadpool(chore, state)
            except Exception:  # the broker may be down; try again next round
                log.warning("%s failed", chore.__name__, exc_info=True)
        await asyncio.sleep(every_s)


def _document_form_schemas(app: FastAPI) -> None:
    """The upload routes parse their bodies themselves (streaming); put the models they accept into the
    OpenAPI components so the document names them."""
    from fastapi.openapi.utils import get_openapi

    from .schemas import CorrespondenceFromJobs, JobOptions

    def openapi():
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        comps = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in (JobOptions, CorrespondenceFromJobs):
            schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in schema.pop("$defs", {}).items():
                comps.setdefault(name, sub)
            comps[model.__name__] = schema
        app.openapi_schema = doc
        return doc

    app.openapi = openapi


def __getattr__(name: str):
    # ``service.main:app`` for uvicorn, built on first use so importing this module needs no Redis config.
    if name == "app":
        global app
        app = create_app()
        return app
    raise AttributeError(name)
