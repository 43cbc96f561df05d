"""Request and response models of the HTTP API (v1). No logic here; the job options schema is
``model.options.JobOptions``, the one the engine and the CLI use."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from model.options import JobOptions  # noqa: F401  (the one options schema: engine, CLI and API)

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]
JobKind = Literal["register", "correspondence"]


class ErrorInfo(BaseModel):
    code: str = Field(..., description="Stable machine-readable code, e.g. unparsable, too_large.")
    message: str


class ErrorResponse(BaseModel):
    error: ErrorInfo


class StageInfo(BaseModel):
    fraction: float = 0.0
    started_at: float | None = None
    seconds: float | None = None


class Progress(BaseModel):
    stage: str | None = Field(None, description="Stage running now (or last run).")
    fraction: float = Field(0.0, ge=0.0, le=1.0, description="Whole-job progress estimate.")
    stages: dict[str, StageInfo] = Field(default_factory=dict)


class InputInfo(BaseModel):
    slot: str = Field(..., description="scan, or scan_a / scan_b for a correspondence job.")
    file_type: str
    bytes: int
    points: int | None = None
    filename: str | None = Field(None, description="The client's filename, for display only.")
    source_job: str | None = Field(None, description="For a correspondence from finished jobs.")


class CallbackDelivery(BaseModel):
    status: Literal["pending", "retrying", "delivered", "failed"] = Field(
        ..., description="pending: not tried yet; retrying: a try failed, another is scheduled (backoff); "
        "delivered: the receiver answered 2xx; failed: given up (NFICP_CALLBACK_MAX_ATTEMPTS tries, or the "
        "host is no longer allowed).")
    attempts: int = Field(0, description="Tries made so far.")
    last_error: str | None = Field(None, description="Why the last try failed, e.g. `HTTP 503`, `ConnectError`.")
    delivered_at: float | None = Field(None, description="When the receiver acknowledged it (Unix seconds).")


class JobView(BaseModel):
    id: str
    kind: JobKind
    status: JobStatus
    created_at: float
    updated_at: float
    started_at: float | None = None
    finished_at: float | None = None
    attempts: int = 0
    options: dict = Field(default_factory=dict)
    inputs: list[InputInfo] = Field(default_factory=list)
    progress: Progress = Field(default_factory=Progress)
    error: ErrorInfo | None = None
    timings: dict[str, float] = Field(default_factory=dict, description="queued_s, run_s, total_s.")
    batch_id: str | None = None
    checkpoint_id: str | None = None
    files_deleted: bool = False
    callback: CallbackDelivery | None = Field(None, description="The completion callback's delivery, for a "
                                              "job submitted with `callback_url`; null otherwise.")
    links: dict[str, str] = Field(default_factory=dict)


class JobList(BaseModel):
    jobs: list[JobView] = Field(..., description="The caller's jobs, newest first.")
    next_cursor: str | None = Field(None, description="Pass as `cursor` for the next page; null on the last. "
                                    "A page filtered by status may hold fewer than `limit` jobs and still "
                                    "have a next page.")


class BatchView(BaseModel):
    id: str
    created_at: float
    counts: dict[str, int] = Field(..., description="Jobs of the batch by status.")
    done: bool = Field(..., description="Every job has finished (succeeded, failed or canceled).")
    jobs: list[JobView]
    links: dict[str, str] = Field(default_factory=dict)


class CorrespondenceFromJobs(BaseModel):
    """JSON body of POST /v1/correspondences between two finished registration jobs."""

    model_config = ConfigDict(extra="forbid")

    job_a: str
    job_b: str
    options: JobOptions | None = None


class Health(BaseModel):
    status: str


class Readiness(BaseModel):
    ready: bool
    broker: bool
    workers: int = Field(..., description="Worker processes with the engine loaded that answered lately.")
    checkpoints: list[str] = Field(default_factory=list)
    detail: str | None = None
