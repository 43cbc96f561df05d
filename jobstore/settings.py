"""The one Settings object of the service, shared by the API and the workers.

It lives in the light shared package (no web, no torch) so that the API (``service``) and the workers
(``worker``) read the same configuration without ``worker`` importing ``service``; ``service.settings``
re-exports it. Every field is read from ``NFICP_<NAME>``; the broker URL also from ``REDIS_URL``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model.options import MAX_POINTS, MAX_UPLOAD_BYTES, MIN_POINTS, ScanLimits  # torch-free: the one set of caps

DEFAULT_BROKER_URL = "redis://127.0.0.1:6379/0"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="NFICP_", extra="ignore", populate_by_name=True)

    # --- where things live -------------------------------------------------------------------------
    data_dir: Path = Field(Path("data"), description="Artifact storage shared by the API and every worker.")
    broker_url: str | None = Field(
        None,
        validation_alias=AliasChoices("NFICP_BROKER_URL", "REDIS_URL"),
        description="Redis URL: Celery broker and system of record for jobs. Unset: `nficp serve` starts "
        "an embedded Redis; the API and a lone worker use redis://127.0.0.1:6379/0.",
    )
    key_prefix: str = Field("nficp", description="Prefix of every Redis key we and Celery write.")
    app_name: str = Field("nficp", description="Celery app name.")
    queue: str = Field("nficp", description="Celery queue the API sends jobs to and workers consume.")

    # --- API ---------------------------------------------------------------------------------------
    api_keys: str = Field("", description="Comma-separated API keys; empty = no auth on /v1.")
    allow_unauthenticated_public: bool = Field(False, description="Let the API listen beyond loopback "
                                               "with no API keys (anyone who reaches it can submit and read "
                                               "every job); without it, it refuses to start (`nficp serve`, "
                                               "uvicorn, the image) or to answer (403).")
    auth_failures_per_minute: int = Field(20, ge=0, description="Missing or wrong API keys one client "
                                          "address may send per minute; past that every /v1 request from "
                                          "it is 429 (Retry-After) until the minute ends. 0 = unlimited.")
    rate_limit_per_minute: int = Field(1200, ge=0, description="Requests per minute per API key (or client "
                                       "address without auth) on /v1; 0 = unlimited.")
    cors_origins: str = Field("", description="Comma-separated allowed CORS origins; empty = CORS off.")
    max_upload_bytes: int = Field(MAX_UPLOAD_BYTES, gt=0, description="Cap on one uploaded scan, in bytes "
                                  "received (the API) and read (the worker's loader).")
    max_points: int = Field(MAX_POINTS, gt=0, description="Cap on the points (vertices) of one scan, at "
                            "submit and in the worker.")
    min_points: int = Field(MIN_POINTS, gt=0, description="Fewest points a scan may have.")
    max_batch_files: int = Field(64, gt=0, description="Most scans in one batch.")
    max_queued_per_key: int = Field(1000, ge=0, description="Unfinished (queued or running) jobs one API key "
                                    "(or client address without keys) may have; more are 429 "
                                    "too_many_queued. 0 = unlimited.")
    min_free_disk_bytes: int = Field(1_000_000_000, ge=0, description="Free space the data directory must "
                                     "keep beyond an upload's size; below it uploads are 507 "
                                     "insufficient_storage.")
    stale_upload_seconds: int = Field(3600, gt=0, description="Partial uploads (incoming/*.part) untouched "
                                      "this long are left by a crashed API and are deleted by the sweep.")
    validation_workers: int = Field(2, gt=0, description="Threads per API process that validate uploads "
                                    "(off the threadpool that serves polls and /healthz).")
    gpu_queue: str = Field("", description="Celery queue of GPU workers (e.g. nficp-gpu: start them with "
                           "NFICP_QUEUE=nficp-gpu NFICP_DEVICE=cuda). Jobs with option device=cuda go there; "
                           "unset, such jobs are refused (422 device_unavailable).")
    job_retention_seconds: int = Field(7 * 86400, ge=0, description="Seconds a finished (succeeded, failed "
                                       "or canceled) job's record and files are kept; then both are deleted "
                                       "and the job is 404. 0 = keep forever.")
    readiness_cache_seconds: float = Field(3.0, ge=0, description="How long /readyz reuses its last check.")
    callback_hosts: str = Field("", description="Comma-separated hosts job callbacks (callback_url) may go to: "
                                "names, IPs or *.example.com; empty = callbacks off (a callback_url is refused "
                                "with 422).")
    callback_allow_private: bool = Field(False, description="Let callbacks go to allowed hosts that resolve to "
                                         "private, loopback or link-local addresses (refused otherwise).")
    callback_secret: str = Field("", description="HMAC-SHA256 key that signs callbacks (X-Nficp-Signature); "
                                 "required when NFICP_CALLBACK_HOSTS is set.")
    callback_max_attempts: int = Field(8, ge=1, description="Tries of one callback before it is given up.")
    callback_backoff_seconds: float = Field(5.0, gt=0, description="Wait before a callback's second try; "
                                            "doubled after each failed try (at most an hour).")
    callback_timeout_seconds: float = Field(10.0, gt=0, description="Timeout of one callback request.")

    # --- workers -----------------------------------------------------------------------------------
    checkpoint: str | None = Field(None, description="Engine checkpoint; default: the one in the repository.")
    device: str = Field("auto", description="Worker device: auto, cpu or cuda.")
    body_model: str | None = Field(None, description="SMPL-format .pkl/.npz (e.g. SMPL_NEUTRAL.pkl, the path "
                                   "as workers see it) results are given in; the fit keeps the checkpoint's "
                                   "model (README, Body model). Read by the engine (model.body_model).")
    max_attempts: int = Field(3, ge=1, description="Runs a job may start (a worker dying mid-run uses one) before it "
                              "fails as too_many_attempts.")
    visibility_timeout: int = Field(3600, gt=0, description="Seconds before Redis re-delivers an unacked job "
                                    "(a worker died): must exceed the hard time limit.")
    unacked_restore_interval: int = Field(10, gt=0, description="Seconds between a worker's sweeps that "
                                          "re-queue jobs of dead workers.")
    task_soft_time_limit: int = Field(1500, gt=0, description="Seconds before a job is asked to stop (fails "
                                      "as timeout).")
    task_time_limit: int = Field(1800, gt=0, description="Seconds before a job's process is killed.")
    worker_max_memory_per_child_kb: int = Field(8_000_000, gt=0, description="Resident kB after which a "
                                                "worker child is replaced once its job ends.")
    engine_load_timeout: float = Field(900.0, gt=0, description="Seconds a job waits for its process's engine.")
    heartbeat_seconds: float = Field(5.0, gt=0, description="How often a worker process says it is alive.")
    lease_seconds: float = Field(30.0, ge=1, description="Lease of a running job, renewed by its worker every "
                                 "third of it; once it lapses (the run died) the job is requeued or failed "
                                 "within about 1.4x this.")

    serve_workers: int | None = Field(None, ge=0, description="Worker processes `nficp serve` runs beside "
                                      "the API (0 = API only, where workers run elsewhere); unset: its argument.")

    log_level: str = Field("INFO", description="Logging level.")

    @model_validator(mode="after")
    def _limits_below_visibility(self) -> "Settings":
        # A job still running when its visibility timeout passes is handed to a second worker: keep both
        # time limits strictly inside it so a delivery only reappears once its first run is surely over.
        if not self.task_soft_time_limit < self.task_time_limit < self.visibility_timeout:
            raise ValueError(
                "need task_soft_time_limit < task_time_limit < visibility_timeout, got "
                f"{self.task_soft_time_limit}, {self.task_time_limit}, {self.visibility_timeout}"
            )
        if self.min_points > self.max_points:
            raise ValueError("min_points must not exceed max_points")
        if self.callback_host_list and not self.callback_secret:
            raise ValueError("NFICP_CALLBACK_HOSTS is set but NFICP_CALLBACK_SECRET is empty: callbacks must be signed")
        return self

    @property
    def redis_url(self) -> str:
        return self.broker_url or DEFAULT_BROKER_URL

    @property
    def api_key_list(self) -> list[str]:
        return [k.strip() for k in self.api_keys.split(",") if k.strip()]

    @property
    def scan_limits(self) -> ScanLimits:
        return ScanLimits(self.max_upload_bytes, self.max_points, self.min_points)

    @property
    def callback_host_list(self) -> list[str]:
        return [h.strip() for h in self.callback_hosts.split(",") if h.strip()]

    @property
    def cors_origin_list(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
