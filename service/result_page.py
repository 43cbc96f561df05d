"""The viewer page of a finished registration job (``GET /v1/jobs/{id}/view``): the job's own files
through ``viewer`` (torch-free), with the same ownership and readiness rules as its other artifacts."""

from __future__ import annotations

from viewer import render_result
from viewer.page import CSP

from .errors import APIError
from .jobs import artifact_file
from .state import ServiceState

# The page loads nothing and runs only its own inline script (the same policy as its <meta> tag).
PAGE_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff", "Cache-Control": "private, max-age=3600",
                "Referrer-Policy": "no-referrer"}


def result_page(state: ServiceState, job_id: str, principal: str | None) -> str:
    """404 for an unknown job (or another key's), 409 until it has succeeded, 410 once its files are gone."""
    mesh = artifact_file(state, job_id, "mesh", principal)  # checks kind, owner, status and files
    job = state.store.get(job_id)
    inp = job.inputs[0] if job and job.inputs else None
    if inp is None:
        raise APIError(410, "gone", "the job's scan is missing from storage")
    scan = state.artifacts.scan_path(job.id, inp["file_type"])
    if not scan.is_file():
        raise APIError(410, "gone", "the job's scan is missing from storage")
    return render_result(artifact_file(state, job_id, "result", principal), mesh, scan,
                         state.artifacts.artifact_path(job.id, "correspondences"),
                         limits=state.settings.scan_limits, title=inp.get("filename") or f"job {job.id}")
