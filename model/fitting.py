"""Body-model fitting (steps 5 of DESIGN.md "The method"): fit to the 690 points, Chamfer refinement, SMPL+D.

All functions work in the metric frame of the body model (metres, Y up) and run on the device of their point
inputs (CPU or CUDA); the body model's arrays are copied there as needed. Stages:

``initial_alignment``  Umeyama (rotation + translation + scale) of the mean rest body's template points onto the
                       690 predicted points, then yaw hypotheses (k x 90 deg about the body's own up axis and about
                       +Y), each polished by a short global-only optimisation; the best one wins.
``fit_to_points``      L1 (per-point Euclidean) between the model's template vertices and the 690 points
                       + pose prior + |betas|^2; global parameters first, then all of them (Adam). Only the 690
                       template vertices are skinned (``Skinner`` on a vertex subset), so it is fast on a CPU.
``fit_to_points_batch`` the same for B targets in one optimisation of batch B (the orientation screening's
                       8 yaws); ``fit_to_points`` is its B = 1 case.
``refine_chamfer``     robust (Geman-McClure) Chamfer between the model's surface vertices and the scan, in both
                       directions, scan-to-model only (partial scans) or model-to-scan only (clutter), with the
                       same prior and shape regulariser; nearest neighbours by a k-d tree (``model.nearest``) on detached points (or
                       chunked ``cdist`` on CUDA), recomputed every few iterations.
``refine_detail``      SMPL+D: free per-vertex displacements on the posed mesh fitted to the scan in both
                       directions, regularised by a mesh Laplacian (uniform or cotangent) of the displacements.

Energies and weights are in ``FIT_WEIGHTS``, ``CHAMFER_WEIGHTS`` and the keyword arguments; docs/FITTING.md
reports what they give.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial.transform import Rotation
from smplx.lbs import batch_rigid_transform, batch_rodrigues

from model.body_model import NUM_BODY_POSE, BodyModel
from model.nearest import PointTree
from model.pose_prior import PosePrior
from model.template import main_component

__all__ = [
    "BodyParams",
    "Skinner",
    "FIT_WEIGHTS",
    "CHAMFER_WEIGHTS",
    "posed_vertices",
    "umeyama",
    "initial_alignment",
    "initial_alignment_batch",
    "fit_to_points",
    "fit_to_points_batch",
    "refine_chamfer",
    "refine_chamfer_batch",
    "refine_detail",
    "mesh_laplacian",
]

Direction = Literal["both", "scan_to_model", "model_to_scan"]

#: Weights of the fit to the 690 points: data term is the mean point distance in metres.
FIT_WEIGHTS: dict[str, float] = {"prior": 1e-5, "betas": 1e-6, "scale": 0.1}
#: Weights of the Chamfer refinement: data terms are mean Geman-McClure distances (m^2 scale).
CHAMFER_WEIGHTS: dict[str, float] = {"prior": 2e-7, "betas": 2e-8, "scale": 2e-6}


# --------------------------------------------------------------------------------------------------------------
# Parameters


@dataclass
class BodyParams:
    """SMPL-layout parameters of one body: betas (1, 10), body_pose (1, 69), global_orient (1, 3) axis-angle,
    transl (1, 3) metres, scale (1, 1) uniform factor about the origin applied before ``transl``."""

    betas: torch.Tensor
    body_pose: torch.Tensor
    global_orient: torch.Tensor
    transl: torch.Tensor
    scale: torch.Tensor

    def to_dict(self) -> dict[str, list[float]]:
        """Flat lists (JSON-ready): {"betas": [10 floats], "body_pose": [69], ...}."""
        return {f.name: getattr(self, f.name).detach().cpu().reshape(-1).tolist() for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict, device=None) -> "BodyParams":
        """Inverse of ``to_dict`` (also accepts nested lists or arrays)."""
        return cls(**{f.name: torch.as_tensor(np.asarray(data[f.name], np.float32).reshape(1, -1), device=device)
                      for f in fields(cls)})

    def detach(self) -> "BodyParams":
        """A detached copy (clones, no grad)."""
        return BodyParams(**{f.name: getattr(self, f.name).detach().clone() for f in fields(self)})

    def to(self, device) -> "BodyParams":
        return BodyParams(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def as_kwargs(self) -> dict[str, torch.Tensor]:
        """{"betas": ..., ...}, for ``BodyModel.forward(**params.as_kwargs())``."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def device(self) -> torch.device:
        return self.betas.device


# --------------------------------------------------------------------------------------------------------------
# Skinning of a vertex subset


