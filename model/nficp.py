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
from model.scan_io import normalize
from model.synthetic import yaw_matrix
from model.template import Template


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


@dataclass
class VoteResult:
    points: np.ndarray  # (690, 3) normalised template points voted by the scan's own points
    confidence: np.ndarray  # (690,) in (0, 1]: 1 where scan points sit on the template point, ~0 where none do
    labels: np.ndarray  # (N,) template point each scan point is nearest to (eq. 5's argmin)
    min_offset: np.ndarray  # (N,) that smallest predicted offset norm (normalised units)


def predicted_offsets(network: LVD16, feats: list[torch.Tensor], points: np.ndarray,
                      chunk: int = 2048) -> torch.Tensor:
    """(N, 690, 3) offsets the field predicts from normalised points (N, 3) to every template point."""
    device = next(network.parameters()).device
    q = torch.as_tensor(points, dtype=torch.float32, device=device)[None]
    with torch.no_grad():
        return torch.cat([network.decode(network.features(feats, q[:, i:i + chunk]))[0]
                          for i in range(0, q.shape[1], chunk)])


def vote_template_points(network: LVD16, feats: list[torch.Tensor], points: np.ndarray, k: int = 8,
                         scale: float = 0.02, segments: np.ndarray | None = None) -> VoteResult:
    """Template points from the field evaluated at the scan's own points (N, 3), no descent.

    Each scan point p_j predicts where every template point i lies: p_j + f(p_j)_i. Near the surface the
    offsets are short, inside the range the field was trained on (its targets are clamped), so the best
    witnesses of template point i are the ``k`` scan points with the smallest predicted offset to it; the
    estimate is the per-axis median of their votes. Vertex descent instead walks the field from the rest
    template, and on real people its arm points stop at the shoulders (docs/BENCHMARKS.md, realval); the
    votes come from the arms themselves. ``confidence`` = exp(-(mean witness offset / ``scale``)^2): a template
    point that no scan point lies on (hidden in a partial scan) gets ~0.

    With ``segments`` (690,) (the template point's segment, i.e. its head), a witness of template point i must
    itself be labelled (eq. 5) with a point of i's segment: on real people the field can predict short
    offsets from the chest to the hands, and a hand that no scan point is labelled with is better left to the
    body model (confidence 0) than voted onto the chest.
    """
    offsets = predicted_offsets(network, feats, points)  # (N, 690, 3)
    norms = offsets.norm(dim=-1)  # (N, 690)
    min_off, labels = norms.min(dim=1)
    k = min(k, norms.shape[0])
    ranked = norms
    if segments is not None:
        seg = torch.as_tensor(np.asarray(segments), device=norms.device)
        ranked = torch.where(seg[labels][:, None] == seg[None, :], norms, torch.full_like(norms, float("inf")))
    best, who = torch.topk(ranked, k, dim=0, largest=False)  # (k, 690)
    pts = torch.as_tensor(points, dtype=offsets.dtype, device=offsets.device)
    tpl = torch.arange(norms.shape[1], device=offsets.device)
    votes = pts[who] + offsets[who, tpl[None]]  # (k, 690, 3)
    estimate = votes.median(dim=0).values
    conf = torch.exp(-(best.mean(0) / scale) ** 2)  # inf (no witness in the segment) -> 0
    return VoteResult(points=estimate.cpu().numpy().astype(np.float64), confidence=conf.cpu().numpy(),
                      labels=labels.cpu().numpy(), min_offset=min_off.cpu().numpy())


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


def start_points(template: Template, yaw: float = 0.0) -> np.ndarray:
    """(690, 3) where vertex descent starts: the rest template, centred on its bbox, largest side 1, yawed."""
    pts, _ = normalize(template.points)
    return pts @ yaw_matrix(yaw).T
