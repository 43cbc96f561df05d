"""A pose prior for the 69 SMPL body-pose values: a Gaussian mixture plus a smooth hinge outside the joint bounds.

The mixture is fitted by a small, deterministic EM (numpy) on poses drawn from ``model.synthetic.sample_poses``
(the same anatomically bounded sampler the data uses, key poses included), in the spirit of the mixture prior of
Pavlakos et al. (2019) that the paper's fit uses. The hinge penalises each rotation-vector component beyond
``POSE_LOW``/``POSE_HIGH`` widened by a margin; the elbows are measured in their own frame: flexion about the
forearm's swing axis (``_ELBOW_AXIS``) may range from a straight arm to 2 rad, the rest must stay in the
elbow's small box.

Energy (per pose, ``PosePrior.forward``)::

    E(x) = -log sum_k w_k N(x; mu_k, S_k) - floor  +  hinge_weight * sum_i relu(|x_i - box_i| - margin)^2

where ``floor = min_k(-log w_k + 0.5 log det(2 pi S_k))`` so that E >= -log K and E ~ 0 at the mode of the
dominant component. Typical sampled poses score ~10..40, poses far outside the bounds hundreds or more.

``load_pose_prior()`` reads ``model/assets/pose_prior.npz`` (built and written when missing).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.body_model import NUM_BODY_POSE
from model.synthetic import _ELBOW_AXIS, POSE_HIGH, POSE_LOW, STRAIGHT_ELBOW, sample_poses

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_POSE_PRIOR = ASSETS / "pose_prior.npz"

#: Number of mixture components of the shipped prior (measured against a single Gaussian, docs/FITTING.md).
DEFAULT_COMPONENTS = 8
#: Rotation-vector slack (rad) beyond the sampler's bounds before the hinge starts.
DEFAULT_MARGIN = 0.1
DEFAULT_HINGE_WEIGHT = 1000.0
#: Elbow flexion range (rad) about ``_ELBOW_AXIS`` the hinge leaves free: from the straight arm to the
#: sampler's 2 rad (until session 16 it started at 0, the rest pose's 43-degree bend, so no fit could
#: straighten an arm).
ELBOW_FLEXION = (STRAIGHT_ELBOW, 2.0)


def _fit_gmm(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 60, var_floor: float = 1e-3,
             shrinkage: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EM for a full-covariance Gaussian mixture. x (N, D) -> weights (k,), means (k, D), covs (k, D, D).

    Initialised by k-means++ seeding and a few Lloyd steps; each covariance is shrunk towards its diagonal
    (``shrinkage``) and floored at ``var_floor`` on the diagonal, so thin components stay well conditioned.
    """
    n, d = x.shape
    # k-means++ seeding
    centres = [x[rng.integers(n)]]
    dist = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        centres.append(x[rng.choice(n, p=dist / dist.sum())])
        dist = np.minimum(dist, ((x - centres[-1]) ** 2).sum(1))
    means = np.stack(centres)
    for _ in range(10):
        lab = (((x[:, None] - means[None]) ** 2).sum(2)).argmin(1)
        means = np.stack([x[lab == j].mean(0) if np.any(lab == j) else means[j] for j in range(k)])
    resp = np.zeros((n, k))
    resp[np.arange(n), lab] = 1.0

    def m_step(resp):
        nk = resp.sum(0) + 1e-9
        w = nk / n
        mu = (resp.T @ x) / nk[:, None]
        cov = np.empty((k, d, d))
        for j in range(k):
            xc = x - mu[j]
            c = (resp[:, j, None] * xc).T @ xc / nk[j]
            c = (1 - shrinkage) * c + shrinkage * np.diag(np.diag(c))
            cov[j] = c + var_floor * np.eye(d)
        return w, mu, cov

    w, mu, cov = m_step(resp)
    prev = -np.inf
    for _ in range(iters):
        logp = _component_logpdf(x, w, mu, cov)  # (N, k) including log w
        top = logp.max(1, keepdims=True)
        ll = top[:, 0] + np.log(np.exp(logp - top).sum(1))
        resp = np.exp(logp - ll[:, None])
        w, mu, cov = m_step(resp)
        if ll.mean() - prev < 1e-4:
            break
        prev = ll.mean()
    return w, mu, cov


