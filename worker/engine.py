"""One engine per worker process: loaded in the pool child (never in the parent, which forks the
children), in a background thread started from ``worker_process_init`` so that signal returns at once.
A heartbeat thread tells /readyz that this process is alive and whether its engine is loaded.
"""

from __future__ import annotations

import logging
import threading
import time

from celery.signals import worker_process_init, worker_process_shutdown

from jobstore import Telemetry

log = logging.getLogger("nficp.worker")

_loaded = threading.Event()
_lock = threading.Lock()
_state: dict = {"engine": None, "error": None, "started": False, "stop": threading.Event()}


def _load(settings) -> None:
    try:
        from model.pipeline import load_engine  # torch comes in here, in the child only

        t0 = time.perf_counter()
        _state["engine"] = load_engine(checkpoint=settings.checkpoint, device=settings.device)
        log.info("engine loaded in %.1f s (checkpoint %s)", time.perf_counter() - t0,
                 getattr(_state["engine"], "checkpoint_id", "?"))
    except BaseException as e:  # reported to every job of this process and to /readyz
        _state["error"] = f"{e.__class__.__name__}: {e}"
        log.exception("engine failed to load")
    finally:
        _loaded.set()


def _heartbeat(settings, client) -> None:
    tel = Telemetry(client, settings.key_prefix)
    while not _state["stop"].is_set():
        engine = _state["engine"]
        try:
            tel.heartbeat({"model_loaded": engine is not None, "error": _state["error"],
                           "checkpoint_id": getattr(engine, "checkpoint_id", None)},
                          ttl_s=settings.heartbeat_seconds * 3)
        except Exception:  # the broker may blink; the next beat tries again
            log.debug("heartbeat failed", exc_info=True)
        _state["stop"].wait(settings.heartbeat_seconds if _loaded.is_set() else 0.5)


def start(settings, client) -> None:
    with _lock:
        if _state["started"]:
            return
        _state["started"] = True
    threading.Thread(target=_load, args=(settings,), name="engine-load", daemon=True).start()
    threading.Thread(target=_heartbeat, args=(settings, client), name="heartbeat", daemon=True).start()


def get_engine(settings, client, timeout_s: float):
    """The process's engine, waiting for its load (a job may arrive before it is done)."""
    start(settings, client)  # solo/threads pools have no worker_process_init: start lazily
    if not _loaded.wait(timeout_s):
        raise TimeoutError(f"engine not loaded after {timeout_s:.0f} s")
    if _state["engine"] is None:
        raise RuntimeError(f"engine failed to load: {_state['error']}")
    return _state["engine"]


def install_signals(get_settings_and_client) -> None:
    @worker_process_init.connect(weak=False)
    def _init(**_):
        settings, client = get_settings_and_client()
        start(settings, client)

    @worker_process_shutdown.connect(weak=False)
    def _shutdown(**_):
        _state["stop"].set()
