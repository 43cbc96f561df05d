"""Artifact storage: one folder per job under ``<data_dir>/jobs/<id>/`` shared by the API and the workers.

Only two things name a file here: a job id (checked to be 32 hex digits) and a file type from a fixed
list. Nothing an upload says (its filename included) ever becomes part of a path.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .records import valid_id

# Input types the service accepts (the engine's scan_io decides what each means).
SCAN_TYPES = ("ply", "obj", "stl", "off", "xyz", "pts", "txt", "npy", "npz")
ARTIFACTS = {
    "result": ("result.json", "application/json"),
    "mesh": ("registered.ply", "application/octet-stream"),
    "correspondences": ("correspondences.npz", "application/octet-stream"),
    "params": ("params.npz", "application/octet-stream"),
    "matches": ("matches.npz", "application/octet-stream"),
}
SCAN_SLOTS = ("scan", "scan_a", "scan_b")


class ArtifactStore:
    def __init__(self, data_dir: str | os.PathLike):
        self.root = Path(data_dir).resolve()
        self.jobs = self.root / "jobs"

    def job_dir(self, job_id: str, create: bool = False) -> Path:
        if not valid_id(job_id):
            raise ValueError("not a job id")
        d = self.jobs / job_id
        if create:
            d.mkdir(parents=True, exist_ok=True)
        return d

    def scan_path(self, job_id: str, file_type: str, slot: str = "scan", create: bool = False) -> Path:
        if file_type not in SCAN_TYPES or slot not in SCAN_SLOTS:
            raise ValueError("not an accepted scan type or slot")
        return self.job_dir(job_id, create=create) / f"{slot}.{file_type}"

    def artifact_path(self, job_id: str, name: str) -> Path:
        return self.job_dir(job_id) / ARTIFACTS[name][0]

    def page_path(self, job_id: str, version: str) -> Path:
        """The viewer page of a finished job as built by viewer ``version`` (``viewer.page.page_version``),
        kept by the API after its first request (deleted with the job's other files)."""
        if not version.isalnum():
            raise ValueError("bad page version")
        return self.job_dir(job_id) / f"view-{version}.html"

    def work_dir(self, job_id: str, token: str) -> Path:
        """A private folder for one run; its files are moved into the job folder only when it succeeds,
        so a reader never sees half an artifact set."""
        if not token.isalnum():
            raise ValueError("bad token")
        d = self.job_dir(job_id) / f".work-{token}"
        d.mkdir(parents=True, exist_ok=True)
        return d

    def publish(self, job_id: str, work: Path) -> list[str]:
        dest = self.job_dir(job_id)
        moved = []
        for fname, _ in ARTIFACTS.values():
            src = work / fname
            if src.is_file():
                os.replace(src, dest / fname)  # atomic within one filesystem
                moved.append(fname)
        shutil.rmtree(work, ignore_errors=True)
        return moved

    def link_or_copy(self, src: Path, dst: Path) -> None:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copyfile(src, dst)

    def delete(self, job_id: str) -> None:
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
