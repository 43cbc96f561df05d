"""Training of the LVD16 backbone on synthetic scans (``nficp train``): resumable, logs to a JSON-lines file.

Each step draws fresh bodies and scans (the data is unlimited, so there is no epoch). A training example is a
normalised scan turned into a distance grid, query points (uniform in the grid, near the surface, and near the
template's starting positions used by vertex descent) and their target offsets to the 690 posed template
points, clamped in norm. Loss: L1 on the offsets (the authors' choice).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.body_model import BodyModel, load_body_model
from model.checkpoint import (CheckpointMismatch, body_model_fingerprint, load_checkpoint, load_training_state,
                              save_checkpoint)
from model.network import LVD16, NetworkConfig, clamp_offsets, distance_grid
from model.nficp import start_points
from model.runtime import apply_thread_cap, resolve_device
from model.scan_io import normalize
from model.synthetic import make_bodies, make_scan, random_scan_options, warp_body, ScanOptions
from model.template import Template, build_template


TILT_SD = 0.12  # radians (about 7 degrees): real people lean and real scanners are not levelled


@torch.no_grad()
def ema_update(average: dict[str, torch.Tensor], net: torch.nn.Module, decay: float) -> None:
    """average <- decay * average + (1 - decay) * weights, in place, for every floating tensor of ``net``'s
    state (an exponential moving average of the weights; integer buffers are copied)."""
    for name, value in net.state_dict().items():
        if value.is_floating_point():
            average[name].mul_(decay).add_(value.detach(), alpha=1.0 - decay)
        else:
            average[name].copy_(value)


@dataclass
class Example:
    grid: np.ndarray  # (C, G, G, G)
    queries: np.ndarray  # (Q, 3) normalised
    targets: np.ndarray  # (690, 3) posed template points, normalised
    scan: np.ndarray  # (N, 3) normalised scan points


def make_example(body, template: Template, cfg: NetworkConfig, rng: np.random.Generator,
                 scan_opts: ScanOptions | None = None, num_queries: int = 1500) -> Example:
    scan = make_scan(body, scan_opts or random_scan_options(rng), rng)
    pts, norm = normalize(scan.points)
    targets = norm.apply(body.vertices[template.indices])
    n_uniform, n_start = num_queries // 5, num_queries // 10
    n_surface = num_queries - n_uniform - n_start
    surface = pts[rng.integers(len(pts), size=n_surface)] + rng.normal(0, 0.05, (n_surface, 3))
    uniform = rng.uniform(-cfg.extent, cfg.extent, (n_uniform, 3))
    start = start_points(template, rng.uniform(-np.pi, np.pi))
    start = start[rng.integers(len(start), size=n_start)] + rng.normal(0, 0.03, (n_start, 3))
    queries = np.concatenate([surface, uniform, start]).clip(-cfg.extent, cfg.extent)
    return Example(distance_grid(pts, cfg), queries.astype(np.float32), targets.astype(np.float32),
                   pts.astype(np.float32))


def batch_tensors(examples: list[Example], device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    grid = torch.as_tensor(np.stack([e.grid for e in examples]), device=device)
    queries = torch.as_tensor(np.stack([e.queries for e in examples]), device=device)
    targets = torch.as_tensor(np.stack([e.targets for e in examples]), device=device)
    return grid, queries, targets


def offset_loss(net: LVD16, grid, queries, targets) -> torch.Tensor:
    """Mean L1 between predicted and clamped true offsets from each query to each template point."""
    pred = net(grid, queries)  # (B, Q, 690, 3)
    true = clamp_offsets(targets[:, None] - queries[:, :, None], net.cfg.offset_clamp)
    return (pred - true).abs().mean()


def train(out_dir: str | Path, steps: int = 3000, minutes: float | None = None, batch: int = 4,
          lr: float = 3e-4, device: str = "auto", seed: int = 0, cfg: NetworkConfig | None = None,
          num_queries: int = 1500, export: str | Path | None = None, log_every: int = 10,
          save_every: int = 50, body_model: BodyModel | None = None, init: str | Path | None = None,
          ema: float = 0.0) -> dict:
    """Train (or resume from ``out_dir/last.pt``) until ``steps`` or ``minutes`` run out.

    ``init``: a shipped checkpoint whose weights (and network configuration) a new run starts from, with a
    fresh optimiser; ignored when ``out_dir/last.pt`` exists (the run resumes instead). This is how a run goes
    on across machines: the optimiser state is not committed, the shipped weights are.

    Writes ``out_dir/last.pt`` (weights, optimiser, RNG state) every ``save_every`` steps,
    ``out_dir/log.jsonl`` (one line per ``log_every`` steps), and at the end the shippable checkpoint at
    ``export`` (default ``out_dir/lvd16.pt``). Returns a summary dict.

    ``ema`` > 0: the exported weights are an exponential moving average of the weights (decay ``ema`` a step),
    starting from the initial ones, instead of the last step's. Fine-tuning from a shipped checkpoint, the
    last weights of runs 9-11 each broke one or two real shapes that the start handled (session 20); an
    average over the last ~1/(1 - ema) steps, which keeps a share of the start, moves less at random.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    apply_thread_cap()
    dev = resolve_device(device)
    body_model = body_model or load_body_model()
    template = build_template(body_model.v_template.numpy(), body_model.faces)
    cfg = cfg or NetworkConfig()
    torch.manual_seed(seed)
    init_meta: dict = {}
    last = out / "last.pt"
    if init is not None and not last.exists():
        start = load_checkpoint(init, body_model=body_model)
        if start.template.fingerprint != template.fingerprint:
            raise CheckpointMismatch(f"{init}: trained for another template")
        cfg = start.network.cfg
        init_meta = {"init_from": start.id, "init_steps": int(start.meta.get("steps", 0))
                     + int(start.meta.get("init_steps", 0))}
    net = LVD16(cfg, template.segments).to(dev)
    if init_meta:
        net.load_state_dict(start.network.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    step, elapsed = 0, 0.0
    average = {k: v.detach().clone() for k, v in net.state_dict().items()} if ema > 0 else None
    if last.exists():
        state = load_training_state(last, map_location=dev)
        net.load_state_dict(state["net"])
        if average is not None:
            average = {k: v.to(dev) for k, v in state.get("ema", state["net"]).items()}
        opt.load_state_dict(state["opt"])
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        step, elapsed = state["step"], state["elapsed"]
        cfg = NetworkConfig.from_dict(state["config"])
        init_meta = state.get("init_meta", {})
    log = open(out / "log.jsonl", "a")
    started = time.time() - elapsed
    deadline = None if minutes is None else time.time() + minutes * 60
    running = []
    while step < steps and (deadline is None or time.time() < deadline):
        net.train()
        # Cosine decay to a tenth of lr, over whichever budget (steps or minutes) runs out first.
        frac = step / steps
        if deadline is not None:
            frac = max(frac, (time.time() - started) / (time.time() - started + deadline - time.time()))
        for group in opt.param_groups:
            group["lr"] = lr * (0.1 + 0.45 * (1 + np.cos(np.pi * min(frac, 1.0))))
        bodies = [warp_body(b, rng) for b in make_bodies(body_model, batch, rng, split="train", tilt_sd=TILT_SD)]
        examples = [make_example(b, template, cfg, rng, num_queries=num_queries) for b in bodies]
        loss = offset_loss(net, *batch_tensors(examples, dev))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if average is not None:
            ema_update(average, net, ema)
        step += 1
        running.append(loss.item())
        if step % log_every == 0:
            log.write(json.dumps({"step": step, "loss": float(np.mean(running)), "lr": opt.param_groups[0]["lr"],
                                  "elapsed_s": round(time.time() - started, 1), "device": str(dev)}) + "\n")
            log.flush()
            running = []
        if step % save_every == 0 or step >= steps:
            _save_state(last, net, opt, rng, step, time.time() - started, cfg, init_meta, average)
    _save_state(last, net, opt, rng, step, time.time() - started, cfg, init_meta, average)
    log.close()
    meta = {"body_model": body_model.name, "body_model_fingerprint": body_model_fingerprint(body_model),
            "steps": step, "batch": batch, "num_queries": num_queries, "lr": lr, "seed": seed,
            "train_wall_s": round(time.time() - started, 1), "device": str(dev),
            "torch_threads": torch.get_num_threads(), **({"ema": ema} if average is not None else {}), **init_meta}
    if average is not None:
        net.load_state_dict(average)
    ckpt_id = save_checkpoint(export or out / "lvd16.pt", net.cpu(), template, meta)
    return dict(meta, id=ckpt_id)


def _save_state(path: Path, net, opt, rng, step: int, elapsed: float, cfg: NetworkConfig,
                init_meta: dict | None = None, average: dict | None = None) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "step": step, "elapsed": elapsed,
                "config": cfg.to_dict(), "init_meta": init_meta or {},
                **({"ema": average} if average is not None else {})}, tmp)
    tmp.replace(path)


def export_checkpoint(run_dir: str | Path, path: str | Path, body_model: BodyModel | None = None) -> str:
    """Write the shippable checkpoint from a run's ``last.pt`` (e.g. while the run is still going): its
    moving average of the weights when the run keeps one (``train(ema=...)``), else its last weights."""
    state = load_training_state(Path(run_dir) / "last.pt")
    body_model = body_model or load_body_model()
    template = build_template(body_model.v_template.numpy(), body_model.faces)
    net = LVD16(NetworkConfig.from_dict(state["config"]), template.segments)
    net.load_state_dict(state.get("ema", state["net"]))
    meta = {"body_model": body_model.name, "body_model_fingerprint": body_model_fingerprint(body_model),
            "steps": state["step"], "train_wall_s": round(state["elapsed"], 1), **state.get("init_meta", {})}
    return save_checkpoint(path, net, template, meta)
