from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse

from ..auth import require_principal
from ..result_page import PAGE_HEADERS, result_page
from ._upload import caller, svc
from .jobs import ERRORS

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_principal)])


@router.get("/{job_id}/view", response_class=HTMLResponse,
            responses={**ERRORS, 200: {"content": {"text/html": {}}}},
            summary="A self-contained HTML viewer: scan and registered mesh, coloured by distance or confidence")
def view_page(job_id: str, request: Request):
    return HTMLResponse(result_page(svc(request), job_id, caller(request)), headers=PAGE_HEADERS)
