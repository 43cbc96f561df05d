from __future__ import annotations

import json

from fastapi import APIRouter, Depends, Request
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from jobstore import new_id, valid_id

from ..auth import require_principal
from ..errors import APIError
from ..jobs import create_correspondence, validate_files, view
from ..schemas import CorrespondenceFromJobs, JobView
from ..uploads import options_from_obj, parse_options
from ._upload import accepted, multipart_form, replay_job, svc, with_idempotency
from .jobs import ERRORS

router = APIRouter(prefix="/v1/correspondences", tags=["correspondences"],
                   dependencies=[Depends(require_principal)])

BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {"schema": {
                "type": "object",
                "properties": {
                    "scan_a": {"type": "string", "format": "binary"},
                    "scan_b": {"type": "string", "format": "binary"},
                    "job_a": {"type": "string", "description": "A succeeded registration job (instead of scan_a)."},
                    "job_b": {"type": "string", "description": "A succeeded registration job (instead of scan_b)."},
                    "options": {"type": "string", "description": "JSON object, schema JobOptions."},
                }}},
            "application/json": {"schema": {"$ref": "#/components/schemas/CorrespondenceFromJobs"}},
        },
    }
}


def _job_ref(value: str, slot: str) -> str:
    value = value.strip()
    if not valid_id(value):
        raise APIError(404, "not_found", f"no such job {value!r} ({slot})")
    return value


@router.post("", status_code=202, response_model=JobView, responses=ERRORS, openapi_extra=BODY,
             summary="Dense correspondence between two scans (uploads) or two finished jobs")
async def submit_correspondence(request: Request, principal: str = Depends(require_principal)):
    state = svc(request)
    job_id = new_id()

    async def from_json():
        raw = await request.body()
        if len(raw) > 64 * 1024:
            raise APIError(413, "too_large", "JSON body too large")
        try:
            body = CorrespondenceFromJobs.model_validate(json.loads(raw or b"null"))
        except (json.JSONDecodeError, ValidationError) as e:
            raise APIError(422, "invalid", f"expected {{job_a, job_b, options?}}: {e}") from None
        options = options_from_obj(body.options.model_dump(exclude_none=True) if body.options else None)
        sides = {"scan_a": _job_ref(body.job_a, "job_a"), "scan_b": _job_ref(body.job_b, "job_b")}
        job = await run_in_threadpool(create_correspondence, state, sides, {}, options, principal, job_id)
        return accepted(view(job))

    async def from_form():
        form = await multipart_form(state, request, file_fields={"scan_a", "scan_b"},
                                    text_fields={"job_a", "job_b", "options"}, max_files=2)
        try:
            options = parse_options(form.fields.get("options"))
            uploads = {f.field: f for f in form.files}
            if len(uploads) != len(form.files):
                raise APIError(400, "bad_request", "send each of scan_a and scan_b at most once")
            sides: dict = {}
            for slot, ref in (("scan_a", "job_a"), ("scan_b", "job_b")):
                if slot in uploads and form.fields.get(ref):
                    raise APIError(400, "bad_request", f"give {slot} or {ref}, not both")
                if slot in uploads:
                    sides[slot] = uploads[slot]
                elif form.fields.get(ref):
                    sides[slot] = _job_ref(form.fields[ref], ref)
                else:
                    raise APIError(400, "bad_request", f"{slot} (a file) or {ref} (a job id) is required")
            files = [uploads[s] for s in ("scan_a", "scan_b") if s in uploads]
            pts = await run_in_threadpool(validate_files, state, files)
            points = {f.field: n for f, n in zip(files, pts)}
            job = await run_in_threadpool(create_correspondence, state, sides, points, options, principal,
                                          job_id)
        except BaseException:
            form.discard()
            raise
        return accepted(view(job))

    is_json = request.headers.get("content-type", "").split(";")[0].strip().lower() == "application/json"
    return await with_idempotency(state, request, principal, job_id, replay_job(state),
                                 from_json if is_json else from_form)
