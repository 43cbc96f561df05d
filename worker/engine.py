"""One engine per worker process: loaded in the pool child (never in the parent, which forks the
children), in a background thread started from ``worker_process_init`` so that signal returns at once.
A heartbeat thread tells /readyz that this process is alive and whether its engine is loaded.

A child whose engine failed to load (or did not load in ``engine_load_timeout``) takes no job: it sets
a flag in memory shared with the worker's main process (an anonymous shared mapping made before the
pool forks), whose ``worker.guard`` step then stops consuming the queue, and hands back any message it
got (the job stays queued for healthy workers). Its heartbeat says so, and /readyz and /metrics count it.
"""

from __future__ import annotations

import logging
import mmap
import threading
import time

from celery.signals import worker_process_init, worker_process_shutdown

from jobstore import Telemetry

log = logging.getLogger("nficp.worker")

_loaded = threading.Event()
_lock = threading.Lock()
_state: dict = {"engine": None, "error": None, "started": False, "stop": threading.Event(), "beat": None}

# Byte 0: a process of this worker could not load its engine (set by the child). Byte 1: the worker's
# main process stopped consuming because of it (set by the parent). Shared across the pool's forks.
_flags = mmap.mmap(-1, 2)


class EngineUnavailable(Exception):
    pass


def engine_failed() -> bool:
    return _flags[0] == 1


def consumer_stopped() -> bool:
    return _flags[1] == 1


def mark_consumer_stopped() -> None:
    _flags[1] = 1


def _failed(error: str) -> None:
    _state["error"] = error  # public: no exception text or paths (the log has them)
    _flags[0] = 1
    beat = _state["beat"]
    if beat is not None:
        beat()  # tell /readyz now, not at the next beat


def _load(settings) -> None:
    try:
        from model.pipeline import load_engine  # torch comes in here, in the child only

        t0 = time.perf_counter()
        _state["engine"] = load_engine(checkpoint=settings.checkpoint, device=settings.device)
        log.info("engine loaded in %.1f s (checkpoint %s)", time.perf_counter() - t0,
                 getattr(_state["engine"], "checkpoint_id", "?"))
    except BaseException as e:  # reported to /readyz; this worker stops taking jobs
        log.exception("engine failed to load: this worker takes no jobs")
        _failed(f"engine failed to load ({e.__class__.__name__})")
    finally:
        _loaded.set()


def _heartbeat(settings, client) -> None:
    tel = Telemetry(client, settings.key_prefix)

    def beat() -> None:
        engine = _state["engine"]
        try:
            tel.heartbeat({"model_loaded": engine is not None, "error": _state["error"],
                           "consuming": not consumer_stopped(),
                           "checkpoint_id": getattr(engine, "checkpoint_id", None)},
                          ttl_s=settings.heartbeat_seconds * 3)
        except Exception:  # the broker may blink; the next beat tries again
            log.debug("heartbeat failed", exc_info=True)

    _state["beat"] = beat
    while not _state["stop"].is_set():
        beat()
        _state["stop"].wait(settings.heartbeat_seconds if _loaded.is_set() else 0.5)


def start(settings, client) -> None:
    with _lock:
        if _state["started"]:
            return
        _state["started"] = True
    threading.Thread(target=_load, args=(settings,), name="engine-load", daemon=True).start()
    threading.Thread(target=_heartbeat, args=(settings, client), name="heartbeat", daemon=True).start()


def get_engine(settings, client, timeout_s: float):
    """The process's engine, waiting for its load (a job may arrive before it is done). Raises
    EngineUnavailable when it failed to load or is not loaded after ``timeout_s`` (which then counts as
    a failure: the worker stops taking jobs)."""
    start(settings, client)  # solo/threads pools have no worker_process_init: start lazily
    if not _loaded.wait(timeout_s):
        log.error("engine not loaded after %.0f s: this worker takes no jobs", timeout_s)
        _failed(f"engine not loaded after {timeout_s:.0f} s")
    if _state["engine"] is None:
        raise EngineUnavailable(_state["error"])
    return _state["engine"]


def wait_consumer_stopped(timeout_s: float) -> bool:
    """After an engine failure: until the worker's main process has stopped consuming (or timeout)."""
    deadline = time.monotonic() + timeout_s
    while not consumer_stopped() and time.monotonic() < deadline:
        time.sleep(0.1)
    return consumer_stopped()


def install_signals(get_settings_and_client) -> None:
    @worker_process_init.connect(weak=False)
    def _init(**_):
        settings, client = get_settings_and_client()
        start(settings, client)

    @worker_process_shutdown.connect(weak=False)
    def _shutdown(**_):
        _state["stop"].set()
