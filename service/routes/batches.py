from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from jobstore import new_id

from ..auth import require_principal
from ..errors import APIError
from ..jobs import accept_register_uploads, batch_view
from ..schemas import BatchView
from ..uploads import parse_options
from ._upload import accepted, caller, multipart_form, off_loop, svc, with_idempotency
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
                "callback_url": {"type": "string", "description": "POSTed to, signed, as each job ends."},
            }}}},
    }
}


@router.post("", status_code=202, response_model=BatchView, responses=ERRORS, openapi_extra=BATCH_BODY,
             summary="Submit many scans at once: all are valid and queued, or none is")
async def submit_batch(request: Request, principal: str = Depends(require_principal)):
    state = svc(request)
    batch_id = new_id()

    def replay(existing: str):
        try:
            return accepted(batch_view(state, existing, principal))
        except APIError:
            return None

    async def work(form):
        if not form.files:
            raise APIError(400, "bad_request", "at least one multipart field 'scan' (a file) is required")
        options = parse_options(form.fields.get("options"))
        await off_loop(state, accept_register_uploads, state, form.files, options, principal, batch_id, None,
                       form.fields.get("callback_url"))
        return accepted(await run_in_threadpool(batch_view, state, batch_id, principal))

    read = multipart_form(state, request, file_fields={"scan"}, text_fields={"options", "callback_url"},
                          max_files=state.settings.max_batch_files)
    return await with_idempotency(state, request, principal, batch_id, replay, read, work)


@router.get("/{batch_id}", response_model=BatchView, responses=ERRORS, summary="A batch and its jobs")
def get(batch_id: str, request: Request):
    return batch_view(svc(request), batch_id, caller(request))
