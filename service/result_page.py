"""The viewer page of a finished registration job (``GET /v1/jobs/{id}/view``): the job's own files
through ``viewer`` (torch-free), with the same ownership and readiness rules as its other artifacts.

A job's files do not change once it has succeeded, so its page is built once, on the first request, and
kept in the job's folder (``ArtifactStore.page_path``, named by the viewer's version): later requests
read it back (measured on this 2-core machine: 0.5 s to build the page of a 50,000-point scan, 0.6 s for
3,000,000 points, 1 ms to read it back)."""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from viewer import render_result
from viewer.page import CSP, page_version

from .errors import APIError
from .jobs import artifact_file
from .state import ServiceState

log = logging.getLogger("nficp.api")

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
    cached = state.artifacts.page_path(job.id, page_version())
    try:
        return cached.read_text(encoding="utf-8")
    except FileNotFoundError:
        pass
    scan = state.artifacts.scan_path(job.id, inp["file_type"])
    if not scan.is_file():
        raise APIError(410, "gone", "the job's scan is missing from storage")
    page = render_result(artifact_file(state, job_id, "result", principal), mesh, scan,
                         state.artifacts.artifact_path(job.id, "correspondences"),
                         limits=state.settings.scan_limits, title=inp.get("filename") or f"job {job.id}")
    _keep(cached, page)
    return page


def _keep(path: Path, page: str) -> None:
    """Write the page next to the job's files, whole or not at all (a reader never sees half a page); a
    job deleted meanwhile (its folder gone) or a full disk only costs the next request a rebuild."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.part")
    try:
        tmp.write_text(page, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        log.warning("could not keep the viewer page (%s)", e, extra={"job_id": path.parent.name})