def _component_logpdf(x: np.ndarray, w: np.ndarray, mu: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N, k) log w_j + log N(x; mu_j, cov_j)."""
    from scipy.linalg import solve_triangular

    n, d = x.shape
    out = np.empty((n, len(w)))
    for j in range(len(w)):
        chol = np.linalg.cholesky(cov[j])
        z = solve_triangular(chol, (x - mu[j]).T, lower=True)
        out[:, j] = (np.log(w[j]) - np.log(np.diag(chol)).sum() - 0.5 * d * np.log(2 * np.pi)
                     - 0.5 * (z ** 2).sum(0))
    return out


def _elbow_slots() -> list[tuple[int, np.ndarray]]:
    """[(first pose slot, unit flexion axis)] for the two elbows (body joints 17, 18, 0-based)."""
    return [(j * 3, axis.astype(np.float64)) for j, axis in sorted(_ELBOW_AXIS.items())]


class PosePrior(torch.nn.Module):
    """Energy of body poses (B, 69) -> (B,): mixture negative log-likelihood (shifted) + bound hinge.

    Buffers: ``weights`` (K,), ``means`` (K, 69), ``precision_chol`` (K, 69, 69) with
    ``precision = L L^T``, ``log_norm`` (K,) = log w_k + log det L_k - floor, ``low``/``high`` (69,) box
    bounds (elbows: the small box around the flexion), ``elbow_axes`` (2, 3).
    """

    def __init__(self, weights: np.ndarray, means: np.ndarray, covs: np.ndarray, low: np.ndarray = POSE_LOW,
                 high: np.ndarray = POSE_HIGH, margin: float = DEFAULT_MARGIN,
                 hinge_weight: float = DEFAULT_HINGE_WEIGHT):
        super().__init__()
        weights, means, covs = (np.asarray(a, np.float64) for a in (weights, means, covs))
        prec = np.linalg.inv(covs)
        prec_chol = np.linalg.cholesky((prec + np.swapaxes(prec, 1, 2)) / 2)
        log_det_prec_chol = np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(1)
        d = means.shape[1]
        log_norm = np.log(weights) + log_det_prec_chol - 0.5 * d * np.log(2 * np.pi)
        floor = -log_norm.max()
        self.register_buffer("weights", torch.as_tensor(weights, dtype=torch.float32))
        self.register_buffer("means", torch.as_tensor(means, dtype=torch.float32))
        self.register_buffer("covs", torch.as_tensor(covs, dtype=torch.float32))
        self.register_buffer("precision_chol", torch.as_tensor(prec_chol, dtype=torch.float32))
        self.register_buffer("log_norm", torch.as_tensor(log_norm + floor, dtype=torch.float32))
        self.register_buffer("low", torch.as_tensor(np.asarray(low), dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(np.asarray(high), dtype=torch.float32))
        slots = _elbow_slots()
        self.elbow_slots = [s for s, _ in slots]
        self.register_buffer("elbow_axes", torch.as_tensor(np.stack([a for _, a in slots]), dtype=torch.float32))
        self.margin, self.hinge_weight = float(margin), float(hinge_weight)
        self.floor = float(floor)

    @property
    def num_components(self) -> int:
        return int(self.weights.shape[0])

    def mixture_energy(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(B, 69) -> (B,) shifted mixture NLL, >= -log K."""
        diff = body_pose[:, None, :] - self.means[None]  # (B, K, D)
        # Mahalanobis: |L^T diff|^2 with precision = L L^T
        z = torch.einsum("kde,bkd->bke", self.precision_chol, diff)
        logp = self.log_norm[None] - 0.5 * (z ** 2).sum(-1)
        return -torch.logsumexp(logp, dim=1)

    def nll(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(B, 69) -> (B,) plain mixture negative log-likelihood in nats (no shift, no hinge)."""
        return self.mixture_energy(body_pose) + self.floor

    def hinge_energy(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(B, 69) -> (B,) sum of squared excursions beyond the bounds plus margin (rad^2), unweighted."""
        pose = body_pose
        # Elbows: remove the flexion (clipped to its range) before the box test.
        parts = []
        start = 0
        for slot, axis in zip(self.elbow_slots, self.elbow_axes):
            parts.append(pose[:, start:slot])
            r = pose[:, slot:slot + 3]
            theta = (r * axis).sum(-1, keepdim=True).clamp(*ELBOW_FLEXION)
            parts.append(r - theta * axis)
            start = slot + 3
        parts.append(pose[:, start:])
        boxed = torch.cat(parts, dim=1)
        over = torch.relu(boxed - (self.high + self.margin)) + torch.relu((self.low - self.margin) - boxed)
        return (over ** 2).sum(-1)

    def forward(self, body_pose: torch.Tensor) -> torch.Tensor:
        """body_pose (B, 69) -> energy (B,)."""
        if body_pose.shape[-1] != NUM_BODY_POSE:
            raise ValueError(f"body_pose must have {NUM_BODY_POSE} values, got {tuple(body_pose.shape)}")
        return self.mixture_energy(body_pose) + self.hinge_weight * self.hinge_energy(body_pose)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"weights": self.weights.numpy().astype(np.float64), "means": self.means.numpy().astype(np.float64),
                "covs": self.covs.numpy().astype(np.float64), "low": self.low.numpy(), "high": self.high.numpy(),
                "margin": np.float64(self.margin), "hinge_weight": np.float64(self.hinge_weight)}

    @classmethod
    def from_arrays(cls, arrays) -> "PosePrior":
        return cls(arrays["weights"], arrays["means"], arrays["covs"], arrays["low"], arrays["high"],
                   float(arrays["margin"]), float(arrays["hinge_weight"]))


def build_pose_prior(num_samples: int = 20000, seed: int = 0, num_components: int = DEFAULT_COMPONENTS,
                     shrinkage: float = 0.05) -> PosePrior:
    """Fit the prior to ``num_samples`` poses of ``sample_poses`` (deterministic in ``seed``).

    ``num_components=1`` gives a single full-covariance Gaussian with ``shrinkage`` towards its diagonal.
    """
    rng = np.random.default_rng(seed)
    poses = sample_poses(num_samples, rng)
    if num_components == 1:
        mu = poses.mean(0, keepdims=True)
        c = np.cov(poses.T)
        c = (1 - shrinkage) * c + shrinkage * np.diag(np.diag(c)) + 1e-3 * np.eye(NUM_BODY_POSE)
        return PosePrior(np.ones(1), mu, c[None])
    w, mu, cov = _fit_gmm(poses, num_components, rng, shrinkage=shrinkage)
    return PosePrior(w, mu, cov)


def load_pose_prior(path: str | Path | None = None, device=None) -> PosePrior:
    """The prior stored at ``path`` (default ``model/assets/pose_prior.npz``), built and saved if missing."""
    path = Path(path) if path is not None else DEFAULT_POSE_PRIOR
    if path.exists():
        with np.load(path, allow_pickle=False) as data:
            prior = PosePrior.from_arrays({k: data[k] for k in data.files})
    else:
        prior = build_pose_prior()
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **prior.to_arrays())
    return prior.to(device) if device is not None else prior
