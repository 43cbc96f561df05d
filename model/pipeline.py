"""The registration pipeline: typed stages composed into ``register_file`` and ``correspond_files``.

Stages (each a function that can be run, timed and tested on its own):
load -> normalize -> nficp -> descent -> fit -> refine -> correspond; ``model.outputs`` writes the results.

Frames: the network works in the *normalised* frame (Y up, bounding box centred, largest side 1); the body
model is fitted in the *metric* frame (the scan rotated to Y up and converted to metres, not centred), so its
parameters are physical; outputs are written in the input's own frame and units.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Any, Callable, NamedTuple

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from model.body_model import BodyModel, body_model_path, load_body_model
from model.body_transfer import OutputModel, load_template_map
from model.checkpoint import Checkpoint, CheckpointMismatch, load_checkpoint
from model.clutter import find_clutter, solid_pieces
from model.correspond import Correspondences, registration_quality, scan_body_correspondences
from model.errors import ScanError
from model.fitting import BodyParams, fit_to_points_batch, refine_chamfer_batch, refine_detail
from model.nficp import (DescentResult, NFICPResult, encode_scan, nficp_refine, start_points, vertex_descent,
                         vote_template_points)
from model.options import DEFAULTS, ENGINE_OPTIONS, split_options
from model.pose_prior import PosePrior, load_pose_prior
from model.scan_io import Normalization, Scan, normalize, resolve_units
from model.limb_search import arms_exchanged, legs_exchanged, search_limbs
from model.nearest import PointTree
from model.orientation import TILTS, orientation_matrix, principal_tilts, scan_up, tilt_towards
from model.template import vertex_segments
from model.views import silhouette_overshoot, single_view
from model.runtime import apply_thread_cap, resolve_device

Progress = Callable[[str, float], None]
TEMPLATE_POINTS = ("vote", "descent")
HAND_JOINTS = (20, 21, 22, 23)  # SMPL wrists and hands
# The Chamfer direction of each scan kind. register_scan resolves "auto" first (stage_scan_kind); a stage
# run on its own with "auto" treats the scan as full.
KINDS = {"auto": "both", "full": "both", "partial": "scan_to_model", "cluttered": "model_to_scan"}
@dataclass
class Engine:
    """What a worker loads once: the body model, the checkpoint, the pose prior, on one device."""

    body_model: BodyModel
    checkpoint: Checkpoint
    prior: PosePrior
    device: torch.device
    output: OutputModel | None = None  # another SMPL-format model results are given in (model.body_transfer)

    @property
    def checkpoint_id(self) -> str:
        return self.checkpoint.id

    @cached_property
    def trusted_segments(self) -> np.ndarray:
        """Segments whose labels place limbs: all but those mostly skinned to the wrists and hands."""
        weights = self.body_model.smpl.lbs_weights.detach().cpu().numpy()  # (V, 24)
        hand = weights[:, list(HAND_JOINTS)].sum(1)
        segs = self.vertex_segments
        share = np.array([hand[segs == k].mean() for k in range(int(segs.max()) + 1)])
        return np.flatnonzero(share < 0.5)

    @cached_property
    def vertex_segments(self) -> np.ndarray:
        """(V,) the template segment (network head) each body-model vertex belongs to."""
        return vertex_segments(self.checkpoint.template, self.body_model.v_template.detach().cpu().numpy())


def load_engine(checkpoint: str | None = None, device: str = "auto", body_model: str | None = None) -> Engine:
    """Load everything a registration needs, on ``device``, with torch's threads capped (``apply_thread_cap``).

    ``body_model`` (default: ``NFICP_BODY_MODEL``, else the shipped model): an SMPL-format file. When the
    checkpoint was trained for another model (real SMPL files and the shipped checkpoint), the engine fits
    with the checkpoint's model and gives results in this one (``Engine.output``, ``model.body_transfer``)."""
    apply_thread_cap()
    dev = resolve_device(device)
    path = body_model_path(body_model)
    bm = load_body_model(path).to(dev)
    prior = load_pose_prior().to(dev)
    try:
        return Engine(bm, load_checkpoint(checkpoint, body_model=bm, device=dev), prior, dev)
    except CheckpointMismatch:
        if path is None:
            raise
    fit_model = load_body_model().to(dev)  # the shipped model, which the shipped checkpoint was trained for
    ckpt = load_checkpoint(checkpoint, body_model=fit_model, device=dev)
    return Engine(fit_model, ckpt, prior, dev, OutputModel(bm, load_template_map(fit_model, bm, prior)))


@dataclass
class RegistrationOptions:
    # the public options: their schema and defaults are model.options (shared with the API and the CLI)
    refinement: str = DEFAULTS["refinement"]  # none | chamfer | detail
    up: str = DEFAULTS["up"]
    units: str = DEFAULTS["units"]
    kind: str = DEFAULTS["kind"]  # auto | full | partial | cluttered: picks the Chamfer direction
    nficp_steps: int = DEFAULTS["nficp_steps"]
    nficp_lr: float = 1e-4
    template_points: str = "vote"  # vote | descent: how the 690 points come out of the field
    descent_steps: int = 30
    start_yaws: tuple[float, ...] = (0.0, np.pi / 2, np.pi, 3 * np.pi / 2)
    screen_yaws: int = 8  # yaws the scan is turned to before the network; the most consistent one is kept
    fit_hypotheses: int = 2  # the best-screened yaws estimated, fitted and given the coarse passes; the estimate
    # whose coarse pass lies best on the scan is refined (stage_fit_and_refine)
    hypothesis_margin: float = 0.01  # ... best by more than this share of the surface distance, else the better-screened
    screen_tie: float | None = 0.03  # a later yaw is a hypothesis only if screened within this share of the best
    # (None: always, up to fit_hypotheses): where the screening cannot tell them apart (screened_hypotheses)
    max_refine_points: int = 10000  # = stage_working_points' cap: every working point (6000 before session 28:
    # realval clean 3.91 / 3.03 -> 3.76 / 2.92 cm alone, ~0.3 s a scan)
    chamfer_sigma: tuple[float, float] = (0.05, 0.015)  # robust kernel scale (m), annealed from first to second
    chamfer_iters: int = 150
    refine_vertex_stride: int = 2  # every n-th body surface vertex in the full refinements' Chamfer terms, but for
    # the polish's last round (every vertex): 2 halves their time (6,700 of the 13,350 still outnumber the 6,000
    # scan points they fit)
    part_refine_iters: int = 100  # part-constrained Chamfer steps before the plain one (0: off)
    part_sigma: tuple[float, float] = (0.1, 0.03)
    label_max_offset: float = 0.03  # normalised units (~5 cm on an adult): surer labels than this are used
    arm_restarts: bool = True  # also refine from the fit with its arms at rest; the scan picks
    free_restarts: bool = True  # each arm restart also gets the coarse pass without part labels
    limb_search: bool = True  # also start from the fit with each limb turned to where the scan has it
    limb_search_from: tuple[str, ...] = ("fit", "coarse")  # the fit; the coarse pass lying best on the scan
    retry_coverage: float = 0.8  # below this share of the scan within 2 cm, try another orientation too
    retry_reach: float = 0.96  # and the tilted retry only below this share within REACH_M (``misses_scan``)
    max_retries: int = 1  # orientations tried that way at most
    retry_yaws: int = 3  # yaws one such retry may estimate: where the first gives up after its coarse passes
    # (``retry_coarse_margin``), the others a quarter turn from every yaw tried (up to this many in all) are
    # estimated, fitted and coarse-passed together, and the one lying best goes on (``retry_yaws``)
    retry_coarse_margin: float | None = 0.1  # an other-yaw retry whose best coarse pass lies worse on the scan than
    # the kept registration's best coarse pass by more than this share is not refined (``gives_up_above``; None: off)
    retry_separation: float = np.pi / 2  # a retried yaw is at least this far from every yaw tried (radians)
    tilt_retry: bool = True  # still missing the scan after that (``misses_scan``): try it laid on its side (TILTS);
    # not with refinement "none", whose unrefined fit covers little of any scan and which asks for speed
    tilt_candidates: int = 4  # the best-screened tilted orientations estimated and fitted; the best-lying are refined
    tilt_margin: float = 0.2  # a tilted orientation replaces an upright one only where its body lies better on the
    # scan by more than this share (``replaces``): the scan's stated up is the prior
    tilt_tie: float = 0.1  # tilted candidates whose fitted bodies lie within this share of the best one's score
    # are each refined in turn, the better kept (``tied_with_best``, ``replaces``)
    principal_tilts: bool = True  # the tilted retry also stands the scan's principal axis up (``principal_tilts``;
    # for a single view only the way nearer the user's up)
    righting_angle: float = 0.26  # after the tilted retry: where the body's spine lies more than this (radians) from
    # the scan direction its estimate stood up, also try the scan stood up along the spine (``righted_tilt``; pi: never)
    polish_rounds: int = 3  # more refinement rounds for the body chosen, and for it with its legs or arms exchanged
    # (``stage_polish``; 0: none); not with refinement "none". With every working point refined, realval clean:
    # 2 rounds 3.76 / 2.92 cm, 3 3.65 / 2.86, 4 3.65 / 2.82 (~1.3 s a round)
    polish_limb_search: bool = True  # the polish's first round also refines the settled body with its limbs searched
    polish_limb_twists: int = 16  # ... that search also swinging each forearm (shin) round its upper arm (thigh)
    object_pass: bool = True  # in a scene (clutter found before the fit; not a single view): remove solid objects
    # the registered body leaves unexplained (``model.clutter.solid_pieces``) and register again

    @classmethod
    def from_dict(cls, d: dict | None) -> "RegistrationOptions":
        # the job options by the one schema (model.options), then the internal tuning fields
        public, d = split_options(d)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ScanError("bad_option", f"unknown option(s): {', '.join(sorted(unknown))}", 422)
        opts = cls(**public, **d)
        if opts.template_points not in TEMPLATE_POINTS:
            raise ScanError("bad_option", f"template_points must be one of {TEMPLATE_POINTS}")
        if not (isinstance(opts.screen_yaws, int) and 1 <= opts.screen_yaws <= 16):
            raise ScanError("bad_option", "screen_yaws must be an integer in [1, 16]")
        if not (isinstance(opts.retry_yaws, int) and 1 <= opts.retry_yaws <= 16):
            raise ScanError("bad_option", "retry_yaws must be an integer in [1, 16]")
        return opts

    def ran(self, engine: "Engine") -> dict:
        """The job options this run used, defaults filled in, and the device it ran on (for result.json)."""
        return {**{k: getattr(self, k) for k in ENGINE_OPTIONS}, "device": engine.device.type}


