from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request

from ..auth import require_principal
from ..listing import list_jobs
from ..schemas import JobList, JobStatus
from ._upload import caller, svc
from .jobs import ERRORS

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_principal)])


@router.get("", response_model=JobList, responses=ERRORS, summary="The caller's jobs, newest first, paginated")
def list_(request: Request, status: JobStatus | None = Query(None, description="Only jobs in this status."),
          limit: int = Query(50, ge=1, le=200), cursor: str | None = Query(None, description="next_cursor of "
                                                                           "the previous page.")):
    return list_jobs(svc(request), caller(request), status, limit, cursor)
