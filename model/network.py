"""The LVD16 backbone: a distance-field encoder and a decoder with 16 local heads.

For a normalised scan (largest bounding-box side 1, centred) the encoder turns an unsigned-distance grid into
multi-scale feature volumes; for any query point q the decoder predicts the offsets from q to all 690
template points (Learned Vertex Descent, Corona et al. 2022). Each of the 16 heads predicts only the offsets of
the template points of its spectral segment (NF-ICP's LVD16). Offsets are trained clamped in norm, so that
moving a point by its own predicted offset is a bounded descent step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree
from torch import nn


@dataclass
class NetworkConfig:
    grid: int = 32  # distance-grid resolution per side
    extent: float = 0.8  # the grid spans [-extent, extent]^3 in normalised units
    stages: tuple[int, ...] = (16, 32, 64, 128)
    trunk: int = 256  # width of the shared first decoder layer
    head: int = 128  # width of each local head
    offset_clamp: float = 0.05 * float(np.sqrt(3.0))
    clamps: tuple[float, ...] = (0.02, 0.05, 0.1)  # clamped-distance channels

    @property
    def in_channels(self) -> int:
        return 1 + len(self.clamps) + 3

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        d = dict(d)
        d["stages"], d["clamps"] = tuple(d["stages"]), tuple(d["clamps"])
        return cls(**d)


def grid_centres(cfg: NetworkConfig) -> np.ndarray:
    """(G, G, G, 3) voxel centres, indexed [z, y, x] like a conv3d volume (D, H, W)."""
    axis = (np.arange(cfg.grid) + 0.5) / cfg.grid * 2 * cfg.extent - cfg.extent
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([x, y, z], axis=-1)


def distance_grid(points: np.ndarray, cfg: NetworkConfig) -> np.ndarray:
    """(C, G, G, G) float32 encoder input for normalised points (N, 3).

    Channels: raw unsigned distance, distances clamped at each of ``cfg.clamps`` (divided by the clamp), and the
    unit vector from the nearest scan point to the voxel centre (the distance gradient).
    """
    centres = grid_centres(cfg).reshape(-1, 3)
    # A voxel is 5 cm wide: a few thousand points describe the distance field as well as 50k do, much faster.
    points = points[:: max(1, len(points) // 4000)]
    dist, idx = cKDTree(points).query(centres, k=1, workers=-1)
    grad = (centres - points[idx]) / np.maximum(dist, 1e-6)[:, None]
    chans = [dist] + [np.minimum(dist, c) / c for c in cfg.clamps] + [grad[:, 0], grad[:, 1], grad[:, 2]]
    g = cfg.grid
    return np.stack(chans).reshape(len(chans), g, g, g).astype(np.float32)


class GridEncoder(nn.Module):
    """IF-Net-style encoder: two 3x3x3 convs per stage, max-pool between stages."""

    def __init__(self, cfg: NetworkConfig):
        super().__init__()
        blocks, c_in = [], cfg.in_channels
        for c in cfg.stages:
            blocks.append(nn.Sequential(
                nn.Conv3d(c_in, c, 3, padding=1), nn.ReLU(inplace=True),
                nn.Conv3d(c, c, 3, padding=1), nn.ReLU(inplace=True)))
            c_in = c
        self.blocks = nn.ModuleList(blocks)

    def forward(self, grid: torch.Tensor) -> list[torch.Tensor]:
        """grid (B, C, G, G, G) -> the input and each stage's feature volume."""
        feats, x = [grid], grid
        for i, block in enumerate(self.blocks):
            if i > 0:
                x = F.max_pool3d(x, 2)
            x = block(x)
            feats.append(x)
        return feats


def sample_features(feats: list[torch.Tensor], queries: torch.Tensor, extent: float) -> torch.Tensor:
    """Trilinear features of every volume at queries (B, Q, 3) -> (B, Q, C_total + 3)."""
    coords = (queries / extent).view(queries.shape[0], 1, 1, -1, 3)  # grid_sample wants (x, y, z) in [-1, 1]
    out = [F.grid_sample(f, coords, mode="bilinear", padding_mode="border", align_corners=False)
           .view(f.shape[0], f.shape[1], -1) for f in feats]
    return torch.cat(out + [queries.transpose(1, 2)], dim=1).transpose(1, 2)


class LocalHeads(nn.Module):
    """16 MLPs after a shared layer; head k predicts the offsets of the template points of segment k."""

    def __init__(self, c_in: int, segments: np.ndarray, trunk: int, width: int):
        super().__init__()
        segments = np.asarray(segments)
        self.num_heads = int(segments.max()) + 1
        sizes = np.bincount(segments, minlength=self.num_heads)
        self.max_size = int(sizes.max())
        # slot[i] = position of template point i in the heads' padded (H * max_size) output
        slot = np.empty(len(segments), dtype=np.int64)
        for k in range(self.num_heads):
            members = np.flatnonzero(segments == k)
            slot[members] = k * self.max_size + np.arange(len(members))
        self.register_buffer("slot", torch.as_tensor(slot), persistent=False)
        h = self.num_heads
        self.trunk = nn.Linear(c_in, trunk)
        self.w1 = nn.Parameter(torch.randn(h, trunk, width) * (2.0 / trunk) ** 0.5)
        self.b1 = nn.Parameter(torch.zeros(h, 1, width))
        self.w2 = nn.Parameter(torch.randn(h, width, self.max_size * 3) * (1.0 / width) ** 0.5 * 0.1)
        self.b2 = nn.Parameter(torch.zeros(h, 1, self.max_size * 3))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C) -> offsets (N, 690, 3)."""
        n = x.shape[0]
        t = F.relu(self.trunk(x))  # (N, trunk)
        hid = F.relu(torch.einsum("nc,hcw->hnw", t, self.w1) + self.b1)  # (H, N, W)
        out = torch.baddbmm(self.b2, hid, self.w2)  # (H, N, S*3)
        out = out.view(self.num_heads, n, self.max_size, 3).transpose(0, 1).reshape(n, -1, 3)
        return out[:, self.slot]


class LVD16(nn.Module):
    """Encoder + local heads. ``forward(grid, queries)`` -> offsets (B, Q, 690, 3)."""

    def __init__(self, cfg: NetworkConfig, segments: np.ndarray):
        super().__init__()
        self.cfg = cfg
        self.encoder = GridEncoder(cfg)
        c_feat = cfg.in_channels + sum(cfg.stages) + 3
        self.heads = LocalHeads(c_feat, segments, cfg.trunk, cfg.head)

    def encode(self, grid: torch.Tensor) -> list[torch.Tensor]:
        return self.encoder(grid)

    def features(self, feats: list[torch.Tensor], queries: torch.Tensor) -> torch.Tensor:
        return sample_features(feats, queries, self.cfg.extent)

    def decode(self, point_features: torch.Tensor) -> torch.Tensor:
        """(B, Q, C) -> (B, Q, 690, 3)."""
        b, q, c = point_features.shape
        return self.heads(point_features.reshape(b * q, c)).view(b, q, -1, 3)

    def forward(self, grid: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
        return self.decode(self.features(self.encode(grid), queries))


def clamp_offsets(offsets: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Scale offset vectors (..., 3) longer than max_norm down to it."""
    norm = offsets.norm(dim=-1, keepdim=True)
    return offsets * torch.clamp(max_norm / norm.clamp_min(1e-9), max=1.0)
