"""Where the engine runs: the torch device and the CPU thread cap, shared by training and inference."""

from __future__ import annotations

import os

import torch


def resolve_device(device: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; ``cuda`` without a GPU is an error, not a silent fallback."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda asked for, but no CUDA device is available")
    return torch.device(device)


def cpu_threads() -> int | None:
    """The CPU thread cap ``NFICP_THREADS`` (at least 1), or None when unset (each library's default)."""
    value = os.environ.get("NFICP_THREADS")
    return max(1, int(value)) if value else None


def apply_thread_cap() -> None:
    """``NFICP_THREADS`` caps torch's CPU threads: on a machine that also runs other work, fewer threads than
    cores avoid OpenMP contention (measured: 10x slower at 2 threads on 2 busy cores, docs/BENCHMARKS.md).
    The nearest-neighbour queries' threads take the same cap (``model.nearest``)."""
    if cpu_threads() is not None:
        torch.set_num_threads(cpu_threads())
