"""Progress by stage, published into the job record as the engine calls ``progress(stage, fraction)``;
also where a running job notices it was canceled, or that its run lost the job (requeued by the reaper
or taken over by another run after its lease lapsed): the engine stops at its next stage.

``NFICP_TEST_STALL=<stage>:<seconds>[:<attempt>]`` (read here, in the worker only; for the service's
tests) makes a run hang at the start of that stage (of that attempt only, when given), ignoring the soft
time limit the way a stuck native call does, so that leases, kills and the hard time limit can be tested
on real processes.
"""

from __future__ import annotations

import os
import time

from celery.exceptions import SoftTimeLimitExceeded

# Rough share of a job's time per stage, for a whole-job fraction a client can show.
STAGE_WEIGHTS = {"load": 0.03, "normalize": 0.02, "nficp": 0.35, "descent": 0.1, "fit": 0.2,
                 "refine": 0.2, "correspond": 0.07, "write": 0.03}


class JobCanceled(Exception):
    pass


class RunLost(Exception):
    """This run no longer owns its job: leave the job and its files to whoever does."""


def _test_stall(stage: str, attempt: int) -> None:
    spec = os.environ.get("NFICP_TEST_STALL")
    if not spec:
        return
    name, seconds, *only = spec.split(":")
    if name != stage or (only and int(only[0]) != attempt):
        return
    end = time.monotonic() + float(seconds)
    while (left := end - time.monotonic()) > 0:
        try:
            time.sleep(min(left, 0.5))
        except SoftTimeLimitExceeded:  # a hang deaf to the soft limit: only the hard limit ends it
            pass


class ProgressReporter:
    def __init__(self, store, telemetry, job_id: str, run: str, attempt: int = 1, min_interval_s: float = 0.25):
        self.store, self.telemetry, self.job_id, self.run, self.attempt = store, telemetry, job_id, run, attempt
        self.stages: dict[str, dict] = {}
        self.current: str | None = None
        self.min_interval_s = min_interval_s
        self._last_write = 0.0

    def _close_current(self, now: float) -> None:
        cur = self.stages.get(self.current or "")
        if cur and cur.get("seconds") is None:
            cur["seconds"] = round(now - cur["started_at"], 4)
            cur["fraction"] = 1.0
            self._observe(self.current, cur["seconds"])

    def _observe(self, stage: str, seconds: float) -> None:
        if stage != "done":  # the engine's end marker, not a stage
            self.telemetry.observe_stage(stage, seconds)

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.time()
        fraction = min(1.0, max(0.0, float(fraction)))
        new_stage = stage != self.current
        if new_stage:
            self._close_current(now)
            self.current = stage
            self.stages.setdefault(stage, {"fraction": 0.0, "started_at": now, "seconds": None})
        st = self.stages[stage]
        st["fraction"] = fraction
        if fraction >= 1.0 and st.get("seconds") is None:
            st["seconds"] = round(now - st["started_at"], 4)
            self._observe(stage, st["seconds"])
        # Every call checks for cancellation; writes are throttled but stage changes always land.
        self.check()
        if fraction in (0.0, 1.0) or now - self._last_write >= self.min_interval_s:
            self.store.update(self.job_id, progress=self.snapshot())
            self._last_write = now
        if new_stage:
            _test_stall(stage, self.attempt)

    def check(self) -> None:
        """Raise JobCanceled (canceled or deleted) or RunLost (no longer this run's) unless this run still
        owns the running job."""
        state = self.store.run_state(self.job_id, self.run)
        if state == "canceled":
            raise JobCanceled()
        if state == "lost":
            raise RunLost()

    def snapshot(self, fraction: float | None = None) -> dict:
        done = 0.0
        for name, st in self.stages.items():
            done += STAGE_WEIGHTS.get(name, 0.05) * st["fraction"]
        total = sum(STAGE_WEIGHTS.values())
        return {"stage": self.current, "fraction": round(fraction if fraction is not None else min(1.0, done / total), 4),
                "stages": self.stages}

    def finish(self) -> None:
        self._close_current(time.time())