class Skinner(torch.nn.Module):
    """Linear blend skinning of a subset of a ``BodyModel``'s vertices, identical to ``BodyModel.forward``.

    The joints come from the full mesh through a precomputed regressor of the shape space
    (``J = J_regressor @ (v_template + shapedirs betas)`` expanded once), so only the rows of the chosen vertices
    are skinned. ``indices`` (K,) vertex ids or None for all vertices.
    """

    def __init__(self, body_model: BodyModel, indices: np.ndarray | torch.Tensor | None = None, device=None):
        super().__init__()
        smpl = body_model.smpl
        dev = torch.device(device) if device is not None else smpl.v_template.device
        vt, sd = smpl.v_template.detach().cpu(), smpl.shapedirs.detach().cpu()
        jr, w = smpl.J_regressor.detach().cpu(), smpl.lbs_weights.detach().cpu()
        num_v = vt.shape[0]
        idx = torch.arange(num_v) if indices is None else torch.as_tensor(np.asarray(indices), dtype=torch.long)
        self.num_betas = sd.shape[-1]
        self.register_buffer("v_template", vt[idx].to(dev))  # (K, 3)
        self.register_buffer("shapedirs", sd[idx].to(dev))  # (K, 3, L)
        self.register_buffer("weights", w[idx].to(dev))  # (K, 24)
        self.register_buffer("j_template", (jr @ vt).to(dev))  # (24, 3)
        self.register_buffer("j_dirs", torch.einsum("jv,vcl->jcl", jr, sd).to(dev))  # (24, 3, L)
        self.register_buffer("parents", smpl.parents.detach().cpu().to(dev))
        pd = smpl.posedirs.detach().cpu()  # (207, V*3)
        if torch.count_nonzero(pd) > 0:
            pd = pd.view(pd.shape[0], num_v, 3)[:, idx].reshape(pd.shape[0], -1)
            self.register_buffer("posedirs", pd.to(dev))
        else:
            self.posedirs = None  # the Anny-built model has no pose correctives

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def forward(self, betas: torch.Tensor, body_pose: torch.Tensor, global_orient: torch.Tensor,
                transl: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """betas (B, L), body_pose (B, 69), global_orient (B, 3), transl (B, 3), scale (B, 1)
        -> vertices (B, K, 3), joints (B, 24, 3)."""
        b = betas.shape[0]
        v = self.v_template + torch.einsum("bl,kcl->bkc", betas, self.shapedirs)
        joints = self.j_template + torch.einsum("bl,jcl->bjc", betas, self.j_dirs)
        rot = batch_rodrigues(torch.cat([global_orient, body_pose], 1).reshape(-1, 3)).view(b, -1, 3, 3)
        if self.posedirs is not None:
            eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
            v = v + ((rot[:, 1:] - eye).reshape(b, -1) @ self.posedirs).view(b, -1, 3)
        j_posed, rel = batch_rigid_transform(rot, joints, self.parents, dtype=v.dtype)
        t = torch.einsum("kj,bjc->bkc", self.weights, rel[:, :, :3, :].reshape(b, -1, 12)).view(b, -1, 3, 4)
        verts = torch.einsum("bkmn,bkn->bkm", t[..., :3], v) + t[..., 3]
        s = scale[:, None]
        return verts * s + transl[:, None], j_posed * s + transl[:, None]


def posed_vertices(body_model: BodyModel, params: BodyParams) -> torch.Tensor:
    """(V, 3) vertices of the full mesh for ``params``, on the params' device, no grad."""
    with torch.no_grad():
        verts, _ = Skinner(body_model, device=params.device)(**params.as_kwargs())
    return verts[0]


# --------------------------------------------------------------------------------------------------------------
# Small helpers


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R (3, 3), t (3,)) minimising sum |s R src_i + t - dst_i|^2 for src, dst (N, 3)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, sig, vt = np.linalg.svd(cov)
    d = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2, 2] = -1
    rot = u @ d @ vt
    var_s = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(sig) @ d) / var_s)
    return s, rot, mu_d - s * rot @ mu_s


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _robust_l1(diff: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-point Euclidean norm of diff (..., 3), smoothed at 0."""
    return torch.sqrt((diff ** 2).sum(-1) + eps ** 2)


def _geman_mcclure(sq_dist: torch.Tensor, sigma: float) -> torch.Tensor:
    """rho(d) = sigma^2 d^2 / (d^2 + sigma^2): ~d^2 near 0, saturates at sigma^2 (outliers stop pulling)."""
    s2 = sigma * sigma
    return s2 * sq_dist / (sq_dist + s2)


def _nearest(query: torch.Tensor, ref: torch.Tensor, tree: PointTree | None = None,
             chunk: int = 4096) -> torch.Tensor:
    """(Q,) index of the nearest row of ref (R, 3) for each row of query (Q, 3), on query's device (no grad).

    CPU: a k-d tree (``PointTree``; ``tree`` may be a prebuilt one of ``ref``); CUDA: chunked ``torch.cdist``.
    """
    q = query.detach()
    if q.is_cuda:
        return _nearest_cdist(q, ref.detach(), chunk)
    if tree is None:
        tree = PointTree(ref.detach().cpu().numpy())
    _, idx = tree.query(q.cpu().numpy())
    return torch.as_tensor(idx, dtype=torch.long, device=query.device)


def _nearest_cdist(query: torch.Tensor, ref: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """(Q,) nearest-row indices by brute force in chunks of ``chunk`` queries (the GPU path of ``_nearest``)."""
    return torch.cat([torch.cdist(query[i:i + chunk], ref).argmin(1) for i in range(0, len(query), chunk)])


class _Free(torch.nn.Module):
    """Optimisable copies of BodyParams (log-scale inside), batch B."""

    def __init__(self, params: BodyParams):
        super().__init__()
        self.betas = torch.nn.Parameter(params.betas.detach().clone())
        self.body_pose = torch.nn.Parameter(params.body_pose.detach().clone())
        self.global_orient = torch.nn.Parameter(params.global_orient.detach().clone())
        self.transl = torch.nn.Parameter(params.transl.detach().clone())
        self.log_scale = torch.nn.Parameter(params.scale.detach().clamp_min(1e-6).log())

    def kwargs(self) -> dict[str, torch.Tensor]:
        return {"betas": self.betas, "body_pose": self.body_pose, "global_orient": self.global_orient,
                "transl": self.transl, "scale": self.log_scale.exp()}

    def params(self, i: int = 0) -> BodyParams:
        kw = self.kwargs()
        return BodyParams(**{k: v[i:i + 1].detach().clone() for k, v in kw.items()})

    def row(self, i: int) -> "_Free":
        """A new one-body ``_Free`` holding a copy of body i's raw parameters (log-scale as is: no exp/log
        round trip)."""
        one = _Free(self.params(i))
        one.load_state_dict({name: p.detach()[i:i + 1] for name, p in self.named_parameters()})
        return one

    def set_row(self, i: int, one: "_Free") -> None:
        """Body i's parameters := those of the one-body ``one``, in place."""
        with torch.no_grad():
            for name, p in one.named_parameters():
                getattr(self, name)[i:i + 1] = p

    def global_params(self) -> list[torch.nn.Parameter]:
        return [self.global_orient, self.transl, self.log_scale]

    def groups(self, betas_lr_mult: float) -> list[dict]:
        """Adam parameter groups; betas (range ~ +-5) move ``betas_lr_mult`` times faster than the rest."""
        return [{"params": [self.betas], "mult": betas_lr_mult},
                {"params": [self.body_pose, self.global_orient, self.transl, self.log_scale], "mult": 1.0}]


def _set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for g in opt.param_groups:
        g["lr"] = lr * g.get("mult", 1.0)


def _on(module: torch.nn.Module, device) -> torch.nn.Module:
    """``module`` itself if its buffers are on ``device``, else a copy moved there (the caller's stays put)."""
    buf = next(iter(module.buffers()), None)
    if buf is None or buf.device == torch.device(device):
        return module
    return copy.deepcopy(module).to(device)


def _lr_at(step: int, total: int, lr: float, final_frac: float = 0.1) -> float:
    """Cosine decay from lr to final_frac * lr."""
    t = step / max(total - 1, 1)
    return lr * (final_frac + (1 - final_frac) * 0.5 * (1 + math.cos(math.pi * t)))


# --------------------------------------------------------------------------------------------------------------
# Stage 5a: fit to the 690 points


def _batch_params(betas, pose, orient, transl, scale) -> BodyParams:
    return BodyParams(betas=betas, body_pose=pose, global_orient=orient, transl=transl, scale=scale)


