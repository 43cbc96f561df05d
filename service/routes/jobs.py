from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, Response
from jobstore import new_id

from ..auth import require_principal
from ..errors import APIError
from ..jobs import accept_register_uploads, artifact_file, cancel, get_job, view
from ..schemas import ErrorResponse, JobView
from ..uploads import parse_options
from ._upload import accepted, caller, multipart_form, off_loop, replay_job, svc, with_idempotency

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_principal)])

ERRORS = {k: {"model": ErrorResponse} for k in (400, 401, 404, 409, 410, 413, 415, 422, 429, 503, 507)}

UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object", "required": ["scan"],
            "properties": {
                "scan": {"type": "string", "format": "binary",
                         "description": "PLY, OBJ, STL, OFF, XYZ/PTS/TXT, NPY or NPZ; type from the extension."},
                "options": {"type": "string", "description": "JSON object, schema JobOptions."},
                "callback_url": {"type": "string", "description": "POSTed to, signed, when the job ends "
                                 "(hosts the service allows only; see docs/SERVICE.md)."},
            }}}},
    }
}


@router.post("", status_code=202, response_model=JobView, responses=ERRORS, openapi_extra=UPLOAD_BODY,
             summary="Submit a scan for registration")
async def submit_job(request: Request, principal: str = Depends(require_principal)):
    state = svc(request)
    job_id = new_id()

    async def work(form):
        if not form.files:
            raise APIError(400, "bad_request", "the multipart field 'scan' (a file) is required")
        options = parse_options(form.fields.get("options"))
        jobs = await off_loop(state, accept_register_uploads, state, form.files, options, principal, None, [job_id],
                              form.fields.get("callback_url"))
        return accepted(view(jobs[0]))

    read = multipart_form(state, request, file_fields={"scan"}, text_fields={"options", "callback_url"}, max_files=1)
    return await with_idempotency(state, request, principal, job_id, replay_job(state), read, work)


@router.get("/{job_id}", response_model=JobView, responses=ERRORS, summary="Status, progress and error")
def get(job_id: str, request: Request):
    return view(get_job(svc(request), job_id, caller(request)))


@router.delete("/{job_id}", response_model=JobView, responses=ERRORS, summary="Cancel and delete files")
def delete(job_id: str, request: Request):
    return view(cancel(svc(request), job_id, caller(request)))


def _file(request: Request, job_id: str, name: str, media_type: str, filename: str) -> FileResponse:
    return FileResponse(artifact_file(svc(request), job_id, name, caller(request)), media_type=media_type,
                        filename=filename)


@router.get("/{job_id}/result", responses={**ERRORS, 200: {"content": {"application/json": {}}}},
            summary="The result JSON (body-model parameters, metrics, timings)")
def result(job_id: str, request: Request):
    return _file(request, job_id, "result", "application/json", "result.json")


@router.get("/{job_id}/mesh", responses={**ERRORS, 200: {"content": {"application/octet-stream": {},
                                                                     "model/gltf-binary": {}, "text/plain": {}}}},
            summary="The registered mesh (PLY, OBJ or GLB; input frame and units; vertex i = body-model vertex i)")
def mesh(job_id: str, request: Request, format: Literal["ply", "obj", "glb"] = Query("ply")):  # noqa: A002
    if format == "ply":
        return _file(request, job_id, "mesh", "application/octet-stream", "registered.ply")
    from model.mesh_formats import MESH_FORMATS, convert_mesh_file  # numpy/trimesh only: no torch

    blob = convert_mesh_file(artifact_file(svc(request), job_id, "mesh", caller(request)), format)
    return Response(blob, media_type=MESH_FORMATS[format][1],
                    headers={"Content-Disposition": f'attachment; filename="registered.{format}"'})


@router.get("/{job_id}/correspondences",
            responses={**ERRORS, 200: {"content": {"application/octet-stream": {}}}},
            summary="scan_to_template and template_to_scan (npz)")
def correspondences(job_id: str, request: Request):
    return _file(request, job_id, "correspondences", "application/octet-stream", "correspondences.npz")


@router.get("/{job_id}/params", responses={**ERRORS, 200: {"content": {"application/octet-stream": {}}}},
            summary="params.npz: body-model parameters smplx loads directly, the 24 joints, the frame")
def params(job_id: str, request: Request):
    return _file(request, job_id, "params", "application/octet-stream", "params.npz")


@router.get("/{job_id}/matches", responses={**ERRORS, 200: {"content": {"application/octet-stream": {}}}},
            summary="a_to_b and b_to_a of a correspondence job (npz)")
def matches(job_id: str, request: Request):
    return _file(request, job_id, "matches", "application/octet-stream", "matches.npz")
