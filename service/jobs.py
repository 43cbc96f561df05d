"""Job logic behind the thin routes: submit, view, cancel, batches, pairwise correspondence."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from jobstore import (CANCELED, KIND_CORRESPONDENCE, KIND_REGISTER, QUEUED, RUNNING, STATUSES, SUCCEEDED,
                      TERMINAL, Job, new_id)
from jobstore.callbacks import CallbackRefused, check_url, delivery
from jobstore.queue import push_job, send_job
from jobstore.records import CapReached

from .errors import APIError, not_found
from .schemas import BatchView, JobOptions, JobView
from .state import ServiceState
from .uploads import UploadedFile, move_into, validate_scan

log = logging.getLogger("nficp.api")


def links(job: Job) -> dict[str, str]:
    base = f"/v1/jobs/{job.id}"
    out = {"self": base, "result": f"{base}/result"}
    if job.kind == KIND_REGISTER:
        out.update(mesh=f"{base}/mesh", correspondences=f"{base}/correspondences", params=f"{base}/params",
                   view=f"{base}/view")
    else:
        out["matches"] = f"{base}/matches"
    if job.batch_id:
        out["batch"] = f"/v1/batches/{job.batch_id}"
    return out


def view(job: Job) -> JobView:
    return JobView(
        id=job.id, kind=job.kind, status=job.status, created_at=job.created_at, updated_at=job.updated_at,
        started_at=job.started_at, finished_at=job.finished_at, attempts=job.attempts, options=job.options,
        inputs=job.inputs, progress=job.progress or {}, error=job.error, timings=job.timings,
        batch_id=job.batch_id, checkpoint_id=job.checkpoint_id, files_deleted=job.files_deleted,
        callback=delivery(job), links=links(job),
    )


def visible_to(state: ServiceState, owner: str, principal: str | None) -> bool:
    """With API keys configured, a job or batch belongs to the key that created it: any other key sees
    nothing (404, so ids of other tenants' jobs cannot be probed). Without keys there are no tenants."""
    if not state.settings.api_key_list or principal is None:
        return True
    return owner == principal


def get_job(state: ServiceState, job_id: str, principal: str | None = None) -> Job:
    job = state.store.get(job_id)
    if job is None or not visible_to(state, job.principal, principal):
        raise not_found()
    return job


def check_device(settings, options: JobOptions) -> None:
    if options.device == "cuda" and not settings.gpu_queue:
        raise APIError(422, "device_unavailable", "device 'cuda' asked for, but this service has no GPU queue "
                       "(NFICP_GPU_QUEUE is unset); use device 'auto' or 'cpu'")


def _write_jobs(state: ServiceState, specs: list[dict], upload_bytes: int,
                batch: tuple[str | None, list[str]] = (None, [])) -> list[Job]:
    """The records of new jobs, their slots of their key's cap (``max_queued_per_key`` unfinished jobs),
    their batch, their messages and the upload counter in one atomic Redis step (one round trip): a
    worker can only take a message once its record exists, a record never waits for a message an API
    process died before sending (so it needs no outbox entry), and concurrent submissions, in any number
    of API processes, never pass the cap together: 429 ``too_many_queued``, with nothing written, when the
    jobs do not fit. No Celery publish (``jobstore.queue.push_job`` writes the message ``send_task``
    would)."""
    batch_id, ids = batch
    principal = specs[0]["principal"]
    cap = state.settings.max_queued_per_key

    def also(pipe, jobs):
        if batch_id:
            state.store.create_batch(batch_id, ids, principal=principal, pipe=pipe)
        for job in jobs:
            push_job(pipe, state.producer, state.settings, job)
        if upload_bytes:
            state.telemetry.add_upload_bytes(upload_bytes, pipe=pipe)

    try:
        return state.store.create_many(specs, also=also, cap=cap)
    except CapReached as e:
        raise APIError(429, "too_many_queued", f"this API key has {e.count} unfinished jobs; "
                       f"the limit is {cap}: wait for some to finish", headers={"Retry-After": "30"}) from None


def _enqueue(state: ServiceState, jobs: list[Job]) -> None:
    """Send the messages of recorded jobs through Celery and take them out of the outbox (the outbox
    sweep's re-send of jobs recorded before their messages went into the same transaction)."""
    for job in jobs:
        send_job(state.producer, state.settings, job)  # task id = job id: message and record name the same
    state.store.outbox_done(*(job.id for job in jobs))


def sweep_outbox(state: ServiceState, older_than_s: float = 60.0) -> list[str]:
    """Send the message of every job whose record was written but whose API process died before it
    could say the message was sent. A duplicate message is harmless: tasks are idempotent."""
    sent = []
    for job_id in state.store.outbox_stale(older_than_s):
        job = state.store.get(job_id)
        if job is not None and job.status == QUEUED:
            _enqueue(state, [job])
            sent.append(job_id)
            log.warning("re-sent the message of a job left unsent", extra={"job_id": job_id})
        else:
            state.store.outbox_done(job_id)
    return sent


def expire_finished(state: ServiceState, now: float | None = None) -> list[str]:
    """Delete the records and files of jobs that ended more than ``job_retention_seconds`` ago, and the
    records of batches left with no job. Idempotent: every API process may run it (deleting twice is a
    no-op), and a message still in the broker for a deleted job is skipped by the worker."""
    keep = state.settings.job_retention_seconds
    if keep <= 0:
        return []
    cutoff = (time.time() if now is None else now) - keep
    expired, batches = [], set()
    while ids := state.store.finished_before(cutoff):
        for job_id in ids:
            job = state.store.get(job_id)
            if job is not None and job.batch_id:
                batches.add(job.batch_id)
            state.artifacts.delete(job_id)  # files first: a record never points at files already gone
            state.store.delete(job_id)
            expired.append(job_id)
    for batch_id in batches:
        state.store.delete_batch_if_empty(batch_id)
    if expired:
        log.info("expired %d finished jobs", len(expired))
    return expired


def sweep_partial_uploads(state: ServiceState, now: float | None = None) -> list[str]:
    """Delete uploads left half-written in ``incoming/`` by an API process that died mid-request: those
    untouched for ``stale_upload_seconds`` (an upload in flight is written to every few milliseconds)."""
    incoming = state.artifacts.root / "incoming"
    cutoff = (time.time() if now is None else now) - state.settings.stale_upload_seconds
    removed = []
    for f in incoming.glob("*.part") if incoming.is_dir() else ():
        try:
            if f.stat().st_mtime < cutoff:
                f.unlink()
                removed.append(f.name)
        except FileNotFoundError:  # finished or swept by another API process meanwhile
            pass
    if removed:
        log.warning("removed %d partial uploads left by a crash", len(removed))
    return removed


def validate_files(state: ServiceState, files: list[UploadedFile]) -> list[int]:
    points = []
    for f in files:
        try:
            points.append(validate_scan(f.tmp_path, f.file_type, state.settings))
        except APIError as e:
            if len(files) > 1:
                e.message = f"{f.field} #{files.index(f) + 1} ({f.filename or 'unnamed'}): {e.message}"
            raise
    return points


def checked_callback(settings, url: str | None) -> str | None:
    """A job's ``callback_url`` if this service may call it (allowed host, public address), else 422."""
    if url is None:
        return None
    try:
        return check_url(url, settings)
    except CallbackRefused as e:
        raise APIError(422, e.code, e.message) from None


def accept_register_uploads(state: ServiceState, files: list[UploadedFile], options: JobOptions, principal: str,
                            batch_id: str | None = None, job_ids: list[str] | None = None,
                            callback_url: str | None = None) -> list[Job]:
    """Check the device and the callback URL, validate the uploaded scans, then store, record and enqueue
    them, taking their slots of the caller's cap (:func:`_write_jobs`): all the blocking work of a submit
    in one call, so a request leaves the event loop once."""
    check_device(state.settings, options)
    callback_url = checked_callback(state.settings, callback_url)
    points = validate_files(state, files)
    return create_register_jobs(state, files, points, options, principal, batch_id, job_ids, callback_url)


def create_register_jobs(state: ServiceState, files: list[UploadedFile], points: list[int],
                         options: JobOptions, principal: str, batch_id: str | None = None,
                         job_ids: list[str] | None = None, callback_url: str | None = None) -> list[Job]:
    """Move validated uploads into their job folders, then write the records, their slots of the cap, the
    batch and the messages in one step (:func:`_write_jobs`)."""
    ids = job_ids or [new_id() for _ in files]
    try:
        specs = []
        for job_id, f, n in zip(ids, files, points):
            move_into(f.tmp_path, state.artifacts.scan_path(job_id, f.file_type, create=True))
            inputs = [{"slot": "scan", "file_type": f.file_type, "bytes": f.size, "points": n,
                       "filename": f.filename}]
            specs.append(dict(job_id=job_id, kind=KIND_REGISTER, options=options.sent(),
                              inputs=inputs, batch_id=batch_id, principal=principal, callback_url=callback_url))
        jobs = _write_jobs(state, specs, sum(f.size for f in files), batch=(batch_id, ids))
    except BaseException as e:
        _undo(state, ids, records=not isinstance(e, APIError))  # refused by the cap: no record was written
        raise
    for job in jobs:
        log.info("job queued", extra={"job_id": job.id, "batch_id": batch_id})
    return jobs


def _undo(state: ServiceState, job_ids: list[str], records: bool = True) -> None:
    """A submission that failed half-way (broker down) leaves no files and, where possible, no records.
    A message already sent for a removed record is dropped by the worker (no record: nothing to run)."""
    for job_id in job_ids:
        state.artifacts.delete(job_id)
        if not records:
            continue
        try:
            state.store.delete(job_id)
        except Exception:
            log.warning("could not remove the record of a failed submission", extra={"job_id": job_id})


def accept_correspondence(state: ServiceState, sides: dict[str, UploadedFile | str], options: JobOptions,
                          principal: str, job_id: str | None = None) -> Job:
    """Validate the uploaded sides of a correspondence, then create it (one hop off the event loop)."""
    check_device(state.settings, options)
    files = [side for side in sides.values() if not isinstance(side, str)]
    points = dict(zip((f.field for f in files), validate_files(state, files)))
    return create_correspondence(state, sides, points, options, principal, job_id)


def create_correspondence(state: ServiceState, sides: dict[str, UploadedFile | str], points: dict[str, int],
                          options: JobOptions, principal: str, job_id: str | None = None) -> Job:
    """``sides`` maps scan_a/scan_b to an upload or a finished registration job's id."""
    check_device(state.settings, options)
    return _correspondence_job(state, sides, points, options, principal, job_id or new_id())


def _correspondence_job(state: ServiceState, sides: dict[str, UploadedFile | str], points: dict[str, int],
                        options: JobOptions, principal: str, job_id: str) -> Job:
    inputs, sources = [], {}
    for slot in ("scan_a", "scan_b"):
        side = sides[slot]
        if isinstance(side, str):
            src = state.store.get(side)
            if src is None or not visible_to(state, src.principal, principal):
                raise APIError(404, "not_found", f"no such job {side!r} ({slot})")
            if src.kind != KIND_REGISTER or src.status != SUCCEEDED or src.files_deleted:
                raise APIError(409, "not_ready", f"job {side} ({slot}) is not a finished registration "
                               f"(status {src.status})")
            inp = src.inputs[0]
            sources[slot] = (state.artifacts.scan_path(src.id, inp["file_type"]), inp)
        else:
            sources[slot] = (side.tmp_path, {"file_type": side.file_type, "bytes": side.size,
                                             "points": points[slot], "filename": side.filename})
    for slot, (path, inp) in sources.items():
        dst = state.artifacts.scan_path(job_id, inp["file_type"], slot=slot, create=True)
        if isinstance(sides[slot], str):
            # Our own copy: the source job may be deleted while this one waits.
            state.artifacts.link_or_copy(path, dst)
        else:
            move_into(path, dst)
        inputs.append({"slot": slot, "file_type": inp["file_type"], "bytes": inp["bytes"],
                       "points": inp.get("points"), "filename": inp.get("filename"),
                       "source_job": sides[slot] if isinstance(sides[slot], str) else None})
    try:
        spec = dict(job_id=job_id, kind=KIND_CORRESPONDENCE, options=options.sent(), inputs=inputs,
                    principal=principal)
        job, = _write_jobs(state, [spec], sum(s.size for s in sides.values() if not isinstance(s, str)))
    except BaseException as e:
        _undo(state, [job_id], records=not isinstance(e, APIError))  # refused by the cap: no record
        raise
    log.info("correspondence queued", extra={"job_id": job.id})
    return job


def cancel(state: ServiceState, job_id: str, principal: str | None = None) -> Job:
    """Cancel a queued or running job (its worker stops at the next stage) and delete its files."""
    job = get_job(state, job_id, principal)
    if not job.terminal:
        state.store.transition(job.id, CANCELED, allowed_from=(QUEUED, RUNNING),
                               error={"code": "canceled", "message": "canceled by the client"})
    state.artifacts.delete(job.id)
    state.store.update(job.id, files_deleted=True)
    log.info("job deleted", extra={"job_id": job.id})
    return get_job(state, job_id)


def artifact_file(state: ServiceState, job_id: str, name: str, principal: str | None = None) -> Path:
    job = get_job(state, job_id, principal)
    if name in ("mesh", "correspondences", "params") and job.kind != KIND_REGISTER:
        raise APIError(404, "not_found", f"a {job.kind} job has no {name}")
    if name == "matches" and job.kind != KIND_CORRESPONDENCE:
        raise APIError(404, "not_found", "only a correspondence job has matches")
    if job.files_deleted:
        raise APIError(410, "gone", "the job's files were deleted")
    if job.status != SUCCEEDED:
        code = "not_ready" if job.status not in TERMINAL else f"job_{job.status}"
        raise APIError(409, code, f"the job is {job.status}; artifacts exist once it has succeeded")
    path = state.artifacts.artifact_path(job.id, name)
    if not path.is_file():
        raise APIError(410, "gone", f"the job's {name} is missing from storage")
    return path


def batch_view(state: ServiceState, batch_id: str, principal: str | None = None) -> BatchView:
    batch = state.store.get_batch(batch_id)
    if batch is None or not visible_to(state, batch.get("principal", ""), principal):
        raise not_found("batch")
    jobs = [j for j in state.store.get_many(batch["jobs"]) if j is not None]
    counts = {s: 0 for s in STATUSES}
    for j in jobs:
        counts[j.status] += 1
    return BatchView(id=batch["id"], created_at=batch["created_at"], counts=counts,
                     done=all(j.terminal for j in jobs), jobs=[view(j) for j in jobs],
                     links={"self": f"/v1/batches/{batch['id']}"})
