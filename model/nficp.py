"""NF-ICP test-time self-supervision (eq. 5 and 6 of the paper) and vertex descent through the field.

NF-ICP: query the field at the scan's own points; for each point keep the template point whose predicted
offset is smallest (the correspondence the network suggests, eq. 5), and minimise the sum of those smallest
squared offsets with respect to the network weights (eq. 6). Every scan starts from the pristine weights: the
refinement tunes a copy.

By default only the decoder (the 16 heads and their shared layer) is tuned: the encoder's features at the scan
points are then computed once, and each step costs one small MLP forward and backward. ``tune="all"`` also
back-propagates into the encoder, as the authors do (slower on a CPU; compared in the benchmark).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from model.network import LVD16, distance_grid


@dataclass
class NFICPResult:
    network: LVD16  # the refined copy (the pristine network is untouched)
    feats: list[torch.Tensor]  # encoder volumes of the scan, from the refined network
    losses: list[float] = field(default_factory=list)  # eq. 6 before each step, and after the last


def encode_scan(network: LVD16, points: np.ndarray) -> list[torch.Tensor]:
    """Encoder volumes for normalised scan points (N, 3)."""
    device = next(network.parameters()).device
    grid = torch.as_tensor(distance_grid(points, network.cfg), device=device)[None]
    with torch.no_grad():
        return network.encode(grid)


def nficp_loss(offsets: torch.Tensor) -> torch.Tensor:
    """Eq. 6: mean over queries of the smallest squared offset norm. offsets (Q, 690, 3) -> scalar."""
    return (offsets ** 2).sum(-1).min(dim=1).values.mean()


def nficp_refine(network: LVD16, points: np.ndarray, steps: int = 20, lr: float = 1e-4,
                 num_queries: int = 500, tune: str = "decoder", seed: int = 0) -> NFICPResult:
    """Refine a copy of ``network`` on one scan (normalised points (N, 3)) by eq. 5-6."""
    net = copy.deepcopy(network)
    device = next(net.parameters()).device
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(points), size=min(num_queries, len(points)), replace=False)
    queries = torch.as_tensor(points[pick], dtype=torch.float32, device=device)[None]
    grid = torch.as_tensor(distance_grid(points, net.cfg), device=device)[None]
    losses: list[float] = []
    if tune == "decoder":
        params = list(net.heads.parameters())
        with torch.no_grad():
            point_feats = net.features(net.encode(grid), queries)
        predict = lambda: net.decode(point_feats)[0]  # noqa: E731
    elif tune == "all":
        params = list(net.parameters())
        predict = lambda: net(grid, queries)[0]  # noqa: E731
    else:
        raise ValueError(f"tune must be 'decoder' or 'all', not {tune!r}")
    opt = torch.optim.Adam(params, lr=lr)
    net.train()
    for _ in range(steps):
        loss = nficp_loss(predict())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    net.eval()
    with torch.no_grad():
        feats = net.encode(grid)
        losses.append(nficp_loss(net.decode(net.features(feats, queries))[0]).item())
    return NFICPResult(network=net, feats=feats, losses=losses)


@dataclass
class DescentResult:
    points: np.ndarray  # (690, 3) normalised registered template points
    residual: float  # mean norm of the last step: how far the field still wants to move the points


def vertex_descent(network: LVD16, feats: list[torch.Tensor], start: np.ndarray, steps: int = 30) -> DescentResult:
    """Move each template point by its own predicted offset, x_i <- x_i + f(x_i)_i, ``steps`` times."""
    device = next(network.parameters()).device
    x = torch.as_tensor(start, dtype=torch.float32, device=device)[None]  # (1, 690, 3)
    idx = torch.arange(x.shape[1], device=device)
    step = torch.zeros_like(x)
    with torch.no_grad():
        for _ in range(steps):
            offsets = network.decode(network.features(feats, x))  # (1, 690, 690, 3)
            step = offsets[:, idx, idx]
            x = (x + step).clamp(-network.cfg.extent, network.cfg.extent)
    return DescentResult(points=x[0].cpu().numpy().astype(np.float64), residual=float(step.norm(dim=-1).mean()))