@dataclass
class Registration:
    params: BodyParams  # metric frame
    vertices: np.ndarray  # (V, 3) registered mesh, input frame and units
    template_points: np.ndarray  # (690, 3) from the field (vote or descent), input frame and units
    fitted_vertices: np.ndarray  # (V, 3) the body fitted to the 690 points, before refinement, input frame
    correspondences: Correspondences
    normalization: Normalization
    metrics: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)


def _metric_to_input(norm: Normalization, pts: np.ndarray) -> np.ndarray:
    return norm.invert((np.asarray(pts, np.float64) - norm.center) * norm.scale)


def stage_working_points(points: np.ndarray, faces: np.ndarray | None = None, max_points: int = 10000,
                         voxel: float = 0.005, seed: int = 0) -> np.ndarray:
    """(M, 3) normalised points of even density that the network and the refinement work on, from a scan's
    (N, 3) normalised points and, for a mesh, its (F, 3) faces.

    Scans come with any density: a mesh's vertices can crowd its detailed parts, a capture rig's cloud its
    front. Meshes are resampled uniformly by area; then a voxel filter (0.5% of the largest side, ~0.9 cm on
    an adult) keeps one point per cell, and at most ``max_points`` remain. Correspondences still use every
    input vertex.
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(points, dtype=np.float64)
    if faces is not None and len(faces) > 0:
        mesh = trimesh.Trimesh(pts, faces, process=False)
        if mesh.area > 0:
            pts = np.concatenate([trimesh.sample.sample_surface(mesh, 3 * max_points, seed=seed)[0], pts])
    from model.grid import first_in_cell  # = np.unique(cells, axis=0): 5-7 s on 3M points, this 0.1 s

    pts = pts[first_in_cell(np.floor(pts / voxel).astype(np.int64))]
    if len(pts) > max_points:
        pts = pts[np.sort(rng.choice(len(pts), max_points, replace=False))]
    return pts


def stage_isolate_body(scan: Scan, opts: RegistrationOptions) -> tuple[np.ndarray, np.ndarray, Normalization]:
    """(N,) mask of the scan points that are the person (not floor or detached clutter, ``find_clutter``),
    (N,) mask of the detached pieces that are thin surface patches (outside the first: in a single view,
    the person's own; ``person_apart``) and the normalisation of the person's points alone: a floor must not
    set the person's size for the network."""
    _, norm = normalize(scan.points, opts.up, opts.units)
    scene = find_clutter(norm.to_metres_frame(scan.points))
    body = ~scene.clutter
    return body, scene.thin, (norm if body.all() else person_normalization(scan, body, opts))


def person_apart(thin: np.ndarray, kind: str) -> np.ndarray:
    """(N,) the scan points outside the network's input that are still the person's: in a single view
    (``kind`` "partial") the thin detached pieces (a hand raised beside the head, its arm hidden behind it),
    which take their nearest body vertex instead of -1 (realval partial: 11.55 -> 10.96 cm, shapes 10 and 39
    20.3 -> 12.3 and 22.0 -> 14.1) and join the points fitted after the network (with the upward principal
    tilt: 10.29 -> 9.67, 39 14.1 -> 8.1); elsewhere none (a thin piece apart from a whole person is not
    theirs). The network never sees them: let in there too, its votes put the wrong arm on them (partial 39
    22.0 -> 32.7)."""
    return thin if kind == "partial" else np.zeros_like(thin)


def person_normalization(scan: Scan, body_mask: np.ndarray, opts: RegistrationOptions) -> Normalization:
    """The normalisation of the scan's person points (``body_mask`` (N,)) alone."""
    return normalize(scan.points[body_mask], opts.up, opts.units)[1]


def stage_scan_kind(work_metric: np.ndarray, opts: RegistrationOptions,
                    metrics: dict | None = None) -> tuple[str, np.ndarray | None]:
    """The kind of scan the fit treats the working points (M, 3), metres, as, and for a partial scan the
    axis (3,) it was seen along (``model.views``; None for other kinds). The kind is ``opts.kind`` when the
    caller set one, else (``"auto"``) ``"partial"`` for a scan seen from one side and ``"full"`` otherwise.
    ``metrics`` (when given) gets the kind and the share of points one view sees."""
    kind, view = opts.kind, None
    if kind in ("auto", "partial"):
        view = single_view(work_metric)
        if kind == "auto":
            kind = "partial" if view.single else "full"
        if metrics is not None:
            metrics["single_view_share"] = round(view.share, 4)
    if metrics is not None:
        metrics["scan_kind"] = kind
    return kind, (view.direction if kind == "partial" else None)


def body_faces(scan: Scan, body_mask: np.ndarray) -> np.ndarray | None:
    """The scan's faces between body points only, renumbered for ``scan.points[body_mask]``; None for a
    point cloud."""
    if not scan.is_mesh:
        return None
    if body_mask.all():
        return scan.faces
    new_index = np.cumsum(body_mask) - 1
    faces = scan.faces[body_mask[scan.faces].all(axis=1)]
    return new_index[faces] if len(faces) else None


def stage_nficp(engine: Engine, points: np.ndarray, opts: RegistrationOptions) -> NFICPResult:
    return nficp_refine(engine.checkpoint.network, points, steps=opts.nficp_steps, lr=opts.nficp_lr)


def stage_descent(engine: Engine, refined: NFICPResult, points: np.ndarray,
                  opts: RegistrationOptions) -> list[tuple[float, DescentResult, float]]:
    """Vertex descent from the rest template turned to each of ``opts.start_yaws``; returns
    ``(score, result, yaw)`` for each start, best first. The score is the symmetric Chamfer distance between
    the 690 points and the scan (normalised frame): how well the result lies on the scan.

    A field trained for a few thousand steps does not pull every start to the same place; trying a few
    starting yaws and checking them against the scan costs about a second each."""
    tree = cKDTree(points)
    sub = points[:: max(1, len(points) // 4000)]
    hypotheses = []
    for yaw in opts.start_yaws:
        result = vertex_descent(refined.network, refined.feats,
                                start_points(engine.checkpoint.template, yaw), steps=opts.descent_steps)
        to_scan, _ = tree.query(result.points)
        from_scan, _ = cKDTree(result.points).query(sub)
        hypotheses.append((float(to_scan.mean() + from_scan.mean()), result, float(yaw)))
    return sorted(hypotheses, key=lambda h: h[0])


@dataclass
class TemplateEstimate:
    """The 690 template points one orientation hypothesis gives, in the normalised frame of the scan."""

    points: np.ndarray  # (690, 3)
    weights: np.ndarray | None  # (690,) confidence of each point (None: all equal)
    yaw: float  # the turn about +Y the scan was given before the network saw it
    losses: list[float] = field(default_factory=list)  # NF-ICP's eq. 6 before each step and after the last
    point_labels: np.ndarray | None = None  # (M,) template point nearest to each working point (eq. 5)
    point_offsets: np.ndarray | None = None  # (M,) that point's predicted offset norm (normalised units)
    tilt: str = "upright"  # the TILTS entry applied before the yaw
    fit: tuple[BodyParams, dict] | None = None  # the body fitted to ``points``, where a ranking already did it


def stage_orient(engine: Engine, points: np.ndarray, norm: Normalization,
                 opts: RegistrationOptions, max_points: int = 2000, tilt: str = "upright",
                 yaws: int | None = None) -> list[tuple[float, float]]:
    """Which way to turn the scan before the network: ``(residual, yaw)`` for ``yaws`` (default
    ``opts.screen_yaws``) turns about +Y after the ``tilt`` (``TILTS``), best first.

    The field was trained on every yaw, but it is not equally good at all of them: on real people it can
    mistake the arms' axis for the front-back one (realval shape 20). For each turn the pristine field votes
    the 690 points from a subsample of the scan and a short body fit measures how well one plausible body
    explains them (mean distance, metres): a confused field votes points no body fits."""
    net = engine.checkpoint.network
    sub = points[:: max(1, len(points) // max_points)]
    yaws = yaws or opts.screen_yaws
    turns = np.arange(yaws) * (2 * np.pi / yaws)
    targets = []  # (690, 3) metric points voted at each turn
    for yaw in turns:
        rot = orientation_matrix(yaw, tilt)
        vote = vote_template_points(net, encode_scan(net, points @ rot.T), sub @ rot.T)
        targets.append(norm.normalized_to_metres(vote.points @ rot))
    # one fit of batch `yaws`: the same fits as one by one, at about the per-step overhead of one
    fits = fit_to_points_batch(engine.body_model, engine.checkpoint.template.indices,
                               torch.as_tensor(np.stack(targets), dtype=torch.float32, device=engine.device),
                               engine.prior, iters=60, lbfgs_iters=0, global_iters=20, shape_solves=(0.5,))
    return sorted((float(info["data"]), float(yaw)) for (_, info), yaw in zip(fits, turns))


def screened_hypotheses(orients: list[tuple[float, float]], count: int, tie: float | None) -> list[float]:
    """The yaws (radians) to estimate, fit and coarse-pass, from the screening's ``(residual, yaw)`` best first: the
    best one, and up to ``count - 1`` more whose residual lies within ``tie`` (a share) of the best's (every
    one, up to ``count``, when ``tie`` is None).

    Where the screening cannot tell two yaws apart, which of them comes first is chance (realval clutter 34: a
    few foot points taken with the floor swapped two yaws 2% apart), and only their fitted bodies can decide;
    where it can, the second costs a scan's fit and refinement again for nothing."""
    head = orients[:max(1, count)]
    return [yaw for _, yaw in head] if tie is None else tied_with_best(head, tie)


def tied_with_best(ranked: list[tuple[float, Any]], tie: float) -> list[Any]:
    """The items of ``ranked`` [(score, item)], lowest score first, whose score lies within ``tie`` (a share)
    of the best's: the best one and those its score cannot tell from it.

    The tilted candidates are ranked by a body fitted to the field's 690 points alone, before any pass over
    the scan: a rough score (~0.1 m on real people against ~0.03 once refined), which put a wrong yaw of the
    right tilt 1.3% ahead of the right one (realval clutter 32: 28 -> 5.1 cm with both coarse-passed), as
    the screening's residuals tie within ``screen_tie``; a refined score varies by ~1% (``hypothesis_margin``)."""
    best = ranked[0][0]
    return [ranked[0][1]] + [item for score, item in ranked[1:] if score <= best * (1.0 + tie)]


def next_distinct_yaw(ranked: list[float], tried: list[float], separation: float = np.pi / 2) -> float | None:
    """The first of the ``ranked`` yaws (radians, best first) at least ``separation`` from every ``tried``
    one (on the circle), or None."""
    for yaw in ranked:
        gaps = [abs((yaw - t + np.pi) % (2 * np.pi) - np.pi) for t in tried]
        if min(gaps, default=np.inf) >= separation - 1e-6:
            return yaw
    return None


def retry_yaws(ranked: list[float], tried: list[float], count: int, separation: float = np.pi / 2) -> list[float]:
    """Up to ``count`` of the ``ranked`` yaws (radians, best first) for one other-yaw retry, each at least
    ``separation`` from every ``tried`` yaw and from each other (``next_distinct_yaw`` in turn)."""
    picked: list[float] = []
    while len(picked) < count:
        yaw = next_distinct_yaw(ranked, tried + picked, separation)
        if yaw is None:
            break
        picked.append(yaw)
    return picked


def stage_estimate(engine: Engine, points: np.ndarray, yaw: float, opts: RegistrationOptions,
                   tilt: str = "upright") -> TemplateEstimate:
    """NF-ICP on the scan turned by ``tilt`` then ``yaw`` (``orientation_matrix``), then the 690 points by
    voting (default) or vertex descent, turned back to the scan's frame."""
    rot = orientation_matrix(yaw, tilt)
    turned = points @ rot.T
    refined = stage_nficp(engine, turned, opts)
    if opts.template_points == "vote":
        vote = vote_template_points(refined.network, refined.feats, turned,
                                    segments=engine.checkpoint.template.segments)
        return TemplateEstimate(vote.points @ rot, vote.confidence, yaw, refined.losses, vote.labels,
                                vote.min_offset, tilt)
    best = stage_descent(engine, refined, turned, opts)[0][1]
    return TemplateEstimate(best.points @ rot, None, yaw, refined.losses, tilt=tilt)


def stage_fit_batch(engine: Engine, points_metric: list[np.ndarray],
                    weights: list[np.ndarray | None]) -> list[tuple[BodyParams, dict]]:
    """The body fitted to each of several (690, 3) metric template-point targets, each point weighted by its
    ``weights`` (690,), at once (``fit_to_points_batch``: the same fits as one by one up to float summation
    order, at about one fit's per-step overhead); a target without weights weighs its points alike."""
    pts = torch.as_tensor(np.stack(points_metric), dtype=torch.float32, device=engine.device)
    w = None
    if any(x is not None for x in weights):
        w = torch.as_tensor(np.stack([np.ones(len(p)) if x is None else x for p, x in zip(points_metric, weights)]),
                            dtype=torch.float32, device=engine.device)
    return fit_to_points_batch(engine.body_model, engine.checkpoint.template.indices, pts, engine.prior,
                               point_weights=w)


def stage_rank_by_fit(engine: Engine, estimates: list[TemplateEstimate], norm: Normalization,
                      work_metric: np.ndarray, kind: str,
                      view_axis: np.ndarray | None = None) -> list[tuple[float, TemplateEstimate]]:
    """``(score, estimate)`` best first, each estimate with its ``fit`` filled in: the body fitted to its 690
    points, scored by how it lies on the scan (``body_score``: for a single view seen along ``view_axis``,
    the silhouette overshoot counts too).

    The screening (``stage_orient``) ranks orientations by the pristine field's votes; for a person neither
    upright nor lying flat it can rank a wrong tilt first (realval shape 10, a kick, as points or with 5 mm of
    noise: ``z_up`` or ``x_up`` first, the tilt that fits second or third). After NF-ICP and the fit, the
    body that lies on the scan tells them apart."""
    fits = stage_fit_batch(engine, [norm.normalized_to_metres(est.points) for est in estimates],
                           [est.weights for est in estimates])
    ranked = []
    for est, fit in zip(estimates, fits):
        est.fit = fit
        ranked.append((body_score(body_vertices(engine, fit[0]), work_metric, kind, view_axis).score, est))
    return sorted(ranked, key=lambda r: r[0])


def scan_part_labels(engine: Engine, est: TemplateEstimate, max_offset: float, num_points: int | None = None
                     ) -> np.ndarray | None:
    """(M,) the body part (template segment) of each working point, -1 where the field is unsure (its smallest
    predicted offset exceeds ``max_offset``, normalised units); None without per-point labels. With
    ``num_points`` > M, -1 for the points fitted after the working points (pieces the network never saw)."""
    if est.point_labels is None:
        return None
    parts = engine.checkpoint.template.segments[est.point_labels]
    labels = np.where(est.point_offsets <= max_offset, parts, -1)
    if num_points is not None and num_points > len(labels):
        labels = np.concatenate([labels, np.full(num_points - len(labels), -1, labels.dtype)])
    return labels


def refinement_points(work_metric: np.ndarray, labels: np.ndarray | None, opts: RegistrationOptions
                      ) -> tuple[torch.Tensor, np.ndarray | None]:
    """The (M, 3) metric points the refinement fits (a fixed random subset of at most
    ``opts.max_refine_points``) and their part labels."""
    pts = work_metric
    if len(pts) > opts.max_refine_points:
        keep = np.random.default_rng(0).choice(len(pts), opts.max_refine_points, replace=False)
        pts = pts[keep]
        labels = None if labels is None else labels[keep]
    return torch.as_tensor(pts, dtype=torch.float32), labels


def stage_part_refine(engine: Engine, starts: list[tuple[BodyParams, np.ndarray | None, bool]],
                      target: torch.Tensor, opts: RegistrationOptions) -> list[tuple[BodyParams, dict]]:
    """Part-constrained Chamfer (``opts.part_refine_iters`` steps, kernel annealed over ``opts.part_sigma``)
    from each of ``starts`` ``(params, labels, use_labels)``, all in one batch (``refine_chamfer_batch``): it
    moves limbs the fit left in the wrong place onto the scan's own limbs, which plain Chamfer cannot
    (``PartMatcher``). ``labels`` (M,) are the part labels of the ``target`` points by the start's own
    estimate; ``use_labels=False`` runs the same coarse pass with nearest neighbours anywhere (the label-free
    restarts of ``stage_fit_and_refine``; ``labels`` may then be None). A start that would use labels its
    estimate did not give, and every start with refinement ``none``, is returned as it is (info ``{}``).

    The hands' labels are not used here (``engine.trusted_segments``): a hand is smaller than two voxels of
    the network's grid, and on real people the field confidently labels chest points as hands (realval); the
    forearms place the arm and the hands follow it, then the plain Chamfer settles them."""
    out = [(params, {}) for params, _, _ in starts]
    run = [i for i, (_, labels, use_labels) in enumerate(starts) if labels is not None or not use_labels]
    if opts.part_refine_iters <= 0 or opts.refinement == "none" or not run:
        return out
    trusted = engine.trusted_segments
    vertex_parts = np.where(np.isin(engine.vertex_segments, trusted), engine.vertex_segments, -1)
    done = refine_chamfer_batch(
        engine.body_model, [starts[i][0] for i in run], target.to(engine.device), KINDS[opts.kind], engine.prior,
        iters=opts.part_refine_iters, sigma=tuple(opts.part_sigma), vertex_stride=3, max_scan_points=3000,
        labels=[(np.where(np.isin(starts[i][1], trusted), starts[i][1], -1), vertex_parts) if starts[i][2]
                else (None, None) for i in run])
    for i, result in zip(run, done):
        out[i] = result
    return out


def stage_refine(engine: Engine, starts: list[BodyParams], target: torch.Tensor,
                 opts: RegistrationOptions) -> list[tuple[BodyParams, np.ndarray | None, dict]]:
    """Chamfer refinement of each of ``starts`` against the (M, 3) metric ``target`` points (direction by scan
    kind), all in one batch, and, for ``detail``, per-vertex displacements of each."""
    if opts.refinement == "none":
        return [(params, None, {}) for params in starts]
    target = target.to(engine.device)
    out = []
    for params, info in refine_chamfer_batch(engine.body_model, starts, target, KINDS[opts.kind], engine.prior,
                                             iters=opts.chamfer_iters, sigma=tuple(opts.chamfer_sigma),
                                             vertex_stride=opts.refine_vertex_stride):
        displacements = None
        if opts.refinement == "detail":
            displacements = refine_detail(engine.body_model, params, target).detach().cpu().numpy()
        out.append((params, displacements, info))
    return out


# A scan point farther than this (m) from the body is one the body misses (a limb elsewhere, a wrong
# orientation), not one it sits a little off (a garment's thickness, sensor noise).
REACH_M = 0.05


class SurfaceFit(NamedTuple):
    score: float  # mean distance (m) in the direction the scan kind trusts
    coverage: float  # share of the scan points within ``within`` (2 cm) of a body vertex
    reach: float  # share of the scan points within REACH_M of a body vertex


def surface_fit(verts: np.ndarray, points: np.ndarray, kind: str, within: float = 0.02) -> SurfaceFit:
    """How a body (V, 3) lies on scan points (N, 3), metres."""
    to_body = PointTree(verts).query(points)[0]
    s2m = float(to_body.mean())
    m2s = float(PointTree(points).query(verts[::4])[0].mean())
    score = {"both": s2m + m2s, "scan_to_model": s2m, "model_to_scan": m2s}[KINDS[kind]]
    return SurfaceFit(score, float((to_body <= within).mean()), float((to_body <= REACH_M).mean()))


@dataclass(frozen=True)
class BodyScore:
    score: float  # lower is better: the surface distance, plus the silhouette overshoot for a single view
    coverage: float  # share of the scan points within 2 cm of the body
    overshoot: float | None  # the silhouette overshoot (m) for a single view, else None
    reach: float  # share of the scan points within REACH_M of the body


def body_score(verts: np.ndarray, points: np.ndarray, kind: str, view_axis: np.ndarray | None = None) -> BodyScore:
    """How a body (V, 3) lies on scan points (N, 3), metres, as one orientation is compared with another:
    ``surface_fit`` in the direction the scan ``kind`` trusts, plus, for a single view seen along
    ``view_axis`` (3,), how far the body reaches out of the view's silhouette (``silhouette_overshoot``).

    Scan-to-model distance lets a body turned the wrong way cover the side the camera saw as well as the
    right one, but not stay inside its silhouette. Only between orientations: among one orientation's
    refinement starts the overshoot chose worse on synthetic views (2 of 6, by ~1 cm)."""
    fit = surface_fit(verts, points, kind)
    overshoot = None if view_axis is None else silhouette_overshoot(verts[::4], points, view_axis)
    return BodyScore(fit.score + (overshoot or 0.0), fit.coverage, overshoot, fit.reach)


@dataclass
class FitOutcome:
    fitted: BodyParams  # after the fit to the 690 points
    params: BodyParams  # after refinement
    displacements: np.ndarray | None  # (V, 3) for refinement "detail"
    template_metric: np.ndarray  # (690, 3) the field's template points it started from
    info: dict
    surface_distance: float = float("inf")  # how well the final body lies on the scan (``surface_fit``)
    coverage: float = 0.0  # share of the working points within 2 cm of the final body
    reach: float = 0.0  # share of the working points within REACH_M of the final body
    others: list[tuple[float, str]] = field(default_factory=list)  # (yaw, tilt) of the estimates it won against
    coarse_score: float = float("inf")  # its best coarse pass's ``body_score``, before limb search and refinement


# SMPL joints of the arms (collars to hands), 1-based: their rows in body_pose are (j - 1) * 3 ... + 3.
ARM_JOINTS = (13, 14, 16, 17, 18, 19, 20, 21, 22, 23)


# A limb-search start whose coarse pass lies this much (m) worse on the scan than the best other start is not
# refined (``stage_fit_and_refine``).
LIMB_MARGIN = 0.002


# Shoulder abduction (rotation about the body's z axis, radians) of each arm restart, from the rest A pose:
# the rest pose itself, arms along the body, arms horizontal (T pose). Left shoulder is joint 16, right 17.
ARM_STARTS = {"arms_at_rest": 0.0, "arms_down": -0.7, "arms_out": 0.8}


def arms_restarted(params: BodyParams, abduction: float) -> BodyParams:
    """The same body with both arms back in the rest pose, then raised (+) or lowered (-) by ``abduction``."""
    out = params.detach()
    for j in ARM_JOINTS:
        out.body_pose[:, (j - 1) * 3:j * 3] = 0.0
    out.body_pose[:, 15 * 3 + 2] = abduction  # joint 16, z
    out.body_pose[:, 16 * 3 + 2] = -abduction  # joint 17, z (mirrored)
    return out


def starts_to_refine(tried: list[tuple], limb_margin: float = LIMB_MARGIN) -> list[tuple]:
    """Which coarse passes get the full refinement: ``tried`` holds ``(surface distance, start name, ...)``
    per coarse pass; returns the best of each family, part-constrained, label-free (``*_free``) and limb search
    (``limb_search*``), in that order.

    The label-free passes minimise the very distance that ranks them, so they would always outrank the
    part-constrained ones: the best of each family gets the full refinement and the final body decides. The
    limb search's starts are a family of their own: a coarse pass from a searched limb can look better than it
    refines (realval), so they never displace the other families' best; and one that lies more than
    ``limb_margin`` (m) worse than the best other start never refined best on the realval clean scans (5 of
    22, session 15), so it is not refined at all."""
    limb = [t for t in tried if t[1].startswith("limb_search")]
    others = [t for t in tried if not t[1].startswith("limb_search")]
    families = [[t for t in others if t[1].endswith("_free") == free] for free in (False, True)]
    if limb and (not others or min(t[0] for t in limb) <= min(t[0] for t in others) + limb_margin):
        families.append(limb)
    return [min(f, key=lambda t: t[0]) for f in families if f]


def stage_fit_and_refine(engine: Engine, estimates: list[TemplateEstimate], norm: Normalization,
                         work_metric: np.ndarray, opts: RegistrationOptions,
                         timings: dict[str, float], view_axis: np.ndarray | None = None,
                         give_up_above: float | None = None) -> FitOutcome:
    """Fit each template estimate (one batch); from each fit, and (``opts.arm_restarts``) from it with its arms
    at rest, run the coarse Chamfer passes (part-constrained, and label-free with ``opts.free_restarts``; the
    starts of every estimate in one batch). The estimate whose best coarse pass lies best on the scan goes on,
    by a margin over the better-screened one (``preferred_hypothesis``); only it gets the rest:
    (``opts.limb_search``) starts with its limbs turned by ``search_limbs``, then in each family of starts the
    one whose body lies best on the scan (label-free surface distance) gets the full refinement, and the final
    surface distance picks among them. For a single view seen along ``view_axis`` (3,), the final score also
    counts the body's overshoot of the view's silhouette. Where that best coarse pass scores above
    ``give_up_above`` (a retry against a kept registration, ``gives_up_above``), it stops before the limb
    search: the outcome is that coarse pass, with an infinite surface distance, so it replaces no registration.

    On real people the field can put the hands on the chest (realval): a fit that follows it bends the
    elbows, and no refinement straightens them. Restarting the arms and letting the scan choose costs one
    coarse part-constrained pass per start. Between orientations the coarse passes already tell (realval
    clean, 8 scans with two: the better coarse pass was the better final body on all but near ties), so a
    second orientation costs its NF-ICP, a place in the fit's batch and in the coarse pass's, not a refinement."""
    t0 = time.perf_counter()
    todo = [i for i, est in enumerate(estimates) if est.fit is None]
    fits = dict(zip(todo, stage_fit_batch(engine, [norm.normalized_to_metres(estimates[i].points) for i in todo],
                                          [estimates[i].weights for i in todo]) if todo else []))
    fitted_all = [est.fit or fits[i] for i, est in enumerate(estimates)]
    t1 = time.perf_counter()
    timings["fit"] = round(timings.get("fit", 0.0) + t1 - t0, 3)
    target, _ = refinement_points(work_metric, None, opts)
    labels_all = [refinement_points(work_metric, scan_part_labels(engine, est, opts.label_max_offset,
                                                                  len(work_metric)), opts)[1]
                  for est in estimates]
    tried_all: list[list[tuple]] = [[] for _ in estimates]

    def coarse(named: list[tuple[int, str, BodyParams, bool]]) -> None:
        """The coarse pass from each (estimate, name, start, label-free) at once; each scored on the scan."""
        done = stage_part_refine(engine, [(start, labels_all[e], not free) for e, _, start, free in named],
                                 target, opts)
        for (e, start_name, _, free), (params, info) in zip(named, done):
            score = surface_fit(body_vertices(engine, params), work_metric, opts.kind).score
            tried_all[e].append((score, start_name + ("_free" if free else ""), params, info))

    named = []
    for e, (fitted, _) in enumerate(fitted_all):
        starts = [("fit", fitted)] + ([(name, arms_restarted(fitted, a)) for name, a in ARM_STARTS.items()]
                                      if opts.arm_restarts else [])
        named += [(e, start_name, start, free) for start_name, start in starts
                  for free in ((False, True) if opts.free_restarts and start_name != "fit" else (False,))]
    coarse(named)
    # each estimate's best coarse pass, judged as orientations are (the silhouette overshoot for a single view)
    coarse_best = [body_score(body_vertices(engine, min(tried, key=lambda t: t[0])[2]), work_metric, opts.kind,
                              view_axis).score if len(estimates) > 1 or view_axis is not None
                   else min(t[0] for t in tried) for tried in tried_all]
    e = preferred_hypothesis(coarse_best, opts.hypothesis_margin)
    by_yaw = {"coarse_m_by_yaw": {round(x.yaw, 3): round(c, 5) for x, c in zip(estimates, coarse_best)}
              } if len(estimates) > 1 else {}
    est, (fitted, fit_info), tried = estimates[e], fitted_all[e], tried_all[e]
    if give_up_above is not None and coarse_best[e] > give_up_above:
        timings["refine"] = round(timings.get("refine", 0.0) + time.perf_counter() - t1, 3)
        return FitOutcome(fitted, min(tried, key=lambda t: t[0])[2], None, norm.normalized_to_metres(est.points),
                          {"yaw": est.yaw, "tilt": est.tilt, "gave_up_after_coarse": True, **by_yaw},
                          others=[(x.yaw, x.tilt) for x in estimates if x is not est], coarse_score=coarse_best[e])
    search_record = {}
    if opts.limb_search:
        # from the fit and from the coarse pass that lies best on the scan: a limb is placed from its root
        # joint, so the torso under it must be where the scan's is, and the coarse passes place the torso
        # better (an arm raised straight up) but can also cover a limb's scan with the torso (realval
        # shape 10's kicked leg, found from the fit only). With the polish after it, the fit's search changed
        # no realval clean registration (session 25, 3.89 / 2.98 cm without it, ~3 s a scan less), but
        # without it the leap among clutter (32) lost its tilted registration (29.3 -> 63.7 cm): kept
        bases = {"fit": fitted, "coarse": min(tried, key=lambda t: t[0])[2]}
        names = [b for b in dict.fromkeys(opts.limb_search_from) if b in bases]
        if bases["coarse"] is fitted:  # no coarse pass moved it (refinement "none"): one search is enough
            names = names[:1]
        limb_starts = []
        for base_name in names:
            searched, search_info = search_limbs(engine.body_model, bases[base_name],
                                                 target.to(engine.device), KINDS[opts.kind])
            if search_info["moved"]:
                # placed by distances alone, so only the label-free pass (its part-constrained pass won that
                # family on 1 realval shape of 22)
                limb_starts.append((e, f"limb_search_{base_name}", searched, True))
            search_record[base_name] = {"moved": search_info["moved"], "searched": search_info["searched"],
                                        "before_m": round(search_info["before"], 5),
                                        "after_m": round(search_info["after"], 5)}
        coarse(limb_starts)
    by_start = {t[1]: round(t[0], 5) for t in tried}
    chosen = starts_to_refine(tried)
    refined = stage_refine(engine, [t[2] for t in chosen], target, opts)
    scores = [{"yaw": round(x.yaw, 3), "tilt": x.tilt, "coarse_m": round(c, 5)}
              for x, c in zip(estimates, coarse_best) if x is not est]
    mine = None  # (score, start name, params, displacements, refine info, vertices): the best refined start
    for (_, start_name, _, part_info), (params, displacements, ref_info) in zip(chosen, refined):
        ref_info["parts"] = part_info
        verts = registered_vertices(engine, params, displacements)
        score = surface_fit(verts, work_metric, opts.kind).score
        scores.append({"yaw": round(est.yaw, 3), "tilt": est.tilt, "coarse_m": round(coarse_best[e], 5),
                       "start": start_name, "surface_distance_m": round(score, 5), "by_start": by_start,
                       "limb_search": search_record})
        if mine is None or score < mine[0]:
            mine = (score, start_name, params, displacements, ref_info, verts)
    _, start_name, params, displacements, ref_info, verts = mine
    # one orientation against another: the silhouette overshoot counts here, not among the starts above
    judged = body_score(verts, work_metric, opts.kind, view_axis)
    if judged.overshoot is not None:
        ref_info["silhouette_overshoot_m"] = round(judged.overshoot, 5)
    timings["refine"] = round(timings.get("refine", 0.0) + time.perf_counter() - t1, 3)
    return FitOutcome(fitted, params, displacements, norm.normalized_to_metres(est.points),
                      {"yaw": est.yaw, "tilt": est.tilt, "refine_start": start_name, "fit": _json_safe(fit_info),
                       "refine": _json_safe(ref_info), "hypotheses": scores, **by_yaw},
                      judged.score, judged.coverage, judged.reach, [(x.yaw, x.tilt) for x in estimates if x is not est],
                      coarse_best[e])


# Legs (or arms) exchanged that move no vertex farther than this (m) are the same limbs: held symmetrically
# (standing), so not polished a second time.
LIMBS_DISTINCT = 0.05
# The other bodies the polish's first round also refines: each pair of limbs the other way round.
EXCHANGES = {"legs": legs_exchanged, "arms": arms_exchanged}


def stage_polish(engine: Engine, outcome: FitOutcome, work_metric: np.ndarray, opts: RegistrationOptions,
                 view_axis: np.ndarray | None = None) -> FitOutcome:
    """More refinement rounds (``opts.polish_rounds``) for the body ``outcome`` settled on, against the scan's
    working points ``work_metric`` (M, 3): each the label-free coarse pass and the full refinement again, from
    it and, where that is another body, from it with its legs exchanged (``legs_exchanged``) and with its arms
    exchanged (``arms_exchanged``), all in one batch in the first round; the better-lying of them then
    (``body_score``, as orientations are compared) goes on alone, and replaces the outcome if it lies better
    than the outcome did.

    Each round's kernels anneal to 3 cm (coarse) and 1.5 cm (full), after which scan parts farther from the
    body stop pulling; annealing again from wide pulls them in. From the session-23 registrations of realval
    clean: one more round 5.93 -> 5.27 cm mean (3.82 -> 3.25 median), two 5.03 / 3.04, every shape better.
    Which leg is which is nearly invisible in the scan where the legs are spread in one plane, and the limb
    search places one leg at a time: the two bodies, given the same rounds, are told apart by their surfaces
    where nothing earlier tells (realval 32, a leap: 19.8 -> 3.9 cm per shape). Both: realval clean 5.93 / 3.82
    -> 3.90 / 2.98 cm. The arms the other way round too (session 28): realval partial 11.64 -> 11.55 cm (25, a
    guard, 9.2 -> 8.8), clean the same, ~0.5 s a scan. And (``opts.polish_limb_search``, session 30) from it with its
    limbs searched again (``search_limbs``, each bone also twisted where it is: ``opts.polish_limb_twists``): a
    forearm the refinements settled folded onto its upper arm where the scan's rises is swung up round it (realval
    noisy 34, a boxer's guard: the fist by the head had been taken for the head)."""
    if opts.polish_rounds <= 0 or opts.refinement == "none":
        return outcome
    target, _ = refinement_points(work_metric, None, opts)
    starts, names = [outcome.params.detach()], [None]  # the body settled on, then the exchanged limbs' bodies
    record = {"before_m": round(outcome.surface_distance, 5)}
    settled = body_vertices(engine, outcome.params)
    for limbs, exchange in EXCHANGES.items():
        other = outcome.params.detach()
        other.body_pose = exchange(other.body_pose)
        spread = float(np.linalg.norm(body_vertices(engine, other) - settled, axis=1).max())
        record[f"{limbs}_spread_m"] = round(spread, 4)
        if spread > LIMBS_DISTINCT:
            starts.append(other)
            names.append(limbs)
    if opts.polish_limb_search:
        searched, search_info = search_limbs(engine.body_model, outcome.params, target.to(engine.device),
                                             KINDS[opts.kind], twists=opts.polish_limb_twists)
        record["limbs_moved"] = search_info["moved"]
        if search_info["moved"]:
            starts.append(searched)
            names.append("searched")
    for r in range(opts.polish_rounds):
        coarse = stage_part_refine(engine, [(start, None, False) for start in starts], target, opts)
        # the last round over every surface vertex (the earlier ones over every refine_vertex_stride-th), and
        # per-vertex detail (refinement "detail") once, on its body
        last = (replace(opts, refine_vertex_stride=1) if r == opts.polish_rounds - 1
                else replace(opts, refinement="chamfer"))
        refined = stage_refine(engine, [params for params, _ in coarse], target, last)
        judged = [body_score(registered_vertices(engine, params, displacements), work_metric, opts.kind, view_axis)
                  for params, displacements, _ in refined]
        k = int(np.argmin([j.score for j in judged]))
        if r == 0:  # the legs decided after the first round (the coarse pass alone cannot tell: realval 32, session
            # 25: the exchanged legs' coarse pass 13% behind, their refinement 1% ahead); later rounds refine the winner
            record.update({f"{limbs}_exchanged": names[k] == limbs for limbs in EXCHANGES},
                          limbs_searched=names[k] == "searched",
                          first_round_m=[round(j.score, 5) for j in judged])
        refined, judged = [refined[k]], [judged[k]]
        starts = [refined[0][0]]
    record["after_m"] = round(judged[0].score, 5)
    info = {**outcome.info, "polish": record}
    if judged[0].score >= outcome.surface_distance:
        return replace(outcome, info={**info, "polish": {**record, "kept": False}})
    params, displacements, _ = refined[0]
    return replace(outcome, params=params, displacements=displacements, surface_distance=judged[0].score,
                   coverage=judged[0].coverage, reach=judged[0].reach, info=info)


# SMPL joints whose line is the body's spine as ``righted_tilt`` stands it up: the pelvis and the neck.
SPINE_JOINTS = (0, 12)


def righted_tilt(engine: Engine, outcome: FitOutcome, min_angle: float) -> str | None:
    """The tilt (``tilt_towards``) that stands the registered body's spine (pelvis to neck, ``SPINE_JOINTS``) up,
    where it lies more than ``min_angle`` (radians) from the scan direction the body's estimate was made with up;
    else None. The field was trained on people standing up, within ~7 degrees of +Y: a person lying or leaping
    between the named tilts reaches it leaning (realval partial 32: 45 degrees between two horizontal axes),
    and the body the fit finds from that estimate is the best guess of where their spine is."""
    joints = engine.body_model.smpl.J_regressor.detach().cpu().numpy() @ body_vertices(engine, outcome.params)
    spine = joints[SPINE_JOINTS[1]] - joints[SPINE_JOINTS[0]]
    stood = scan_up(orientation_matrix(outcome.info["yaw"], outcome.info.get("tilt", "upright")))
    angle = float(np.arccos(np.clip(spine @ stood / max(np.linalg.norm(spine), 1e-9), -1.0, 1.0)))
    return tilt_towards(spine) if angle > min_angle else None


def misses_scan(outcome: FitOutcome, opts: RegistrationOptions) -> bool:
    """Whether a registration leaves so much of its scan far from the body that the person may not be upright:
    less than ``retry_coverage`` of the scan within 2 cm of the body and less than ``retry_reach`` within
    REACH_M. The tilted retry, which costs as much again as the registration, runs only then.

    Within 2 cm alone, a clothed person's upright registration (a shirt 1-3 cm off the skin) or a noisy scan's
    (5 mm) looks as poor as one of a person lying or leaping (realval clothed and noisy: 0.63-0.79 of the
    scan within 2 cm of right bodies, 0.97-0.99 within 5 cm); a person registered upright who is not leaves
    a limb's worth and more of the scan beyond 5 cm (realval: 0.57-0.86 within 5 cm). A wrong yaw does not
    (noisy 36: 0.98 within 5 cm at the wrong yaw, 7.0 against 3.6 cm), so the other-yaw retry keeps the
    2 cm test alone."""
    return outcome.coverage < opts.retry_coverage and outcome.reach < opts.retry_reach


def gives_up_above(kept: FitOutcome, margin: float | None) -> float | None:
    """The coarse score (``body_score`` of a retry's best coarse pass) above which an other-yaw retry stops
    before the limb search and the refinement, most of its cost: worse than the kept registration's best
    coarse pass by more than ``margin`` (None: never).

    Between orientations the coarse passes already tell (``stage_fit_and_refine``). Realval, every variant
    and clothed (session 32), 50 other-yaw retries: the 21 that won had coarse passes at most 4.7% behind the
    kept one's (under loose clothes 11 of 22 won, up to 6.7% behind), most within 1%, yet with bodies 3-11 cm
    from the kept ones at the 95th percentile (other bodies, not the same again); 12 were 11.5-74% behind,
    and none of those won where they were refined (clean, clothed) or changed a registration where they were
    not (every variant's scores the same)."""
    return None if margin is None else kept.coarse_score * (1.0 + margin)


def replaces(retry: FitOutcome, outcome: FitOutcome, tilt_margin: float) -> bool:
    """Whether a retry's registration replaces the one kept: its body lies better on the scan (lower surface
    distance), and by more than ``tilt_margin`` of the kept one's where the retry lays an upright scan on its
    side (a tilted orientation against an upright one).

    The scan's up axis is what the user said (``up``) and most people are scanned upright; the tilted retry
    is there for those who are not (a cartwheel, a kick, someone lying), whose upright registrations lie 55-75%
    worse than the tilted ones on realval (clean, points and partial 10 and 32). Where an upright person's
    registration is poor for other reasons (a raised arm missed), a tilted one can lie a little better and be
    wrong: realval points 39 (sitting, 9% better tilted: 4.4 -> 16.9 cm per shape) and 28 (5%: 3.1 -> 5.2)."""
    upright = outcome.info.get("tilt", "upright") == "upright"
    margin = tilt_margin if upright and retry.info.get("tilt", "upright") != "upright" else 0.0
    return retry.surface_distance < outcome.surface_distance * (1.0 - margin)


def preferred_hypothesis(scores: list[float], margin: float) -> int:
    """Index of the hypothesis to keep, given each one's surface score (lower is better) in the order the
    screening ranked them: a later one replaces the one kept only when it lies better by more than ``margin``
    of the kept one's score. The score of one scan registered at other yaws varies by about 1% (realval 34
    turned four ways: 13.3-13.6 mm mean distance), so a smaller gain is noise, and the screening's order is
    the better guide (a near tie chose a wrong yaw on realval 37: 24.97 against 24.99 mm)."""
    keep = 0
    for i, score in enumerate(scores[1:], start=1):
        if score < scores[keep] * (1.0 - margin):
            keep = i
    return keep


def body_vertices(engine: Engine, params: BodyParams) -> np.ndarray:
    with torch.no_grad():
        out = engine.body_model(params.betas, params.body_pose, params.global_orient, params.transl, params.scale)
    return out.vertices[0].cpu().numpy().astype(np.float64)


def registered_vertices(engine: Engine, params: BodyParams, displacements: np.ndarray | None) -> np.ndarray:
    """(V, 3) metric vertices of the body ``params`` plus its per-vertex ``displacements`` (V, 3), if any."""
    verts = body_vertices(engine, params)
    return verts if displacements is None else verts + displacements


def _json_safe(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _json_safe(v)
        elif isinstance(v, (np.floating, np.integer)):
            out[k] = v.item()
        elif isinstance(v, (float, int, str, bool, list)) or v is None:
            out[k] = v
        elif isinstance(v, torch.Tensor) and v.numel() == 1:
            out[k] = v.item()
    return out


def register_scan(engine: Engine, scan: Scan, options: dict | RegistrationOptions | None = None,
                  progress: Progress | None = None) -> Registration:
    """Register the body model to a loaded scan; every stage is timed."""
    opts = options if isinstance(options, RegistrationOptions) else RegistrationOptions.from_dict(options)
    # units "auto" read once off the whole scan, so the scene's and the person's normalisations agree
    opts = replace(opts, units=resolve_units(scan.points, opts.units))
    progress = progress or (lambda stage, frac: None)
    timings: dict[str, float] = {}
    metrics: dict = {}

    def timed(name: str, frac: float, fn):
        progress(name, frac)
        t0 = time.perf_counter()
        value = fn()
        timings[name] = round(time.perf_counter() - t0, 3)
        return value

    body_mask, thin, norm = timed("normalize", 0.05, lambda: stage_isolate_body(scan, opts))
    metrics["clutter_removed_fraction"] = round(float(1.0 - body_mask.mean()), 5)
    asked = opts
    scene = opts.object_pass and not body_mask.all()
    outcome, opts = register_person(engine, scan, body_mask, norm, asked, timed, timings, metrics, progress,
                                    thin=thin, objects_follow=scene)
    scan_metric = norm.to_metres_frame(scan.points)
    if scene and opts.kind != "partial":
        # The scan is a scene (a floor or objects were found before the fit): an object touching the person
        # (a box at their foot, a chair) survived that, and the network and the fit took it for body. What the
        # registered body leaves unexplained and is solid, not a surface patch or a limb, is such an object:
        # take it out and register the person again. Not for a single view: there the pieces found before the
        # fit are mostly the person's own (a limb seen apart from the body), and not measured there.
        objects = timed("objects", 0.85, lambda: solid_pieces(scan_metric, body_vertices(engine, outcome.params),
                                                                within=body_mask))
        metrics["objects_removed_fraction"] = round(float(objects.mean()), 5)
        if objects.any():
            t0 = time.perf_counter()
            body_mask = body_mask & ~objects
            norm = person_normalization(scan, body_mask, opts)
            scan_metric = norm.to_metres_frame(scan.points)
            # the person's orientation stands (what the object changed is a limb or two): an estimate, fit and
            # refinement there, none of the first pass's screening and retries; and at the orientation the
            # first pass weighed against it, if any (the object may be what told them apart)
            found = [(outcome.info["yaw"], outcome.info.get("tilt", "upright"))] + outcome.others
            outcome, opts = register_person(engine, scan, body_mask, norm, asked, lambda name, frac, fn: fn(),
                                            {}, metrics, progress, orientation=found)
            timings["object_pass"] = round(time.perf_counter() - t0, 3)
    metrics.update(outcome.info)
    params, displacements, template_metric = outcome.params, outcome.displacements, outcome.template_metric
    verts_metric = registered_vertices(engine, params, displacements)
    apart = person_apart(thin, opts.kind)
    metrics["person_apart_fraction"] = round(float(apart.mean()), 5)
    corr = timed("correspond", 0.90, lambda: scan_body_correspondences(
        scan_metric, verts_metric, known_clutter=~body_mask & ~apart, known_person=apart))
    metrics["clutter_fraction"] = float((corr.scan_to_template < 0).mean())
    metrics["clutter_threshold_m"] = corr.clutter_threshold
    metrics["quality"] = registration_quality(scan_metric, verts_metric, corr)
    return Registration(
        params=params, vertices=_metric_to_input(norm, verts_metric),
        template_points=_metric_to_input(norm, template_metric),
        fitted_vertices=_metric_to_input(norm, body_vertices(engine, outcome.fitted)), correspondences=corr,
        normalization=norm, metrics=metrics, timings_s=timings)


def register_person(engine: Engine, scan: Scan, body_mask: np.ndarray, norm: Normalization,
                    opts: RegistrationOptions, timed: Callable, timings: dict, metrics: dict,
                    progress: Progress, orientation: list[tuple[float, str]] | None = None,
                    thin: np.ndarray | None = None, objects_follow: bool = False
                    ) -> tuple[FitOutcome, RegistrationOptions]:
    """The body fitted and refined to the scan's person points (``body_mask`` (N,), normalised by ``norm``):
    working points, scan kind, orientation screening, NF-ICP estimates, fit and refinement, and the retries
    of a poor fit (another yaw, then the scan laid on its side). Returns the outcome and the options with the
    scan kind resolved. ``timed(name, frac, fn)`` times a stage into ``timings``; ``metrics`` gets each
    stage's figures. ``orientation`` [(yaw, tilt), ...]: estimate at those orientations only (the first
    preferred, as the screening's best), without screening or retries (orientations already weighed on the
    same person). ``thin`` (N,): the thin pieces apart from the person (``stage_isolate_body``); for a single
    view they join the points fitted after the network (``person_apart``), never the network's input.
    ``objects_follow``: a scene whose objects this registration will find (``register_scan``'s object pass)."""
    pts_norm = timed("resample", 0.08, lambda: stage_working_points(
        norm.apply(scan.points[body_mask]), body_faces(scan, body_mask)))
    metrics["working_points"] = int(len(pts_norm))
    work_metric = norm.normalized_to_metres(pts_norm)
    kind, view_axis = timed("view", 0.09, lambda: stage_scan_kind(work_metric, opts, metrics))
    opts = replace(opts, kind=kind)
    apart = None if thin is None else person_apart(thin, kind)
    if apart is not None and apart.any():
        # after the working points, so the network's points are still their first len(pts_norm) rows
        work_metric = np.concatenate([work_metric, norm.normalized_to_metres(
            stage_working_points(norm.apply(scan.points[apart])))])
    if orientation is not None:
        ests = timed("nficp", 0.30, lambda: [stage_estimate(engine, pts_norm, yaw, opts, tilt)
                                              for yaw, tilt in orientation])
        outcome = stage_fit_and_refine(engine, ests, norm, work_metric, opts, timings, view_axis)
        return stage_polish(engine, outcome, work_metric, opts, view_axis), opts
    orients = timed("orient", 0.10, lambda: stage_orient(engine, pts_norm, norm, opts))
    metrics["orient_residual_by_yaw_m"] = {round(y, 3): round(r, 5) for r, y in orients}
    # not for a single view: there the coarse passes fit scan-to-model and cover the seen side from either yaw
    # (realval partial, both yaws where they tie: 12.66 -> 13.27 cm, every tied scan but one the same or worse)
    yaws = screened_hypotheses(orients, 1 if kind == "partial" else opts.fit_hypotheses, opts.screen_tie)
    estimates = timed("nficp", 0.30, lambda: [stage_estimate(engine, pts_norm, yaw, opts) for yaw in yaws])
    metrics["nficp_loss_before"] = estimates[0].losses[0]
    metrics["nficp_loss_after"] = estimates[0].losses[-1]
    progress("fit", 0.40)
    outcome = stage_fit_and_refine(engine, estimates, norm, work_metric, opts, timings, view_axis)
    tried = [est.yaw for est in estimates]
    retries = []

    def better_of(outcome: FitOutcome, ests: list[TemplateEstimate], give_up_above: float | None = None
                  ) -> FitOutcome:
        """Fit and refine one more orientation's estimate (the best of ``ests`` after the coarse passes); the
        better surface wins (``replaces``: a tilted one over an upright one by ``tilt_margin``). Not refined
        where its best coarse pass scores above ``give_up_above``."""
        retry = stage_fit_and_refine(engine, ests, norm, work_metric, opts, timings, view_axis, give_up_above)
        yaw, tilt = retry.info["yaw"], retry.info.get("tilt", "upright")
        gave_up = retry.info.get("gave_up_after_coarse", False)
        retries.append({"yaw": round(yaw, 3), **({} if tilt == "upright" else {"tilt": tilt}),
                        **({"coarse_m_by_yaw": retry.info["coarse_m_by_yaw"]} if "coarse_m_by_yaw" in retry.info else {}),
                        "coarse_m": round(retry.coarse_score, 5), "kept_coarse_m": round(outcome.coarse_score, 5),
                        "kept_surface_distance_m": round(outcome.surface_distance, 5),
                        **({"gave_up_after_coarse": True} if gave_up else
                           {"coverage": round(retry.coverage, 4), "reach": round(retry.reach, 4),
                            "surface_distance_m": round(retry.surface_distance, 5)})})
        return retry if replaces(retry, outcome, opts.tilt_margin) else outcome

    ranked_yaws = [y for _, y in orients]
    for _ in range(opts.max_retries):
        if outcome.coverage >= opts.retry_coverage:
            break
        # A poor fit is often a wrong orientation (the screening can rank a yaw and its neighbour first, and
        # the person's back as their front): try the best-ranked yaw far from every one tried, keep the better.
        yaw = next_distinct_yaw(ranked_yaws, tried, opts.retry_separation)
        if yaw is None:
            break
        progress("retry", 0.70)
        tried.append(yaw)
        give_up = gives_up_above(outcome, opts.retry_coarse_margin)
        outcome = better_of(outcome, [stage_estimate(engine, pts_norm, yaw, opts)], give_up)
        if retries[-1].get("gave_up_after_coarse") and opts.retry_yaws > 1:
            # That yaw lies far worse than the kept one already after its coarse passes, and the person's front
            # may lie where the screening ranked lower (realval under loose clothes, 12: backwards at the first
            # yaw, the retry's 26% behind, the front ranked after both): the other yaws a quarter turn from
            # every one tried, together, the best-lying going on (only where the first gives up: 15 of 72
            # realval retries in session 32, every variant and clothed; the others never pay for them)
            more = retry_yaws(ranked_yaws, tried, opts.retry_yaws - 1, opts.retry_separation)
            if more:
                tried += more
                outcome = better_of(outcome, [stage_estimate(engine, pts_norm, y, opts) for y in more], give_up)
    if misses_scan(outcome, opts) and opts.tilt_retry and opts.refinement != "none":
        # Still poor: the person may not be upright (lying, leaping, diving), which no yaw fixes. Screen the
        # scan laid on each side (half the yaws each), estimate and fit the best-ranked tilted orientations,
        # and refine the one whose fitted body lies best on the scan (and any within the margin of it).
        progress("retry", 0.80)
        t0 = time.perf_counter()
        half = max(1, opts.screen_yaws // 2)
        tilted = sorted((r, y, t) for t in TILTS if t != "upright"
                        for r, y in stage_orient(engine, pts_norm, norm, opts, tilt=t, yaws=half))
        candidates = [(y, t) for _, y, t in tilted[:max(1, opts.tilt_candidates)]]
        if opts.principal_tilts:
            # a person lying between the named tilts' axes: their principal axis stood up, each way, with the
            # best-screened yaw; candidates beside the named ones, not ranked against them by the screening.
            # A single view's fitted bodies tell head from feet wrongly (realval partial 32, a leap, stood head
            # down: 45.5 -> 71.7 cm per shape), so there only the way nearer the user's up (partial 10, a kick,
            # 12.3 -> 5.2; partial 10.96 -> 10.29 cm, no other shape changed)
            candidates += [(stage_orient(engine, pts_norm, norm, opts, tilt=t, yaws=half)[0][1], t)
                           for t in principal_tilts(pts_norm, upward_only=opts.kind == "partial")]
        timings["orient_tilted"] = round(time.perf_counter() - t0, 3)
        t0 = time.perf_counter()
        ranked = stage_rank_by_fit(engine, [stage_estimate(engine, pts_norm, y, opts, t) for y, t in candidates],
                                   norm, work_metric, opts.kind, view_axis)
        timings["rank_tilted"] = round(time.perf_counter() - t0, 3)
        metrics["tilted_candidates"] = [{"yaw": round(est.yaw, 3), "tilt": est.tilt, "fit_surface_m": round(score, 5)}
                                        for score, est in ranked]
        # fitted bodies that lie within ``tilt_tie`` of the best are a tie the fit cannot break (realval 32 with
        # another field: the right tilt's fit 0.4% behind a wrong one; as clutter, 1.3% behind, and 9% behind
        # once 30 of its 56,000 points fell to the floor: the fit's ranking of tilts is that fragile). Nor can
        # the coarse passes (realval points 32: they chose the tilt that refined 11% better than upright over
        # the one that refined over 20% better): each tied tilt is refined in turn, the better kept
        for est in tied_with_best(ranked, opts.tilt_tie):
            outcome = better_of(outcome, [est])
        righted = righted_tilt(engine, outcome, opts.righting_angle)
        if righted is not None:
            # the body found stands between the tilts tried: estimate once more with its spine stood up (the
            # yaw screened as the tilts are, half the yaws)
            t0 = time.perf_counter()
            yaw = stage_orient(engine, pts_norm, norm, opts, tilt=righted, yaws=half)[0][1]
            outcome = better_of(outcome, [stage_estimate(engine, pts_norm, yaw, opts, righted)])
            timings["righted"] = round(time.perf_counter() - t0, 3)
            metrics["righted_tilt"] = righted
    if retries:
        metrics["retries"] = retries
    else:
        metrics.pop("retries", None)  # a first pass's, when this is the second
    # Before a scene's objects are taken out, the scan its body leaves unexplained is theirs: the polish's limb
    # search would reach a limb into them, and the body found is what finds them (realval clutter 38, an arm
    # into the box: 4.0 -> 10.8 cm per shape). The pass after them searches.
    polish_opts = replace(opts, polish_limb_search=False) if objects_follow and kind != "partial" else opts
    outcome = timed("polish", 0.84, lambda: stage_polish(engine, outcome, work_metric, polish_opts, view_axis))
    return outcome, opts


def __getattr__(name: str):
    # register_file and correspond_files write files, so they live in model.outputs (which imports this
    # module); they stay importable from here, resolved on first use to avoid an import cycle.
    if name in ("register_file", "correspond_files"):
        from model import outputs

        return getattr(outputs, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
