"""The broker configuration the API (producer) and the workers (consumers) must agree on.

The API sends tasks by name through a bare Celery app built here, so it never imports ``worker``
(and with it the engine); ``worker.celery_app`` builds its app on the same base.
"""

from __future__ import annotations

from celery import Celery

from .settings import Settings

REGISTER_TASK = "nficp.register"
CORRESPOND_TASK = "nficp.correspond"


def transport_options(settings: Settings) -> dict:
    return {
        "visibility_timeout": settings.visibility_timeout,
        "global_keyprefix": f"{settings.key_prefix}:celery:",
        # Sweep for deliveries of dead workers every interval (kombu's default throttle would multiply
        # the interval by 10).
        "unacked_restore_interval": settings.unacked_restore_interval,
        "unacked_restore_throttle": 1,
    }


def base_config(settings: Settings) -> dict:
    return {
        "broker_url": settings.redis_url,
        "broker_transport_options": transport_options(settings),
        "broker_connection_retry_on_startup": True,
        "task_default_queue": settings.queue,
        # Outcomes live in our job records and artifacts, not in Celery's result backend.
        "task_ignore_result": True,
        "result_backend": None,
        "task_serializer": "json",
        "accept_content": ["json"],
    }


def make_producer(settings: Settings) -> Celery:
    app = Celery(settings.app_name, set_as_current=False)
    app.conf.update(base_config(settings))
    return app


def queue_depth(client, settings: Settings) -> int:
    """Messages waiting in the broker (kombu keeps one list per priority step: name, name\\x06\\x16N)."""
    base = f"{settings.key_prefix}:celery:{settings.queue}"
    pipe = client.pipeline(transaction=False)
    pipe.llen(base)
    for step in (3, 6, 9):
        pipe.llen(f"{base}\x06\x16{step}")
    return int(sum(pipe.execute()))


def task_for(kind: str) -> str:
    from .records import KIND_REGISTER

    return REGISTER_TASK if kind == KIND_REGISTER else CORRESPOND_TASK


def queue_for(settings: Settings, options: dict) -> str:
    """The queue a job goes to: the GPU workers' for ``device: cuda`` when a GPU queue is configured, else
    the default one (as the API routes a submit)."""
    if options.get("device") == "cuda" and settings.gpu_queue:
        return settings.gpu_queue
    return settings.queue


def send_job(producer: Celery, settings: Settings, job) -> None:
    """Send the message of ``job`` (a ``jobstore.Job``) by task name; task id = job id."""
    producer.send_task(task_for(job.kind), args=[job.id], task_id=job.id, queue=queue_for(settings, job.options))
