"""What the worker's main process (the one that consumes the queue and forks the pool) adds:

- ``EngineGuard``, a consumer step: once a pool process reports that its engine failed to load
  (``worker.engine``'s shared flag), the worker stops consuming its queue, so the jobs stay queued for
  healthy workers instead of failing one after another. It says so in its log; the process's heartbeat
  says so to /readyz and /metrics. Restart the worker once the cause is fixed.
- the reaper thread: every third of ``lease_seconds`` it requeues or fails the running jobs whose lease
  lapsed (``jobstore.leases.reap``; safe with any number of workers doing the same).
"""

from __future__ import annotations

import logging
import threading

import redis
from celery import bootsteps

from jobstore import JobStore
from jobstore.leases import reap
from jobstore.queue import make_producer

from . import engine as engine_mod

log = logging.getLogger("nficp.worker")

_reaper: dict = {"thread": None, "stop": threading.Event()}


def _reap_forever(settings, stop: threading.Event) -> None:
    client = redis.Redis.from_url(settings.redis_url, decode_responses=True, socket_connect_timeout=5,
                                  socket_timeout=10, health_check_interval=30)
    store, producer = JobStore(client, settings.key_prefix), make_producer(settings)
    every = settings.lease_seconds / 3
    while True:
        try:
            reap(store, producer, settings)
        except Exception:  # the broker may be down: the next round tries again
            log.warning("reaper round failed", exc_info=True)
        if stop.wait(every):
            return


def start_reaper(settings) -> None:
    if _reaper["thread"] is None or not _reaper["thread"].is_alive():
        _reaper["stop"].clear()
        _reaper["thread"] = threading.Thread(target=_reap_forever, args=(settings, _reaper["stop"]),
                                             name="reaper", daemon=True)
        _reaper["thread"].start()


def stop_reaper() -> None:
    _reaper["stop"].set()


class EngineGuard(bootsteps.StartStopStep):
    """Stop consuming once the engine failed to load in a pool process; run the reaper."""

    requires = {"celery.worker.consumer.tasks:Tasks"}

    def __init__(self, c, **kwargs):
        super().__init__(c, **kwargs)
        self.tref = None

    def start(self, c):
        settings = c.app.conf.nficp_settings
        self.tref = c.timer.call_repeatedly(0.25, self.check, (c, settings.queue), priority=10)
        self.check(c, settings.queue)
        start_reaper(settings)

    def check(self, c, queue: str) -> None:
        if engine_mod.engine_failed() and not engine_mod.consumer_stopped():
            c.cancel_task_queue(queue)
            engine_mod.mark_consumer_stopped()
            log.error("a worker process could not load the engine (see its error above): this worker no "
                      "longer takes jobs from queue %r; they stay queued for healthy workers. Fix the "
                      "cause and restart it.", queue)

    def stop(self, c):
        if self.tref is not None:
            self.tref.cancel()
            self.tref = None

    def shutdown(self, c):
        self.stop(c)
        stop_reaper()
