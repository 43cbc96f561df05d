"""The reaper: no job stays ``running`` after its run died.

A run holds a short lease (``lease_seconds``) that its worker renews every third of it while the run
goes on (``worker.tasks``). A running job whose lease lapsed lost its run: the worker process was killed
(SIGKILL, OOM, the hard time limit) or could not record the end (Redis down). ``reap`` finds such jobs
and, atomically per job (any number of reapers may run at once), fails them with ``timeout`` when the
run was past its soft time limit, with ``too_many_attempts`` when they used up their attempts, or puts
them back to ``queued`` and sends their message again. Every worker runs it every third of a lease.
"""

from __future__ import annotations

import logging

from .queue import send_job
from .records import JobStore
from .settings import Settings

log = logging.getLogger("nficp.reaper")


def lapse_messages(settings: Settings) -> dict[str, str]:
    """The error messages of jobs failed because their run ended without a word."""
    return {
        "timeout": f"the job ran past its time limit of {settings.task_soft_time_limit} s",
        "too_many_attempts": f"the job was started {settings.max_attempts} times without finishing "
                             "(its worker died each time)",
    }


def reap(store: JobStore, producer, settings: Settings) -> dict[str, str]:
    """Requeue or fail every running job whose lease lapsed; returns {job id: verdict}."""
    verdicts = store.reap_lapsed(max_attempts=settings.max_attempts, messages=lapse_messages(settings))
    for job_id, verdict in verdicts.items():
        if verdict == "requeued":
            job = store.get(job_id)
            if job is not None:
                send_job(producer, settings, job)
            store.outbox_done(job_id)  # sent: a reaper that died before this leaves it to the API's sweep
            log.warning("run lost (lease lapsed): job requeued", extra={"job_id": job_id})
        else:
            log.warning("run lost (lease lapsed): job failed", extra={"job_id": job_id, "code": verdict})
    return verdicts
