"""Job records (Redis) and artifact storage (data directory): the light module the API and workers share.

No torch, no engine import: the API process imports this.
"""

from .records import (CANCELED, FAILED, KIND_CORRESPONDENCE, KIND_REGISTER, QUEUED, RUNNING, STATUSES,
                      SUCCEEDED, TERMINAL, Job, JobStore, new_id, valid_id)
from .settings import Settings, get_settings
from .storage import ARTIFACTS, SCAN_TYPES, ArtifactStore
from .telemetry import Telemetry

__all__ = [
    "ARTIFACTS", "CANCELED", "FAILED", "KIND_CORRESPONDENCE", "KIND_REGISTER", "QUEUED", "RUNNING",
    "SCAN_TYPES", "STATUSES", "SUCCEEDED", "TERMINAL", "ArtifactStore", "Job", "JobStore", "Settings",
    "Telemetry", "get_settings", "new_id", "valid_id",
]
