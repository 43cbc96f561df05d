from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from ..metrics import render
from ..schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, summary="The API process is alive")
def healthz():
    return Health(status="ok")


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}},
            summary="Broker reachable and a worker with the engine loaded answering (503 otherwise)")
async def readyz(request: Request):
    r = await run_in_threadpool(request.app.state.svc.readiness)
    return JSONResponse(Readiness(**r).model_dump(mode="json"), status_code=200 if r["ready"] else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(request: Request):
    body, ctype = await run_in_threadpool(render, request.app)
    return Response(body, media_type=ctype)
