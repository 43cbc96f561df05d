from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from jobstore import new_id, valid_id

from ..auth import require_principal
from ..errors import APIError
from ..jobs import accept_correspondence, create_correspondence, view
from ..schemas import CorrespondenceFromJobs, JobView
from ..uploads import options_from_obj, parse_options, read_json_body
from ._upload import accepted, multipart_form, off_loop, replay_job, svc, with_idempotency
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

    async def from_json(body):
        try:
            parsed = CorrespondenceFromJobs.model_validate(body.data)
        except ValidationError as e:
            msgs = "; ".join(f"{'.'.join(str(x) for x in err.get('loc', ()))}: {err.get('msg')}"[:200]
                             for err in e.errors()[:5])
            raise APIError(422, "invalid", f"expected {{job_a, job_b, options?}}: {msgs}") from None
        options = options_from_obj(parsed.options.sent() if parsed.options else None)
        sides = {"scan_a": _job_ref(parsed.job_a, "job_a"), "scan_b": _job_ref(parsed.job_b, "job_b")}
        job = await run_in_threadpool(create_correspondence, state, sides, {}, options, principal, job_id)
        return accepted(view(job))

    async def from_form(form):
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
        job = await off_loop(state, accept_correspondence, state, sides, options, principal, job_id)
        return accepted(view(job))

    is_json = request.headers.get("content-type", "").split(";")[0].strip().lower() == "application/json"
    if is_json:
        read, work = (lambda fingerprint: read_json_body(request)), from_json
    else:
        read, work = multipart_form(state, request, file_fields={"scan_a", "scan_b"},
                                    text_fields={"job_a", "job_b", "options"}, max_files=2), from_form
    return await with_idempotency(state, request, principal, job_id, replay_job(state), read, work)
