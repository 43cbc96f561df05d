"""``GET /v1/jobs``: the caller's jobs, newest first, a page at a time (a cursor, not an offset, so jobs
submitted meanwhile neither repeat nor shift a page)."""

from __future__ import annotations

import base64
import binascii

from .errors import APIError
from .jobs import view
from .schemas import JobList
from .state import ServiceState

SCAN_PER_PAGE = 1000  # index entries one request reads at most (a page filtered by status may be short)


def encode_cursor(created_at: float, job_id: str) -> str:
    return base64.urlsafe_b64encode(f"{created_at!r}|{job_id}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[float, str]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        score, job_id = raw.split("|", 1)
        return float(score), job_id
    except (ValueError, binascii.Error, UnicodeDecodeError):
        raise APIError(400, "bad_request", "cursor is not one this API returned") from None


def list_jobs(state: ServiceState, principal: str, status: str | None, limit: int, cursor: str | None) -> JobList:
    """The jobs ``principal`` created (with API keys: that key's; without: those from the caller's
    address), optionally only those in ``status``."""
    after = decode_cursor(cursor) if cursor else None
    found, scanned = [], 0
    while len(found) < limit and scanned < SCAN_PER_PAGE:
        want = limit - len(found) if status is None else min(SCAN_PER_PAGE - scanned, 4 * limit)
        rows = state.store.owned(principal, want, after)
        if not rows:
            break
        scanned += len(rows)
        jobs = state.store.get_many([job_id for job_id, _ in rows])
        state.store.disown(principal, *(job_id for (job_id, _), job in zip(rows, jobs) if job is None))
        for (job_id, score), job in zip(rows, jobs):
            after = (score, job_id)
            if job is not None and (status is None or job.status == status):
                found.append(job)
                if len(found) == limit:
                    break
        if len(rows) < want:  # the index has no more
            break
    more = after is not None and bool(state.store.owned(principal, 1, after))
    return JobList(jobs=[view(j) for j in found], next_cursor=encode_cursor(*after) if more else None)
