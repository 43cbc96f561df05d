"""The Celery app of the workers: Redis broker, late acks, one job at a time per process.

Why each setting:
- ``task_acks_late`` + ``task_reject_on_worker_lost``: a job is acknowledged only when it has finished,
  so a worker killed mid-job (SIGKILL, OOM) leaves its message to be delivered again.
- ``worker_prefetch_multiplier=1``: a busy process does not hoard jobs other workers could run.
- time limits strictly below the broker's ``visibility_timeout`` (checked by Settings): Redis re-delivers
  an unacked message after that timeout, which must only happen once its first run is surely dead.
- ``worker_max_memory_per_child``: a process whose memory crept up is replaced after its job.
- ``worker.guard.EngineGuard``: the worker stops consuming once a pool process cannot load its engine,
  and runs the reaper of jobs whose run died (lapsed lease).
"""

from __future__ import annotations

from celery import Celery

from jobstore.queue import base_config
from jobstore.settings import Settings, get_settings

from .guard import EngineGuard


def make_celery(settings: Settings | None = None) -> Celery:
    settings = settings or get_settings()
    app = Celery(settings.app_name)
    app.conf.update(base_config(settings))
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_soft_time_limit=settings.task_soft_time_limit,
        task_time_limit=settings.task_time_limit,
        worker_max_memory_per_child=settings.worker_max_memory_per_child_kb,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        # The engine loads in a background thread of each child (worker.engine), so the child's
        # start-up signal returns at once and never runs into this timeout.
        worker_proc_alive_timeout=30,
        broker_connection_max_retries=None,
    )
    app.conf.nficp_settings = settings
    app.steps["consumer"].add(EngineGuard)
    # Register tasks (by name) and the per-process engine hooks.
    app.conf.imports = ("worker.tasks",)
    return app


app = make_celery()
