from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from jobstore import new_id

from ..auth import require_principal
from ..errors import APIError
from ..jobs import batch_view, create_register_jobs, validate_files
from ..schemas import BatchView
from ..uploads import parse_options
from ._upload import multipart_form, record_upload, svc, with_idempotency
from .jobs import ERRORS

router = APIRouter(prefix="/v1/batches", tags=["batches"], dependencies=[Depends(require_principal)])

BATCH_BODY = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object", "required": ["scan"],
            "properties": {
                "scan": {"type": "array", "items": {"type": "string", "format": "binary"},
                         "description": "One or more scans (repeat the field); one job each."},
                "options": {"type": "string", "description": "JSON object (JobOptions) applied to every job."},
            }}}},
    }
}


def _accepted(b: BatchView) -> JSONResponse:
    return JSONResponse(b.model_dump(mode="json"), status_code=202, headers={"Location": b.links["self"]})


@router.post("", status_code=202, response_model=BatchView, responses=ERRORS, openapi_extra=BATCH_BODY,
             summary="Submit many scans at once: all are valid and queued, or none is")
async def submit_batch(request: Request, principal: str = Depends(require_principal)):
    state = svc(request)
    batch_id = new_id()

    def replay(existing: str):
        try:
            return _accepted(batch_view(state, existing))
        except APIError:
            return None

    async def work():
        form = await multipart_form(state, request, file_fields={"scan"}, text_fields={"options"},
                                    max_files=state.settings.max_batch_files)
        try:
            if not form.files:
                raise APIError(400, "bad_request", "at least one multipart field 'scan' (a file) is required")
            options = parse_options(form.fields.get("options"))
            points = await run_in_threadpool(validate_files, state, form.files)
            await run_in_threadpool(create_register_jobs, state, form.files, points, options, principal,
                                    batch_id)
        except BaseException:
            form.discard()
            raise
        await run_in_threadpool(record_upload, state, form)
        return _accepted(await run_in_threadpool(batch_view, state, batch_id))

    return await with_idempotency(state, request, principal, batch_id, replay, work)


@router.get("/{batch_id}", response_model=BatchView, responses=ERRORS, summary="A batch and its jobs")
def get(batch_id: str, request: Request):
    return batch_view(svc(request), batch_id)
