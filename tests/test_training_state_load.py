"""A run's last.pt is read with torch.load(weights_only=True): resuming works, a crafted file runs nothing."""

from __future__ import annotations

import os
import pickle

import pytest
import torch

from model.checkpoint import load_training_state
from model.network import NetworkConfig
from model.train import export_checkpoint, train

SMALL = NetworkConfig(grid=16, stages=(8, 16), trunk=32, head=16)


class _Runs:
    def __init__(self, *args):
        self.args = args

    def __reduce__(self):
        return os.system, self.args


def test_resume_reads_the_state_with_weights_only(tmp_path):
    out = tmp_path / "run"
    train(out, steps=2, batch=1, cfg=SMALL, num_queries=100, save_every=1, device="cpu")
    state = load_training_state(out / "last.pt")
    # the optimiser's lr is a numpy float once the cosine schedule has set it: allowed, and only that
    assert state["step"] == 2 and type(state["opt"]["param_groups"][0]["lr"]).__module__ == "numpy"
    assert train(out, steps=3, batch=1, cfg=SMALL, num_queries=100, device="cpu")["steps"] == 3


@pytest.mark.parametrize("use", ["resume", "export"])
def test_a_crafted_last_pt_is_refused(tmp_path, use):
    out = tmp_path / "run"
    out.mkdir()
    marker = tmp_path / "pwned"
    torch.save({"step": 1, "evil": _Runs(f"touch {marker}")}, out / "last.pt")
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        if use == "resume":
            train(out, steps=2, batch=1, cfg=SMALL, num_queries=100, device="cpu")
        else:
            export_checkpoint(out, tmp_path / "x.pt")
    assert not marker.exists()