def _yaw_hypotheses(rest: np.ndarray, root: np.ndarray, dst: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """The 8 starting similarities of ``initial_alignment`` for one target: (orient (8, 3) axis-angle,
    transl (8, 3), scale) placing the rest-pose template points ``rest`` (K, 3), root joint ``root`` (3,), onto
    ``dst`` (K, 3). Float64 numpy."""
    s, rot, _ = umeyama(rest, dst)
    hyps = [rot @ _rot_y(k * math.pi / 2) for k in range(4)] + [_rot_y(k * math.pi / 2) for k in range(4)]
    orient, transl = [], []
    for r in hyps:
        t = dst.mean(0) - s * r @ rest.mean(0)
        # BodyModel rotates about the root joint J0, then scales about the origin, then translates.
        transl.append(t + s * (r @ root - root))
        orient.append(Rotation.from_matrix(r).as_rotvec())
    return np.array(orient), np.array(transl), s


def initial_alignment_batch(body_model: BodyModel, template_indices: np.ndarray, points: torch.Tensor,
                            iters: int = 40, lr: float = 0.03, point_weights: torch.Tensor | None = None
                            ) -> tuple[BodyParams, np.ndarray]:
    """``initial_alignment`` of B targets at once: points (B, K, 3), point_weights (B, K) or None.

    The B x 8 hypotheses are polished in one Adam run of batch 8B; the loss is the sum of their own losses
    and Adam is elementwise, so each is polished as on its own. Returns (the best hypothesis of each target as
    one ``BodyParams`` of batch B, the (B, 8) final hypothesis losses).
    """
    device = points.device
    pts = points.detach().to(torch.float32)
    b, k = pts.shape[:2]
    wts = _normalised_weights_batch(point_weights, b, k, device)
    skin = Skinner(body_model, template_indices, device=device)
    rest = skin.v_template.cpu().numpy().astype(np.float64)  # rest pose, mean shape: LBS is the identity
    root = skin.j_template[0].cpu().numpy().astype(np.float64)
    per_target = [_yaw_hypotheses(rest, root, dst) for dst in pts.cpu().numpy().astype(np.float64)]
    nh = len(per_target[0][0])
    h = b * nh  # rows target-major: target i's hypotheses are rows i*nh .. i*nh + nh - 1
    f32 = {"dtype": torch.float32, "device": device}
    start = _batch_params(torch.zeros(h, skin.num_betas, device=device), torch.zeros(h, NUM_BODY_POSE, device=device),
                          torch.as_tensor(np.concatenate([o for o, _, _ in per_target]), **f32),
                          torch.as_tensor(np.concatenate([t for _, t, _ in per_target]), **f32),
                          torch.as_tensor(np.repeat([s for _, _, s in per_target], nh)[:, None], **f32))
    goal, goal_w = pts.repeat_interleave(nh, 0), wts.repeat_interleave(nh, 0)  # (h, K, 3), (h, K)
    free = _Free(start)
    opt = torch.optim.Adam(free.global_params(), lr=lr)
    losses = None
    for step in range(iters + 1):
        verts, _ = skin(**free.kwargs())
        per_hyp = (_robust_l1(verts - goal) * goal_w).sum(1)
        losses = per_hyp.detach()
        if step == iters:
            break
        _set_lr(opt, _lr_at(step, iters, lr))
        opt.zero_grad(set_to_none=True)
        per_hyp.sum().backward()  # no term couples two hypotheses: each gradient is its own loss's
        opt.step()
    losses = losses.view(b, nh)
    best = losses.argmin(1) + torch.arange(b, device=losses.device) * nh
    kw = free.kwargs()
    out = BodyParams(**{name: v[best].detach().clone() for name, v in kw.items()})
    return out, losses.cpu().numpy()


def initial_alignment(body_model: BodyModel, template_indices: np.ndarray, points: torch.Tensor,
                      iters: int = 40, lr: float = 0.03, return_all: bool = False,
                      point_weights: torch.Tensor | None = None) -> BodyParams | tuple[BodyParams, np.ndarray]:
    """Global orientation, translation and scale of the mean rest body for the 690 points (690, 3).

    Umeyama of the rest-pose template points onto ``points`` gives a first similarity (any yaw, even upside
    down). A posed body (sitting, bending) can make it face backwards, so 8 hypotheses are polished by ``iters``
    Adam steps on the L1 data term with betas and pose held at zero: the Umeyama rotation spun by k x 90 deg about
    the body's own up axis, and pure rotations by k x 90 deg about +Y (upright bodies) at the Umeyama scale.
    Returns the best as ``BodyParams`` (betas and pose zero) on ``points``' device; with ``return_all`` also
    the (8,) final losses of the hypotheses. ``point_weights`` (690,) weight the data term (see
    ``fit_to_points``). ``initial_alignment_batch`` of one target.
    """
    out, losses = initial_alignment_batch(body_model, template_indices, points[None], iters, lr,
                                          None if point_weights is None else point_weights[None])
    return (out, losses[0]) if return_all else out


def _normalised_weights_batch(weights: torch.Tensor | None, b: int, n: int, device) -> torch.Tensor:
    """(b, n) float32 weights, each row of ``weights`` (b, n) clamped at 0 and scaled to sum 1 (uniform when
    None), so weighted sums are means."""
    if weights is None:
        return torch.full((b, n), 1.0 / n, device=device)
    w = torch.as_tensor(weights, dtype=torch.float32, device=device).clamp_min(0)
    return w / w.sum(-1, keepdim=True).clamp_min(1e-12)


def _shape_solution(skin: Skinner, body_pose: torch.Tensor, global_orient: torch.Tensor, pts: torch.Tensor,
                    w_betas: float, w_scale: float, irls: int = 3, delta: float = 0.005,
                    point_weights: torch.Tensor | None = None) -> torch.Tensor:
    """(B, 4 + L) float64 (s, c = s betas (L), t (3)) of the closed-form shape fit of B bodies posed by
    body_pose (B, 69) and global_orient (B, 3) to pts (B, K, 3), point_weights (B, K) or None (see
    ``_solve_shape``). One batched least squares per IRLS round: LAPACK solves each matrix on its own."""
    with torch.no_grad():
        nb = skin.num_betas
        dev = pts.device
        b, k = pts.shape[:2]
        basis = torch.cat([torch.zeros(1, nb, device=dev), torch.eye(nb, device=dev)])  # (1 + L, L)
        rep = lambda x: x.detach().repeat_interleave(nb + 1, 0)  # each body's pose once per basis shape
        verts, _ = skin(basis.repeat(b, 1), rep(body_pose), rep(global_orient),
                        torch.zeros(b * (nb + 1), 3, device=dev), torch.ones(b * (nb + 1), 1, device=dev))
        verts = verts.view(b, nb + 1, k, 3)
        v0 = verts[:, 0].double()  # (B, K, 3)
        dirs = (verts[:, 1:] - verts[:, :1]).double().permute(0, 2, 3, 1)  # (B, K, 3, L)
        eye = torch.eye(3, dtype=torch.float64, device=dev).expand(b, k, 3, 3)
        a = torch.cat([v0[..., None], dirs, eye], dim=3).reshape(b, 3 * k, nb + 4)  # unknowns (s, c, t)
        rhs_pts = pts.double().reshape(b, -1)
        # ridge rows: sqrt(w) (s - 1), sqrt(w) c (~ s betas), scaled to the mean-distance data term
        reg = torch.zeros(nb + 1, nb + 4, dtype=torch.float64, device=dev)
        reg[0, 0] = math.sqrt(w_scale)
        reg[1:, 1:nb + 1] = math.sqrt(w_betas) * torch.eye(nb, dtype=torch.float64, device=dev)
        reg_b = torch.zeros(nb + 1, dtype=torch.float64, device=dev)
        reg_b[0] = math.sqrt(w_scale)
        prior_w = _normalised_weights_batch(point_weights, b, k, dev).double() * k  # mean 1
        wts = torch.ones(b, k, dtype=torch.float64, device=dev)
        x = None
        for _ in range(irls):
            # weighted LS of sum_i w_i |r_i|^2 / (2 delta K) approximates the mean L1 term
            sw = (wts * prior_w / (k * delta)).sqrt().repeat_interleave(3, dim=1)  # (B, 3K)
            lhs = torch.cat([a * sw[..., None], reg.expand(b, -1, -1)], dim=1)
            rhs = torch.cat([rhs_pts * sw, reg_b.expand(b, -1)], dim=1)
            x = torch.linalg.lstsq(lhs, rhs[..., None]).solution[..., 0]  # (B, 4 + L)
            res = ((a @ x[..., None])[..., 0] - rhs_pts).view(b, k, 3).norm(dim=-1)
            wts = delta / torch.clamp(res, min=delta)
        return x


def _solve_shape(skin: Skinner, free: "_Free", pts: torch.Tensor, w_betas: float, w_scale: float,
                 irls: int = 3, delta: float = 0.005, point_weights: torch.Tensor | None = None) -> None:
    """Closed-form (IRLS for the L1 data term) update of scale, betas and transl of each of the B bodies of
    ``free`` for its current pose, in place; pts (B, K, 3), point_weights (B, K) or None.

    For a fixed pose and orientation the model's vertices are affine in betas, so the output
    ``s (v0 + D betas) + t = s v0 + D c + t`` is linear in (s, c = s betas, t): a 14-unknown weighted least
    squares with ridge terms standing in for the regularisers. This is the direction plain gradient steps crawl
    along (size is shared between scale and betas), so a few solves during the fit save hundreds of steps.
    """
    nb = skin.num_betas
    x = _shape_solution(skin, free.body_pose, free.global_orient, pts, w_betas, w_scale, irls, delta,
                        point_weights)
    with torch.no_grad():
        for i, row in enumerate(x):
            s_new = float(row[0])
            if not (0.2 < s_new < 5.0) or not math.isfinite(s_new):
                continue  # degenerate (e.g. collapsed points): keep this body's gradient-based estimate
            free.log_scale[i].fill_(math.log(s_new))
            free.betas[i].copy_((row[1:nb + 1] / s_new).float())
            free.transl[i].copy_(row[nb + 1:].float())


def _fit_energy(skin: Skinner, free: "_Free", pts: torch.Tensor, wts: torch.Tensor, prior: PosePrior,
                w: dict[str, float], prior_scale: float, smooth: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-body energy of ``fit_to_points`` for the B bodies of ``free``: pts (B, K, 3), normalised wts (B, K)
    -> (energy (B,), prior energy (B,)); the prior's weight is ``prior_scale`` x w["prior"] (the anneal)."""
    kw = free.kwargs()
    verts, _ = skin(**kw)
    data = (_robust_l1(verts - pts, eps=smooth) * wts).sum(1)
    prior_e = prior(kw["body_pose"])
    energy = (data + prior_scale * w["prior"] * prior_e + w["betas"] * (kw["betas"] ** 2).sum(-1)
              + w["scale"] * (free.log_scale ** 2).sum(-1))
    return energy, prior_e


def _lbfgs_polish(skin: Skinner, free: "_Free", pts: torch.Tensor, wts: torch.Tensor, prior: PosePrior,
                  w: dict[str, float], smooth: float, max_iter: int) -> tuple[torch.Tensor, torch.Tensor]:
    """L-BFGS (strong Wolfe) on all parameters of a one-body ``free`` (pts (1, K, 3), wts (1, K)), in place.
    Returns (L-BFGS's loss: that of its first evaluation, the prior energy of its last), both scalars.

    Per body, not batched: its line search and curvature history are over the whole parameter vector, so one
    run of batch B would couple the bodies."""
    lbfgs = torch.optim.LBFGS(free.parameters(), lr=1.0, max_iter=max_iter, history_size=20,
                              line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)
    last: dict[str, torch.Tensor] = {}

    def closure():
        lbfgs.zero_grad(set_to_none=True)
        e, last["prior"] = _fit_energy(skin, free, pts, wts, prior, w, 1.0, smooth)
        e = e[0]
        e.backward()
        return e

    loss = lbfgs.step(closure)
    return loss, last["prior"][0]


def _prior_anneal(step: int, iters: int) -> float:
    """The prior weight's factor at Adam step ``step`` of ``iters``: 10 at the start, 1 from half-way on."""
    return 1.0 + 9.0 * max(0.0, 1.0 - step / (0.5 * iters))


def fit_to_points(body_model: BodyModel, template_indices: np.ndarray, points: torch.Tensor, prior: PosePrior,
                  iters: int = 400, weights: dict[str, float] | None = None, lr: float = 0.03,
                  init: BodyParams | None = None, global_iters: int = 40,
                  betas_lr_mult: float = 5.0, lbfgs_iters: int = 100,
                  smooth: float = 1e-6, shape_solves: tuple[float, ...] = (0.3, 0.6),
                  point_weights: torch.Tensor | None = None) -> tuple[BodyParams, dict]:
    """Fit the body model to the 690 predicted template points ``points`` (690, 3), metres.

    Energy: sum_i a_i |v_i - p_i|_2 + w_prior * prior(body_pose) + w_betas * |betas|^2 + w_scale * log(scale)^2,
    with a_i the ``point_weights`` (690,) normalised to sum 1 (uniform by default: the mean distance), so
    template points the network is unsure of (unseen in a partial scan) pull less;
    with v_i the model's template vertices (``template_indices``, (690,) vertex ids) and ``weights`` overriding
    ``FIT_WEIGHTS``. Schedule:

    1. ``initial_alignment`` (or ``init``): global-only, ``global_iters`` steps per yaw hypothesis;
    2. Adam on all parameters for ``iters`` steps (cosine lr decay from ``lr``, betas ``betas_lr_mult`` x
       faster; the prior weight starts 10x higher and decays to its value over the first half); at the
       fractions ``shape_solves`` of the run, scale/betas/transl are re-solved in closed form
       (``_solve_shape``: size is shared by scale and betas, a valley gradient steps crawl along);
    3. ``lbfgs_iters`` L-BFGS evaluations (strong Wolfe) on all parameters, which settles the near-flat
       root-orientation / hip / spine trade-off Adam leaves a few degrees off.

    ``smooth`` (m) smooths the per-point norm at 0. Returns (params on ``points``' device, info) with info keys
    "loss", "data" (final mean point distance, m), "prior" (energy), "seconds", "hypothesis_losses".
    ``fit_to_points_batch`` of one target.
    """
    [(params, info)] = fit_to_points_batch(body_model, template_indices, points[None], prior, iters, weights, lr,
                                           None if init is None else [init], global_iters, betas_lr_mult,
                                           lbfgs_iters, smooth, shape_solves,
                                           None if point_weights is None else point_weights[None])
    return params, info


def fit_to_points_batch(body_model: BodyModel, template_indices: np.ndarray, points: torch.Tensor,
                        prior: PosePrior, iters: int = 400, weights: dict[str, float] | None = None,
                        lr: float = 0.03, init: list[BodyParams] | None = None, global_iters: int = 40,
                        betas_lr_mult: float = 5.0, lbfgs_iters: int = 100, smooth: float = 1e-6,
                        shape_solves: tuple[float, ...] = (0.3, 0.6),
                        point_weights: torch.Tensor | None = None) -> list[tuple[BodyParams, dict]]:
    """``fit_to_points`` of B targets points (B, K, 3) at once, each with its own body; point_weights (B, K)
    or None, ``init`` one BodyParams (batch 1) per target or None.

    The alignment and the Adam stage are one optimisation of batch B: the loss is the sum of the bodies' own
    energies, so each body's gradient is exactly its own, and Adam is elementwise, so this is B independent fits
    (up to float32 summation order) at about the per-step overhead (autograd, Adam, Python) of one. The shape
    solves are one batched least squares; L-BFGS (``lbfgs_iters`` > 0) runs per target (``_lbfgs_polish``).
    Returns per target (params on ``points``' device, info) as ``fit_to_points``; "seconds" is its share (1/B)
    of the call's wall time, "batch_seconds" the whole call's and "batch_size" B.
    """
    t0 = time.perf_counter()
    w = {**FIT_WEIGHTS, **(weights or {})}
    device = points.device
    pts = points.detach().to(torch.float32)
    if pts.ndim != 3 or pts.shape[-1] != 3:
        raise ValueError(f"points must be (B, K, 3), got {tuple(pts.shape)}")
    b, k = pts.shape[:2]
    if init is not None and len(init) != b:
        raise ValueError(f"need one init per target, got {len(init)} for {b} targets")
    wts = _normalised_weights_batch(point_weights, b, k, device)
    hyp_losses = None
    if init is None:
        start, hyp_losses = initial_alignment_batch(body_model, template_indices, pts, iters=global_iters,
                                                    point_weights=wts)
    else:
        start = _stack_params(init, device)
    skin = Skinner(body_model, template_indices, device=device)
    prior = _on(prior, device)
    free = _Free(start)

    losses = prior_e = torch.zeros(b)
    opt = torch.optim.Adam(free.groups(betas_lr_mult), lr=lr)
    solve_steps = {int(f * iters) for f in shape_solves}
    for step in range(iters):
        if step in solve_steps:
            _solve_shape(skin, free, pts, w["betas"], w["scale"], point_weights=wts)
        _set_lr(opt, _lr_at(step, iters, lr))
        losses, prior_e = _fit_energy(skin, free, pts, wts, prior, w, _prior_anneal(step, iters), smooth)
        opt.zero_grad(set_to_none=True)
        losses.sum().backward()  # no term couples two bodies: each body's gradient is its own energy's
        opt.step()
    losses, prior_e = [float(x) for x in losses.detach()], [float(x) for x in prior_e.detach()]
    if lbfgs_iters > 0:
        for i in range(b):
            one = free.row(i)
            loss_i, prior_i = _lbfgs_polish(skin, one, pts[i:i + 1], wts[i:i + 1], prior, w, smooth, lbfgs_iters)
            losses[i], prior_e[i] = float(loss_i.detach()), float(prior_i.detach())
            free.set_row(i, one)
    with torch.no_grad():
        verts, _ = skin(**free.kwargs())
        final = (_robust_l1(verts - pts) * wts).sum(1)  # the plain mean distance, without ``smooth``
    seconds = time.perf_counter() - t0
    return [(free.params(i), {"loss": losses[i], "data": float(final[i]), "prior": prior_e[i],
                              "seconds": seconds / b, "batch_seconds": seconds, "batch_size": b,
                              "hypothesis_losses": None if hyp_losses is None else hyp_losses[i].tolist()})
            for i in range(b)]


# --------------------------------------------------------------------------------------------------------------
# Stage 5b: Chamfer refinement


def _surface_indices(body_model: BodyModel) -> np.ndarray:
    """Vertex ids of the main connected component (drops eyes and loose parts the scan cannot see)."""
    return main_component(body_model.faces, body_model.num_vertices)


def _chamfer_terms(verts: torch.Tensor, scan: torch.Tensor, direction: str, nn_s2m: torch.Tensor | None,
                   nn_m2s: torch.Tensor | None, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean robust distances (scan->model, model->scan) of one body, verts (K, 3), scan (N, 3), for fixed
    nearest-neighbour indices nn_s2m (N,), nn_m2s (K,); zeros if unused. ``_chamfer_terms_batch`` of B = 1."""
    s2m, m2s = _chamfer_terms_batch(verts[None], scan, direction, None if nn_s2m is None else nn_s2m[None],
                                    None if nn_m2s is None else nn_m2s[None], sigma)
    return s2m[0], m2s[0]


def _chamfer_terms_batch(verts: torch.Tensor, scan: torch.Tensor, direction: str, nn_s2m: torch.Tensor | None,
                         nn_m2s: torch.Tensor | None, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-body mean robust distances (scan->model (B,), model->scan (B,)) of verts (B, K, 3) against one scan
    (N, 3), for fixed indices nn_s2m (B, N) and nn_m2s (B, K) (-1: a vertex without a match); zeros if unused."""
    zero = verts.new_zeros(verts.shape[0])
    s2m = m2s = zero
    if direction in ("both", "scan_to_model"):
        rows = torch.arange(verts.shape[0], device=verts.device)[:, None]
        s2m = _geman_mcclure(((scan[None] - verts[rows, nn_s2m]) ** 2).sum(-1), sigma).mean(-1)
    if direction in ("both", "model_to_scan"):
        rho = _geman_mcclure(((verts - scan[nn_m2s.clamp_min(0)]) ** 2).sum(-1), sigma)
        # an unmatched vertex adds 0 but still counts in the mean, so the term's scale does not depend on how
        # many vertices found a part
        m2s = torch.where(nn_m2s >= 0, rho, torch.zeros_like(rho)).mean(-1)
    return s2m, m2s


def _subsample(n: int, max_points: int | None, seed: int) -> torch.Tensor | None:
    """(max_points,) CPU indices of a random subset (``seed``) of n rows, or None when n <= max_points."""
    if max_points is None or n <= max_points:
        return None
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_points]


def _working_scan(scan_points: torch.Tensor, max_points: int | None, seed: int,
                  labels: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray | None]:
    """The scan (N, 3) as detached float32, randomly subsampled (``seed``) to at most ``max_points``, and the
    matching rows of the per-point ``labels`` (N,) if given."""
    scan = scan_points.detach().to(torch.float32)
    keep = _subsample(len(scan), max_points, seed)
    if keep is not None:
        scan = scan[keep.to(scan.device)]
        labels = None if labels is None else np.asarray(labels)[keep.numpy()]
    return scan, labels


class PartMatcher:
    """Nearest neighbours that stay inside body parts: a scan point labelled part k (by the network) is matched
    only to model vertices of part k, and a model vertex of part k only to scan points labelled k.

    Plain Chamfer lets a model arm folded on the chest settle there, since the chest points are near; with
    part labels the model's arm vertices can only reach the scan's arm points, however far. Scan points with
    label -1 (unsure) match any vertex that has a part; vertices with label -1, and those of a part with no
    labelled scan point, get -1 (no model -> scan term: they follow their skeleton).
    ``vertex_labels`` (K,) part of each model vertex in the refinement's vertex subset, ``scan_labels`` (N,).
    """

    def __init__(self, vertex_labels: np.ndarray, scan_labels: np.ndarray, scan: np.ndarray):
        self.vertex_labels, self.scan_labels = np.asarray(vertex_labels), np.asarray(scan_labels)
        self.scan = np.asarray(scan)
        self.parts = np.unique(self.vertex_labels[self.vertex_labels >= 0])
        self.vertex_members = {k: np.flatnonzero(self.vertex_labels == k) for k in self.parts}
        self.scan_members = {k: np.flatnonzero(self.scan_labels == k) for k in self.parts}
        self.scan_trees = {k: PointTree(self.scan[m]) for k, m in self.scan_members.items() if len(m) > 0}
        self.unlabelled = np.flatnonzero(~np.isin(self.scan_labels, self.parts))
        labelled = np.flatnonzero(self.vertex_labels >= 0)
        self.labelled_vertices = labelled if len(labelled) else np.arange(len(self.vertex_labels))

    def match(self, verts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(scan -> model (N,), model -> scan (K,)) nearest indices within parts, on ``verts``' device."""
        v = verts.detach().cpu().numpy()
        s2m = np.empty(len(self.scan), dtype=np.int64)
        m2s = np.full(len(v), -1, dtype=np.int64)  # vertices of no part (label -1) follow their skeleton
        for k in self.parts:
            vm, sm = self.vertex_members[k], self.scan_members[k]
            if len(sm):
                s2m[sm] = vm[PointTree(v[vm]).query(self.scan[sm])[1]]
                m2s[vm] = sm[self.scan_trees[k].query(v[vm])[1]]
            else:
                m2s[vm] = -1  # no scan point of this part: its vertices follow the skeleton, not the scan
        if len(self.unlabelled):
            lv = self.labelled_vertices
            s2m[self.unlabelled] = lv[PointTree(v[lv]).query(self.scan[self.unlabelled])[1]]
        dev = verts.device
        return torch.as_tensor(s2m, device=dev), torch.as_tensor(m2s, device=dev)


def _matches(verts: torch.Tensor, scan: torch.Tensor, direction: str, scan_tree: PointTree | None
             ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Nearest-neighbour indices (scan -> model, model -> scan) for the terms ``direction`` uses, else None."""
    nn_s2m = _nearest(scan, verts) if direction in ("both", "scan_to_model") else None
    nn_m2s = _nearest(verts, scan, scan_tree) if direction in ("both", "model_to_scan") else None
    return nn_s2m, nn_m2s


def _mean_distances(verts: torch.Tensor, scan: torch.Tensor, scan_tree: PointTree | None) -> dict[str, float]:
    """Mean nearest distances scan -> model ("s2m") and model -> scan ("m2s"), metres."""
    with torch.no_grad():
        a = (scan - verts[_nearest(scan, verts)]).norm(dim=-1).mean()
        b = (verts - scan[_nearest(verts, scan, scan_tree)]).norm(dim=-1).mean()
    return {"s2m": float(a), "m2s": float(b)}


def refine_chamfer(body_model: BodyModel, params: BodyParams, scan_points: torch.Tensor,
                   direction: Direction = "both", prior: PosePrior | None = None, iters: int = 150,
                   lr: float = 0.01, sigma: tuple[float, float] = (0.05, 0.015), nn_every: int = 2,
                   weights: dict[str, float] | None = None, max_scan_points: int | None = 20000,
                   seed: int = 0, betas_lr_mult: float = 5.0, scan_labels: np.ndarray | None = None,
                   vertex_labels: np.ndarray | None = None, vertex_stride: int = 1) -> tuple[BodyParams, dict]:
    """Chamfer refinement of all parameters against a scan (N, 3), metres.

    Energy: GM(scan->model) + GM(model->scan) (or one of them, ``direction``) over the model's surface vertices
    (main component), with GM the Geman-McClure distance whose scale anneals from ``sigma[0]`` to ``sigma[1]``
    (metres), + w_prior * prior(body_pose) + w_betas * |betas|^2 + w_scale * log(scale)^2 (``CHAMFER_WEIGHTS``
    overridden by ``weights``); Adam, ``iters`` steps, cosine lr decay from ``lr``. "both" suits full scans, "scan_to_model" partial scans (hidden body parts are not pulled),
    "model_to_scan" scans with clutter (points far from the body are never matched). Nearest neighbours are
    recomputed every ``nn_every`` Adam steps on detached points; scans above ``max_scan_points`` are randomly
    subsampled (``seed``). Returns (params on the scan's device, info) with "s2m"/"m2s" (mean nearest
    distances, m, before and after), "seconds".

    With ``scan_labels`` (N,) (part of each scan point, -1 = unsure) and ``vertex_labels`` (V,) (part of each
    body-model vertex), nearest neighbours stay inside parts (``PartMatcher``), in both directions.
    ``vertex_stride`` > 1 uses every k-th surface vertex only (a coarse pass costs k times less).
    ``refine_chamfer_batch`` of one start.
    """
    [(out, info)] = refine_chamfer_batch(body_model, [params], scan_points, direction, prior, iters, lr, sigma,
                                         nn_every, weights, max_scan_points, seed, betas_lr_mult,
                                         [(scan_labels, vertex_labels)], vertex_stride)
    return out, info


def _stack_params(starts: list[BodyParams], device) -> BodyParams:
    """One BodyParams of batch B (each field (B, ...)) from B starts of batch 1, on ``device``."""
    return BodyParams(**{f.name: torch.cat([getattr(p, f.name).detach().to(device) for p in starts])
                         for f in fields(BodyParams)})


def _part_matchers(labels: list[tuple[np.ndarray | None, np.ndarray | None]], keep: torch.Tensor | None,
                   surface: np.ndarray, scan: torch.Tensor) -> list[PartMatcher | None]:
    """Per start, a ``PartMatcher`` for its (scan_labels (N,), vertex_labels (V,)) on the working scan (rows
    ``keep`` of the full scan, None: all) and the refined vertices ``surface``, or None (plain nearest
    neighbours) unless both labels are given."""
    pts = scan.cpu().numpy()
    out = []
    for scan_labels, vertex_labels in labels:
        if scan_labels is None or vertex_labels is None:
            out.append(None)
            continue
        rows = np.asarray(scan_labels) if keep is None else np.asarray(scan_labels)[keep.numpy()]
        out.append(PartMatcher(np.asarray(vertex_labels)[surface], rows, pts))
    return out


def _batch_matches(verts: torch.Tensor, scan: torch.Tensor, direction: str, scan_tree: PointTree | None,
                   parts: list[PartMatcher | None]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Nearest-neighbour indices of each body of verts (B, K, 3): (scan -> model (B, N), model -> scan (B, K))
    for the terms ``direction`` uses, else None; within parts for a start with a ``PartMatcher``."""
    per = [p.match(v) if p is not None else _matches(v, scan, direction, scan_tree) for p, v in zip(parts, verts)]
    # a PartMatcher answers both directions, _matches only those used: keep what the direction uses
    nn_s2m = torch.stack([m[0] for m in per]) if direction in ("both", "scan_to_model") else None
    nn_m2s = torch.stack([m[1] for m in per]) if direction in ("both", "model_to_scan") else None
    return nn_s2m, nn_m2s


def _regulariser(free: _Free, kw: dict[str, torch.Tensor], prior: PosePrior | None,
                 w: dict[str, float]) -> torch.Tensor:
    """(B,) per-start w_betas |betas|^2 + w_scale log(scale)^2 (+ w_prior prior(body_pose))."""
    reg = w["betas"] * (kw["betas"] ** 2).sum(-1) + w["scale"] * (free.log_scale ** 2).sum(-1)
    return reg if prior is None else reg + w["prior"] * prior(kw["body_pose"])


def refine_chamfer_batch(body_model: BodyModel, starts: list[BodyParams], scan_points: torch.Tensor,
                         direction: Direction = "both", prior: PosePrior | None = None, iters: int = 150,
                         lr: float = 0.01, sigma: tuple[float, float] = (0.05, 0.015), nn_every: int = 2,
                         weights: dict[str, float] | None = None, max_scan_points: int | None = 20000,
                         seed: int = 0, betas_lr_mult: float = 5.0,
                         labels: list[tuple[np.ndarray | None, np.ndarray | None]] | None = None,
                         vertex_stride: int = 1) -> list[tuple[BodyParams, dict]]:
    """``refine_chamfer`` of B starts (each BodyParams of batch 1) against the same scan (N, 3), all at once.

    One optimisation of batch B: the loss is the sum of the starts' own losses, so each start's gradient is
    exactly its own, and Adam is elementwise, so this is B independent refinements (up to float32 summation
    order) at about the per-step overhead (autograd, Adam, Python) of one. ``labels`` gives per start
    (scan_labels (N,), vertex_labels (V,)) for part-constrained nearest neighbours, or (None, None) for plain
    ones; None: all plain. The scan subsample (``seed``), the anneal and the lr schedule are shared. Returns per
    start (params on the scan's device, info) as ``refine_chamfer``; "loss" is the start's own, "seconds" its
    share (1/B) of the call's wall time, "batch_seconds" the whole call's and "batch_size" B.
    """
    if direction not in ("both", "scan_to_model", "model_to_scan"):
        raise ValueError(f"direction must be 'both', 'scan_to_model' or 'model_to_scan', got {direction!r}")
    labels = [(None, None)] * len(starts) if labels is None else list(labels)
    if not starts or len(labels) != len(starts):
        raise ValueError(f"need at least one start and one labels pair per start, got {len(starts)} starts "
                         f"and {len(labels)} labels")
    t0 = time.perf_counter()
    w = {**CHAMFER_WEIGHTS, **(weights or {})}
    device = scan_points.device
    keep = _subsample(len(scan_points), max_scan_points, seed)
    scan, _ = _working_scan(scan_points, max_scan_points, seed)
    surface = _surface_indices(body_model)[::max(1, int(vertex_stride))]
    skin = Skinner(body_model, surface, device=device)
    scan_tree = None if scan.is_cuda else PointTree(scan.cpu().numpy())
    parts = _part_matchers(labels, keep, surface, scan)
    prior = _on(prior, device) if prior is not None else None
    free = _Free(_stack_params(starts, device))
    opt = torch.optim.Adam(free.groups(betas_lr_mult), lr=lr)

    with torch.no_grad():
        verts0 = skin(**free.kwargs())[0]
        before = [_mean_distances(v, scan, scan_tree) for v in verts0]
    nn_s2m = nn_m2s = None
    losses = torch.zeros(len(starts))
    for step in range(iters):
        frac = step / max(iters - 1, 1)
        sig = sigma[0] * (sigma[1] / sigma[0]) ** min(1.0, 2 * frac)  # geometric anneal over the first half
        _set_lr(opt, _lr_at(step, iters, lr))
        kw = free.kwargs()
        verts = skin(**kw)[0]  # (B, K, 3)
        if step % nn_every == 0:
            nn_s2m, nn_m2s = _batch_matches(verts, scan, direction, scan_tree, parts)
        s2m, m2s = _chamfer_terms_batch(verts, scan, direction, nn_s2m, nn_m2s, sig)
        losses = s2m + m2s + _regulariser(free, kw, prior, w)  # (B,)
        opt.zero_grad(set_to_none=True)
        losses.sum().backward()  # no term couples two starts: each start's gradient is its own loss's
        opt.step()
    with torch.no_grad():
        verts1 = skin(**free.kwargs())[0]
        after = [_mean_distances(v, scan, scan_tree) for v in verts1]
    seconds = time.perf_counter() - t0
    return [(free.params(i), {"loss": float(losses[i].detach()), "before": before[i], "after": after[i],
                              "seconds": seconds / len(starts), "batch_seconds": seconds,
                              "batch_size": len(starts), "num_scan_points": int(len(scan)),
                              "num_model_vertices": skin.num_vertices})
            for i in range(len(starts))]


# --------------------------------------------------------------------------------------------------------------
# Stage 5c: SMPL+D


def mesh_laplacian(faces: np.ndarray, num_vertices: int, vertices: np.ndarray | None = None,
                   kind: Literal["uniform", "cotangent"] = "uniform") -> sp.csr_matrix:
    """(V, V) Laplacian L = I - W with rows of W summing to 1 (uniform: 1/degree; cotangent: normalised,
    clamped-positive cotangent weights on ``vertices`` (V, 3)). Isolated vertices get a zero row."""
    faces = np.asarray(faces, np.int64)
    if kind == "uniform":
        i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
        j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
        adj = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices,) * 2).tocsr()
        adj.data[:] = 1.0
    elif kind == "cotangent":
        if vertices is None:
            raise ValueError("the cotangent Laplacian needs vertices")
        v = np.asarray(vertices, np.float64)
        rows, cols, vals = [], [], []
        for k in range(3):
            a, b, c = faces[:, k], faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
            u, w = v[b] - v[a], v[c] - v[a]  # angle at a is opposite edge (b, c)
            cot = (u * w).sum(1) / np.maximum(np.linalg.norm(np.cross(u, w), axis=1), 1e-12)
            cot = np.clip(cot, 1e-3, 1e3) * 0.5
            rows += [b, c]
            cols += [c, b]
            vals += [cot, cot]
        adj = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(num_vertices,) * 2).tocsr()
    else:
        raise ValueError(f"unknown Laplacian kind {kind!r}")
    deg = np.asarray(adj.sum(1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1e-12), 0.0)
    lap = sp.diags((deg > 0).astype(np.float64)) - sp.diags(inv) @ adj
    return lap.tocsr()


def _torch_sparse(mat: sp.csr_matrix, device) -> torch.Tensor:
    coo = mat.tocoo()
    idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.long)
    return torch.sparse_coo_tensor(idx, torch.as_tensor(coo.data, dtype=torch.float32), coo.shape,
                                   device=device, check_invariants=True).coalesce()


