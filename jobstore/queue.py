"""The broker configuration the API (producer) and the workers (consumers) must agree on.

The API sends tasks by name through a bare Celery app built here, so it never imports ``worker``
(and with it the engine); ``worker.celery_app`` builds its app on the same base.
"""

from __future__ import annotations

import base64
import json
import uuid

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
    base = broker_key(settings, settings.queue)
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


def broker_key(settings: Settings, queue: str) -> str:
    """The Redis list a queue's messages wait in (default priority), as kombu names it."""
    return f"{settings.key_prefix}:celery:{queue}"


def push_job(pipe, producer: Celery, settings: Settings, job) -> None:
    """Queue the message of ``job`` on ``pipe`` (a Redis pipeline, typically the transaction that writes the
    job's record): the bytes ``send_job`` would have kombu write (Celery's protocol 2 message from its own
    ``create_task_message``, in kombu's Redis envelope: anonymous exchange, routing key = queue, priority
    0, body in base64), but as one LPUSH beside the record instead of a publish of its own after it: no
    round trip and no window between the record and its message. ``tests/service/test_job_store_runs.py``
    checks it against what ``send_task`` writes."""
    queue, name = queue_for(settings, job.options), task_for(job.kind)
    msg = producer.amqp.create_task_message(job.id, name, [job.id], {}, argsrepr=repr([job.id]), kwargsrepr="{}",
                                            ignore_result=None)  # as send_task leaves it
    body = json.dumps(msg.body).encode()
    envelope = {
        "body": base64.b64encode(body).decode(), "content-encoding": "utf-8", "content-type": "application/json",
        "headers": msg.headers,
        "properties": {**msg.properties, "reply_to": producer.thread_oid, "delivery_mode": 2,
                       "delivery_info": {"exchange": "", "routing_key": queue}, "priority": 0,
                       "body_encoding": "base64", "delivery_tag": str(uuid.uuid4())},
    }
    pipe.lpush(broker_key(settings, queue), json.dumps(envelope))
