"""Checkpoints: the network's weights with the template, segments and body model they were trained for."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.body_model import BodyModel
from model.network import LVD16, NetworkConfig
from model.template import Template

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINTS / "lvd16.pt"


class CheckpointMismatch(RuntimeError):
    """The checkpoint was trained for another template or body model."""


def body_model_fingerprint(body_model: BodyModel) -> str:
    v = body_model.v_template.detach().cpu().numpy().astype(np.float32)
    return hashlib.sha256(v.round(5).tobytes() + body_model.faces.astype(np.int64).tobytes()).hexdigest()[:16]


@dataclass
class Checkpoint:
    network: LVD16
    template: Template
    meta: dict  # body_model fingerprint/name, training step, data, scores

    @property
    def id(self) -> str:
        return self.meta.get("id", "unknown")


def save_checkpoint(path: str | Path, network: LVD16, template: Template, meta: dict) -> str:
    """Write the weights (fp32, no optimiser state) and return the checkpoint id (hash of the weights)."""
    state = {k: v.detach().cpu() for k, v in network.state_dict().items()}
    digest = hashlib.sha256()
    for k in sorted(state):
        digest.update(k.encode() + state[k].numpy().tobytes())
    meta = dict(meta, id=f"lvd16-{digest.hexdigest()[:12]}", template_fingerprint=template.fingerprint)
    torch.save({"config": network.cfg.to_dict(), "state_dict": state,
                "template": {k: torch.as_tensor(v) for k, v in template.to_arrays().items()}, "meta": meta},
               Path(path))
    return meta["id"]


def _numpy_scalar_globals() -> list:
    """What a pickled numpy scalar needs (the optimiser's ``lr`` is a numpy float once the schedule sets it)."""
    try:
        from numpy._core.multiarray import scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import scalar
    return [scalar, np.dtype] + [type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_)]


def load_training_state(path: str | Path, map_location="cpu") -> dict:
    """A run's ``last.pt`` (weights, optimiser, RNG state) with ``weights_only=True``: tensors and plain
    Python values, plus numpy scalars and nothing else, so a crafted file cannot run code."""
    with torch.serialization.safe_globals(_numpy_scalar_globals()):
        return torch.load(path, map_location=map_location, weights_only=True)


def load_checkpoint(path: str | Path | None = None, body_model: BodyModel | None = None,
                    device: str | torch.device = "cpu") -> Checkpoint:
    """Load a checkpoint; refuse it (CheckpointMismatch) if it was trained for another body model."""
    path = Path(path) if path else DEFAULT_CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found (train one with `nficp train`)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    template = Template.from_arrays({k: v.numpy() for k, v in blob["template"].items()})
    meta = blob["meta"]
    if meta.get("template_fingerprint") != template.fingerprint:
        raise CheckpointMismatch(f"checkpoint {path.name}: its template does not match its recorded fingerprint")
    if body_model is not None:
        expected = meta.get("body_model_fingerprint")
        got = body_model_fingerprint(body_model)
        if expected != got:
            raise CheckpointMismatch(
                f"checkpoint {path.name} was trained for body model {meta.get('body_model')!r} "
                f"(fingerprint {expected}), but the loaded body model {body_model.name!r} has fingerprint {got}; "
                "use the body model it was trained for or retrain with `nficp train`")
        if int(template.indices.max()) >= body_model.num_vertices:
            raise CheckpointMismatch("checkpoint template indexes vertices the body model does not have")
    network = LVD16(NetworkConfig.from_dict(blob["config"]), template.segments)
    network.load_state_dict(blob["state_dict"])
    network.to(device).eval()
    return Checkpoint(network=network, template=template, meta=meta)