def refine_detail(body_model: BodyModel, params: BodyParams, scan_points: torch.Tensor, iters: int = 150,
                  laplacian_weight: float = 10.0, lr: float = 2e-3, sigma: float = 0.03, nn_every: int = 2,
                  direction: Direction = "both", laplacian: Literal["uniform", "cotangent"] = "uniform",
                  max_scan_points: int | None = 20000, seed: int = 0,
                  return_info: bool = False):
    """SMPL+D: free displacements D (V, 3) added to the posed vertices so the surface follows the scan (N, 3).

    Energy: GM(scan -> posed + D) + GM(posed + D -> scan) (Geman-McClure, scale ``sigma`` metres; ``direction``
    as in ``refine_chamfer``) + laplacian_weight * mean_v |(L D)_v|^2 with L the uniform (or cotangent) mesh
    Laplacian, Adam for ``iters`` steps on D only. Returns D (V, 3) on the scan's device, detached; with
    ``return_info`` also a dict ("s2m"/"m2s" before/after, "seconds").
    """
    t0 = time.perf_counter()
    device = scan_points.device
    scan, _ = _working_scan(scan_points, max_scan_points, seed)
    base = posed_vertices(body_model, params.to(device))  # (V, 3)
    surface = torch.as_tensor(_surface_indices(body_model), dtype=torch.long, device=device)
    rest = body_model.v_template.detach().cpu().numpy()
    lap = _torch_sparse(mesh_laplacian(body_model.faces, body_model.num_vertices, rest, laplacian), device)
    scan_tree = None if scan.is_cuda else PointTree(scan.cpu().numpy())
    disp = torch.zeros_like(base, requires_grad=True)
    opt = torch.optim.Adam([disp], lr=lr)

    before = _mean_distances(base[surface], scan, scan_tree)
    nn_s2m = nn_m2s = None
    for step in range(iters):
        _set_lr(opt, _lr_at(step, iters, lr))
        verts = (base + disp)[surface]
        if step % nn_every == 0:
            nn_s2m, nn_m2s = _matches(verts, scan, direction, scan_tree)
        s2m, m2s = _chamfer_terms(verts, scan, direction, nn_s2m, nn_m2s, sigma)
        smooth = (torch.sparse.mm(lap, disp) ** 2).sum(-1).mean()
        loss = (s2m + m2s) / sigma ** 2 + laplacian_weight * smooth / sigma ** 2
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    out = disp.detach()
    if not return_info:
        return out
    after = _mean_distances((base + out)[surface], scan, scan_tree)
    return out, {"before": before, "after": after, "seconds": time.perf_counter() - t0}
