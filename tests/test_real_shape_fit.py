"""The fit's defences against what the field does on real people (docs/BENCHMARKS.md, realval): hands voted
onto the chest, so that a fit to the 690 points folds the arms onto the torso. Synthetic bodies with known
truth; the failure is put in by hand."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from model.fitting import BodyParams, PartMatcher, posed_vertices
from model.orientation import principal_tilts, scan_up, tilt_towards, upright_turn
from model.pipeline import (TILTS, FitOutcome, RegistrationOptions, TemplateEstimate, body_vertices, next_distinct_yaw,
                            orientation_matrix, registered_vertices, preferred_hypothesis, register_scan, screened_hypotheses,
                            misses_scan, replaces, retry_yaws, stage_fit_and_refine, surface_fit,
                            tied_with_best)
from model.scan_io import Scan, normalize
from model.synthetic import ScanOptions, SyntheticBody, make_scan, yaw_matrix

ARM_CHAIN = (18, 19, 20, 21, 22, 23)  # elbows, wrists, hands


def _a_pose_body(engine, abduction: float = 0.35) -> tuple[BodyParams, SyntheticBody]:
    pose = torch.zeros(1, 69)
    pose[0, 15 * 3 + 2], pose[0, 16 * 3 + 2] = abduction, -abduction  # 0.35: a little above the rest A pose
    params = BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, 0.6, 0.0]]),
                        transl=torch.tensor([[0.1, 0.0, -0.2]]), scale=torch.ones(1, 1))
    verts = body_vertices(engine, params)
    return params, SyntheticBody(np.zeros(10), pose[0].numpy(), np.array([0, 0.6, 0.0]), verts,
                                 engine.body_model.faces)


def _arm_vertices(engine) -> np.ndarray:
    w = engine.body_model.smpl.lbs_weights.detach().cpu().numpy()
    return np.flatnonzero(w[:, list(ARM_CHAIN)].sum(1) > 0.5)


def _folded(params: BodyParams) -> BodyParams:
    """The arms folded onto the chest: shoulders down and forward, elbows bent."""
    out = params.detach()
    for j, sign in ((16, 1.0), (17, -1.0)):
        out.body_pose[0, (j - 1) * 3:(j - 1) * 3 + 3] = torch.tensor([-0.6, 0.0, -0.9 * sign])
    for j, axis in ((18, [-1.0, -1.0, 0.0]), (19, [-1.0, 1.0, 0.0])):
        out.body_pose[0, (j - 1) * 3:(j - 1) * 3 + 3] = torch.tensor(axis) / np.sqrt(2) * 2.0
    return out


def test_part_matches_stay_inside_parts():
    scan = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.1, 0, 0]])
    verts = torch.tensor([[0.05, 0, 0], [0.95, 0, 0], [5.0, 0, 0]])
    m = PartMatcher(vertex_labels=np.array([0, 1, -1]), scan_labels=np.array([1, 0, -1]), scan=scan)
    s2m, m2s = m.match(verts)
    # scan point 0 (part 1) must take vertex 1 (part 1) though vertex 0 is nearer; the unsure point takes the
    # nearest vertex that has a part; vertex 2 has no part and no match
    assert s2m.tolist() == [1, 0, 0]
    assert m2s.tolist() == [1, 0, -1]


def test_an_a_pose_body_whose_hands_were_voted_onto_the_chest_is_fitted_with_its_arms_on_its_arms(engine):
    truth_params, body = _a_pose_body(engine)
    rng = np.random.default_rng(3)
    scan = make_scan(body, ScanOptions(num_points=6000, noise=0.002), rng)
    pts, norm = normalize(scan.points)
    tpl = engine.checkpoint.template
    arms = _arm_vertices(engine)
    # what the field gives on real people: the template points of the arms where the folded arms would be
    folded = posed_vertices(engine.body_model, _folded(truth_params)).numpy()
    voted = norm.apply(folded[tpl.indices])
    labels = np.argmin(np.linalg.norm(body.vertices[tpl.indices][None] - scan.points[:, None], axis=2), axis=1)
    est = TemplateEstimate(points=voted, weights=None, yaw=0.0, losses=[0.0], point_labels=labels,
                           point_offsets=np.zeros(len(pts)))

    def arm_error(opts):
        out = stage_fit_and_refine(engine, [est], norm, norm.normalized_to_metres(pts), opts, {})
        v = body_vertices(engine, out.params)
        return float(np.linalg.norm(v[arms] - body.vertices[arms], axis=1).mean()), out

    plain, _ = arm_error(RegistrationOptions(arm_restarts=False, part_refine_iters=0, limb_search=False))
    guarded, out = arm_error(RegistrationOptions())
    assert plain > 0.10, plain  # the plain fit and Chamfer keep the arms folded
    assert guarded < 0.04, (guarded, out.info)
    assert out.info["refine_start"] != "fit"



def test_with_wrong_part_labels_the_label_free_restarts_compete_and_the_scan_chooses(engine):
    # realval shape 28 (arms held out, the body leaning): the field's part labels are wrong there and every
    # part-constrained start ends worse than a label-free one. Here the labels are shuffled outright (on this
    # clean synthetic body the plain Chamfer still recovers from either family; what is checked is that both
    # compete and the final surface decides).
    truth_params, body = _a_pose_body(engine, abduction=0.9)
    scan = make_scan(body, ScanOptions(num_points=6000, noise=0.002), np.random.default_rng(4))
    pts, norm = normalize(scan.points)
    tpl = engine.checkpoint.template
    arms = _arm_vertices(engine)
    folded = posed_vertices(engine.body_model, _folded(truth_params)).numpy()[tpl.indices]
    true_labels = np.argmin(np.linalg.norm(body.vertices[tpl.indices][None] - scan.points[:, None], axis=2), axis=1)
    est = TemplateEstimate(points=norm.apply(folded), weights=None, yaw=0.0, losses=[0.0],
                           point_labels=np.random.default_rng(5).permutation(true_labels),
                           point_offsets=np.zeros(len(pts)))

    def arm_error(opts):
        out = stage_fit_and_refine(engine, [est], norm, norm.normalized_to_metres(pts), opts, {})
        v = body_vertices(engine, out.params)
        return float(np.linalg.norm(v[arms] - body.vertices[arms], axis=1).mean()), out

    error, out = arm_error(RegistrationOptions(free_restarts=True, limb_search=False))
    assert error < 0.03, (error, out.info)
    # the best part-constrained start and the best label-free one were both fully refined; the final
    # surface distance chose between them
    finals = {h["start"]: h["surface_distance_m"] for h in out.info["hypotheses"]}
    assert len(finals) == 2 and sum(name.endswith("_free") for name in finals) == 1, finals
    assert out.info["refine_start"] == min(finals, key=finals.get)
    assert {"arms_at_rest_free", "arms_down_free", "arms_out_free"} <= set(out.info["hypotheses"][0]["by_start"])


def test_a_leg_kicked_back_that_the_field_left_hanging_is_found_by_the_limb_search(engine):
    # realval shape 10 (a child kicking, one leg stretched back at hip height): the field votes that leg's
    # template points down beside the other one, and every Chamfer start keeps it there.
    pose = torch.zeros(1, 69)
    pose[0, 0:3] = torch.tensor([1.3, 0.0, 0.1])  # left hip: the leg kicked back
    pose[0, 9:12] = torch.tensor([0.6, 0.0, 0.0])  # left knee, a little bent
    truth = BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([[0.0, 0.6, 0.0]]),
                       transl=torch.tensor([[0.1, 0.0, -0.2]]), scale=torch.ones(1, 1))
    verts = body_vertices(engine, truth)
    body = SyntheticBody(np.zeros(10), pose[0].numpy(), np.array([0, 0.6, 0.0]), verts, engine.body_model.faces)
    scan = make_scan(body, ScanOptions(num_points=6000, noise=0.002), np.random.default_rng(6))
    pts, norm = normalize(scan.points)
    tpl = engine.checkpoint.template
    hanging = truth.detach()
    hanging.body_pose[0, 0:12] = 0.0
    voted = norm.apply(posed_vertices(engine.body_model, hanging).numpy()[tpl.indices])
    labels = np.argmin(np.linalg.norm(verts[tpl.indices][None] - scan.points[:, None], axis=2), axis=1)
    est = TemplateEstimate(points=voted, weights=None, yaw=0.0, losses=[0.0], point_labels=labels,
                           point_offsets=np.zeros(len(pts)))
    w = engine.body_model.smpl.lbs_weights.detach().cpu().numpy()
    leg = np.flatnonzero(w[:, [4, 7, 10]].sum(1) > 0.5)  # below the left knee

    def leg_error(opts):
        out = stage_fit_and_refine(engine, [est], norm, norm.normalized_to_metres(pts), opts, {})
        return float(np.linalg.norm(body_vertices(engine, out.params)[leg] - verts[leg], axis=1).mean()), out

    without, _ = leg_error(RegistrationOptions(limb_search=False, arm_restarts=False))
    found, out = leg_error(RegistrationOptions(arm_restarts=False))  # the arm restarts do not matter here
    assert without > 0.15, without  # the fit's own start keeps the leg down
    assert found < 0.04, (found, out.info)
    assert out.info["refine_start"].startswith("limb_search")


def test_a_retry_turns_the_scan_away_from_every_orientation_tried():
    # realval shape 21: the screening ranked pi and 5 pi / 4 first, both the person's back; the retry must
    # not spend itself on the neighbour of the first choice.
    ranked = [np.pi, 1.25 * np.pi, 0.0, 0.75 * np.pi]
    assert next_distinct_yaw(ranked, [np.pi]) == 0.0
    assert next_distinct_yaw(ranked, [np.pi, 0.0]) is None  # nothing left a quarter turn from both
    assert next_distinct_yaw(ranked, [np.pi], separation=np.pi / 8) == 1.25 * np.pi
    assert next_distinct_yaw([0.1], [2 * np.pi - 0.1], separation=0.5) is None  # distance wraps around


def test_one_retry_can_estimate_several_yaws_each_a_quarter_turn_from_the_others():
    eighths = [k * np.pi / 4 for k in (4, 5, 0, 3, 1, 6, 2, 7)]  # a screening's ranking, best first
    assert retry_yaws(eighths, [np.pi], 1) == [0.0]  # as next_distinct_yaw
    # the back (0) first, then the sides in the screening's order, each a quarter turn from all the others;
    # the neighbours of a yaw tried (5, 3, 1 and 7 eighths) never
    assert retry_yaws(eighths, [np.pi], 3) == [0.0, 1.5 * np.pi, 0.5 * np.pi]
    assert retry_yaws(eighths, [np.pi], 5) == [0.0, 1.5 * np.pi, 0.5 * np.pi]  # no fourth yaw that far apart
    assert retry_yaws(eighths, [np.pi, 0.0, 1.5 * np.pi, 0.5 * np.pi], 2) == []


def test_of_two_orientations_the_coarse_passes_pick_the_right_one_and_only_it_is_refined(engine):
    # a scan whose screening ranked a wrong orientation first (realval clutter 34): the estimate at the right
    # one comes second, and its coarse pass decides, before any full refinement
    truth_params, body = _a_pose_body(engine)
    scan = make_scan(body, ScanOptions(num_points=6000, noise=0.002), np.random.default_rng(6))
    pts, norm = normalize(scan.points)
    tpl = engine.checkpoint.template
    right = norm.apply(body.vertices[tpl.indices])
    centre = right.mean(0)
    turn = orientation_matrix(np.pi / 2)
    wrong = (right - centre) @ turn.T + centre  # the same points turned a quarter about the vertical
    labels = np.argmin(np.linalg.norm(body.vertices[tpl.indices][None] - scan.points[:, None], axis=2), axis=1)
    ests = [TemplateEstimate(points=p, weights=None, yaw=y, losses=[0.0], point_labels=labels,
                             point_offsets=np.zeros(len(pts))) for p, y in ((wrong, 1.57), (right, 0.0))]
    out = stage_fit_and_refine(engine, ests, norm, norm.normalized_to_metres(pts),
                               RegistrationOptions(limb_search=False), {})
    assert out.info["yaw"] == 0.0, out.info["hypotheses"]
    refined = [h for h in out.info["hypotheses"] if "start" in h]
    assert refined and all(h["yaw"] == 0.0 for h in refined)  # the other orientation got no full refinement
    (other,) = [h for h in out.info["hypotheses"] if "start" not in h]
    assert other["yaw"] == 1.57 and other["coarse_m"] > refined[0]["coarse_m"] * 1.01
    err = np.linalg.norm(body_vertices(engine, out.params) - body.vertices, axis=1).mean()
    assert err < 0.02, err


def test_a_later_hypothesis_wins_only_by_more_than_the_margin():
    # realval 37: the second-screened yaw lay 0.08% better and was wrong; 11 and 34: 5% better and right
    assert preferred_hypothesis([0.02499, 0.02497], margin=0.01) == 0
    assert preferred_hypothesis([0.02567, 0.02426], margin=0.01) == 1
    assert preferred_hypothesis([0.02499, 0.02497], margin=0.0) == 1  # no margin: the lower score
    assert preferred_hypothesis([0.030, 0.0299, 0.0280], margin=0.01) == 2  # against the kept one, in order
    assert preferred_hypothesis([0.030, 0.0280, 0.0279], margin=0.01) == 1
    assert preferred_hypothesis([0.05], margin=0.01) == 0


def test_a_second_yaw_is_a_hypothesis_only_where_the_screening_ties():
    screened = [(0.03396, 3.93), (0.03470, 0.79), (0.03480, 5.50), (0.0400, 2.36)]  # best first, 2.2% then 2.5%
    assert screened_hypotheses(screened, 2, tie=0.03) == [3.93, 0.79]
    assert screened_hypotheses(screened, 2, tie=0.02) == [3.93]  # told apart: one hypothesis
    assert screened_hypotheses(screened, 3, tie=0.03) == [3.93, 0.79, 5.50]
    assert screened_hypotheses(screened, 2, tie=None) == [3.93, 0.79]  # no tie rule: the count alone
    assert screened_hypotheses(screened, 1, tie=0.5) == [3.93]
    assert screened_hypotheses(screened[:1], 2, tie=0.03) == [3.93]


def test_tilted_candidates_within_the_tie_of_the_best_are_all_kept_in_rank_order():
    ranked = [(0.1406, "a"), (0.1424, "b"), (0.1450, "c"), (0.19, "d")]  # realval clutter 32's four, rounded
    assert tied_with_best(ranked, 0.03) == ["a", "b"]
    assert tied_with_best(ranked, 0.01) == ["a"]
    assert tied_with_best(ranked, 0.0) == ["a"]
    assert tied_with_best(ranked, 0.5) == ["a", "b", "c", "d"]
    # the same scan with its floor found: the right tilt (b) 9.4% behind
    assert tied_with_best([(0.1362, "a"), (0.1491, "b"), (0.1832, "c"), (0.1933, "d")], 0.1) == ["a", "b"]
    assert RegistrationOptions().tilt_tie == 0.1


def test_a_tilted_retry_replaces_an_upright_registration_only_by_the_margin():
    def outcome(surface: float, tilt: str = "upright") -> FitOutcome:
        return FitOutcome(None, None, None, np.zeros((690, 3)), {"yaw": 0.0, "tilt": tilt}, surface, 0.7)

    upright, margin = outcome(0.0385), RegistrationOptions().tilt_margin
    assert margin == 0.2
    assert not replaces(outcome(0.0349, "z_up"), upright, margin)  # realval points 39: 9% better, and wrong
    assert replaces(outcome(0.0231, "up(0.1624,0.6150,-0.7716)"), outcome(0.0717), margin)  # realval 10's kick
    assert replaces(outcome(0.0349, "z_up"), upright, 0.0)
    # between two upright or two tilted registrations the better one wins, by any amount
    assert replaces(outcome(0.0380), upright, margin) and not replaces(outcome(0.0390), upright, margin)
    assert replaces(outcome(0.0300, "x_up"), outcome(0.0310, "z_up"), margin)
    # an upright retry after a tilted one won (the righting, another yaw) needs no margin either
    assert replaces(outcome(0.0300), outcome(0.0310, "z_up"), margin)


def test_only_a_registration_that_leaves_scan_far_from_the_body_is_retried_tilted(engine):
    """A right body under a garment leaves the scan within a few cm (not 2); a wrong one leaves some of it far."""
    params, synthetic = _a_pose_body(engine)
    verts = body_vertices(engine, params)
    sampled = make_scan(synthetic, ScanOptions(num_points=6000, noise=0.0), np.random.default_rng(0))
    scan, near = sampled.points, sampled.vertex_of_point
    normals = trimesh.Trimesh(synthetic.vertices, synthetic.faces, process=False).vertex_normals
    opts = RegistrationOptions()

    def outcome_on(points: np.ndarray) -> FitOutcome:
        fit = surface_fit(verts, points, "full")
        return FitOutcome(None, None, None, np.zeros((690, 3)), {"yaw": 0.0}, fit.score, fit.coverage, fit.reach)

    rng = np.random.default_rng(1)
    dressed = [scan + normals[near] * (thickness + rng.normal(0, 0.004, (len(scan), 1)))  # wrinkled, 4 mm
               for thickness in (0.025, 0.035)]  # a shirt's thickness everywhere, 2.5 and 3.5 cm off the skin
    centre = scan.mean(0)
    turned = (scan - centre) @ yaw_matrix(0.8).T + centre  # the person turned 46 degrees from the body
    assert not misses_scan(outcome_on(scan), opts)
    for points in dressed:
        out = outcome_on(points)
        assert out.coverage < opts.retry_coverage, out  # the 2 cm test alone would retry these
        assert not misses_scan(out, opts), out
    wrong = outcome_on(turned)
    assert misses_scan(wrong, opts) and wrong.reach < 0.9, wrong


def test_each_tilt_stands_its_axis_up_and_is_a_rotation():
    from model.orientation import TILT_AXES

    axes = {"upright": [0, 1, 0], "x_up": [1, 0, 0], "minus_x_up": [-1, 0, 0], "z_up": [0, 0, 1],
            "minus_z_up": [0, 0, -1]}
    assert set(axes) == set(TILTS) == set(TILT_AXES)
    for name, axis in axes.items():
        rot = orientation_matrix(0.0, name)
        np.testing.assert_allclose(rot @ np.array(axis, float), [0, 1, 0], atol=1e-12, err_msg=name)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(rot), 1.0)
    # the yaw comes after the tilt: it turns about the scan's new up axis and leaves it up
    rot = orientation_matrix(0.7, "z_up")
    np.testing.assert_allclose(rot @ np.array([0, 0, 1.0]), [0, 1, 0], atol=1e-12)
    # the smallest such turn: the horizontal axis across the one stood up stays where it was
    np.testing.assert_allclose(orientation_matrix(0.0, "x_up") @ np.array([0, 0, 1.0]), [0, 0, 1], atol=1e-12)


def _lying_body(engine) -> tuple[np.ndarray, np.ndarray]:
    """A body lying on its back, head towards -Z, legs apart: its (V, 3) vertices and an 8,000-point scan."""
    pose = torch.zeros(1, 69)
    pose[0, 0:3], pose[0, 3:6] = torch.tensor([-0.5, 0.0, 0.2]), torch.tensor([0.4, 0.0, -0.2])
    orient = [-np.pi / 2, 0.0, 0.0]
    truth = BodyParams(betas=torch.zeros(1, 10), body_pose=pose, global_orient=torch.tensor([orient]),
                       transl=torch.tensor([[0.1, 0.0, -0.2]]), scale=torch.ones(1, 1))
    verts = body_vertices(engine, truth)
    body = SyntheticBody(np.zeros(10), pose[0].numpy(), np.array(orient), verts, engine.body_model.faces)
    return verts, make_scan(body, ScanOptions(num_points=8000, noise=0.002), np.random.default_rng(6)).points


def test_the_tilted_orientation_whose_fitted_body_lies_on_the_scan_ranks_first_and_its_fit_is_reused(engine):
    from model.pipeline import stage_estimate, stage_rank_by_fit

    verts, points = _lying_body(engine)
    pts, norm = normalize(points)
    work = norm.normalized_to_metres(pts)
    opts = RegistrationOptions(arm_restarts=False, limb_search=False, part_refine_iters=0, chamfer_iters=10)
    # head down (z_up) and head up (minus_z_up, the body's own way up), the wrong one first
    estimates = [stage_estimate(engine, pts, 0.0, opts, tilt) for tilt in ("z_up", "minus_z_up")]
    ranked = stage_rank_by_fit(engine, estimates, norm, work, "full")
    assert [est.tilt for _, est in ranked] == ["minus_z_up", "z_up"], [(s, e.tilt) for s, e in ranked]
    assert ranked[0][0] < 0.5 * ranked[1][0]
    fitted = body_vertices(engine, ranked[0][1].fit[0])
    assert np.linalg.norm(fitted - verts, axis=1).mean() < 0.08  # the fit alone, before any refinement
    outcome = stage_fit_and_refine(engine, [ranked[0][1]], norm, work, opts, {})
    assert outcome.fitted is ranked[0][1].fit[0]  # fitted once, not again


def test_a_retry_whose_coarse_pass_lies_worse_than_the_kept_one_stops_before_the_refinement(engine):
    from model.pipeline import gives_up_above, replaces, stage_estimate

    verts, points = _lying_body(engine)
    pts, norm = normalize(points)
    work = norm.normalized_to_metres(pts)
    opts = RegistrationOptions(arm_restarts=False, limb_search=False, part_refine_iters=0, chamfer_iters=10)
    right, wrong = (stage_estimate(engine, pts, 0.0, opts, tilt) for tilt in ("minus_z_up", "z_up"))
    kept = stage_fit_and_refine(engine, [right], norm, work, opts, {})
    assert np.isfinite(kept.coarse_score) and np.isfinite(kept.surface_distance)
    give_up = gives_up_above(kept, opts.retry_coarse_margin)
    assert opts.retry_coarse_margin == 0.1 and np.isclose(give_up, kept.coarse_score * 1.1)
    assert gives_up_above(kept, None) is None
    retry = stage_fit_and_refine(engine, [wrong], norm, work, opts, {}, give_up_above=give_up)
    assert retry.info.get("gave_up_after_coarse") and retry.coarse_score > give_up, (retry.coarse_score, give_up)
    assert retry.surface_distance == float("inf") and not replaces(retry, kept, opts.tilt_margin)
    # the right estimate, under the same threshold, passes it and is refined as without one
    again = stage_fit_and_refine(engine, [right], norm, work, opts, {}, give_up_above=give_up)
    assert not again.info.get("gave_up_after_coarse") and np.isclose(again.surface_distance, kept.surface_distance)


def test_where_a_retrys_yaw_gives_up_the_other_yaws_together_send_the_best_lying_one_on(engine):
    # ``retry_yaws``: the retry's first orientation lies far worse than the kept registration after its coarse
    # passes and stops there; the other orientations, estimated and coarse-passed together, send on the one
    # that lies best, which is refined under the same threshold (realval loose 12: its front ranked third)
    from model.pipeline import gives_up_above, stage_estimate

    verts, points = _lying_body(engine)
    pts, norm = normalize(points)
    work = norm.normalized_to_metres(pts)
    opts = RegistrationOptions(arm_restarts=False, limb_search=False, part_refine_iters=0, chamfer_iters=10)
    assert opts.retry_yaws == 3
    wrong, other, right = (stage_estimate(engine, pts, 0.0, opts, tilt) for tilt in ("z_up", "x_up", "minus_z_up"))
    kept = stage_fit_and_refine(engine, [right], norm, work, opts, {})
    give_up = gives_up_above(kept, 0.02)  # a kept registration as good as the right one: the wrong ones give up
    first = stage_fit_and_refine(engine, [wrong], norm, work, opts, {}, give_up_above=give_up)
    assert first.info.get("gave_up_after_coarse"), first.coarse_score
    found = stage_fit_and_refine(engine, [other, right], norm, work, opts, {}, give_up_above=give_up)
    assert found.info["tilt"] == "minus_z_up" and not found.info.get("gave_up_after_coarse"), found.info
    assert set(found.info["coarse_m_by_yaw"]) == {0.0}  # one yaw, two tilts here: a record per yaw
    error = np.linalg.norm(registered_vertices(engine, found.params, found.displacements) - verts, axis=1).mean()
    assert error < 0.05, error


def test_a_person_lying_down_is_registered_through_the_tilted_retry(engine):
    # A body lying on its back, scanned with +Y up: no turn about +Y stands it up for the network (realval
    # shape 32, a leap with the torso near horizontal, failed the same way). The upright orientations cover
    # little of the scan, so the retry lays the scan on its sides and keeps the tilt that fits.
    verts, points = _lying_body(engine)
    scan = Scan(points=points, faces=None, normals=None, file_type="ply")
    quick = dict(screen_yaws=4, max_retries=0, arm_restarts=False, limb_search=False, tilt_candidates=2)
    reg = register_scan(engine, scan, RegistrationOptions(**quick))
    error = np.linalg.norm(reg.vertices - verts, axis=1).mean()
    assert reg.metrics["tilt"] == "minus_z_up", reg.metrics.get("retries")
    assert error < 0.03, (error, reg.metrics.get("retries"))  # upright only (tilt_retry=False): 0.77 m


def test_the_best_start_of_each_family_is_refined_and_a_limb_search_start_only_when_it_lies_near_the_best():
    from model.pipeline import LIMB_MARGIN, starts_to_refine

    tried = [(0.030, "fit"), (0.025, "arms_at_rest"), (0.021, "arms_at_rest_free"), (0.024, "arms_out_free"),
             (0.022, "limb_search_fit_free")]
    assert [t[1] for t in starts_to_refine(tried)] == ["arms_at_rest", "arms_at_rest_free", "limb_search_fit_free"]
    worse = tried[:-1] + [(0.021 + LIMB_MARGIN + 0.001, "limb_search_fit_free"), (0.05, "limb_search_coarse_free")]
    assert [t[1] for t in starts_to_refine(worse)] == ["arms_at_rest", "arms_at_rest_free"]
    best = tried[:-1] + [(0.05, "limb_search_fit_free"), (0.015, "limb_search_coarse_free")]
    assert [t[1] for t in starts_to_refine(best)][-1] == "limb_search_coarse_free"


def test_a_box_against_the_foot_of_a_person_on_a_floor_is_found_after_the_first_fit_and_labelled_clutter(engine):
    # Before the fit, the floor is found and so are objects apart from the person, but a box touching the
    # foot joins the person's piece of scan (realval clutter shapes 25 and 39: the foot's leg went into the
    # box). The registered body leaves the box unexplained and it is solid, so it is taken out and the
    # person registered again.
    rng = np.random.default_rng(3)
    _, body = _a_pose_body(engine)
    person = make_scan(body, ScanOptions(num_points=6000, noise=0.002), rng).points.astype(np.float64)
    lo = person.min(0)
    foot = person[person[:, 1] < lo[1] + 0.05]
    g = rng.uniform(-1, 1, (3000, 2))
    floor = np.stack([g[:, 0] + lo[0] + 0.3, np.full(3000, lo[1] - 0.01), g[:, 1] + lo[2] + 0.3], 1)
    side = 0.35
    box = rng.uniform(0, side, (1500, 3))
    box[np.arange(1500), rng.integers(3, size=1500)] = rng.choice([0.0, side], 1500)  # on its faces
    box += [foot[:, 0].max() - 0.02, lo[1], foot[:, 2].mean() - side / 2]
    pts = np.concatenate([person, floor, box])
    quick = dict(screen_yaws=4, max_retries=0, tilt_retry=False, limb_search=False)
    reg = register_scan(engine, Scan(points=pts, faces=None, normals=None, file_type="ply"),
                        RegistrationOptions(**quick))
    labels = reg.correspondences.scan_to_template
    n = len(person)
    assert reg.metrics["objects_removed_fraction"] > 0.5 * len(box) / len(pts), reg.metrics
    # the box, less what touches the foot (within 2 cm of the body: ~11% here); without the object pass 60%
    assert (labels[n + len(floor):] < 0).mean() > 0.8
    assert (labels[n:n + len(floor)] < 0).mean() > 0.95 and (labels[:n] < 0).mean() < 0.02
    assert np.linalg.norm(reg.vertices - body.vertices, axis=1).mean() < 0.04


def test_a_person_lying_between_the_named_tilts_is_stood_up_along_the_scans_principal_axis(engine):
    # The same body lying on its back, turned 45 degrees about +Y: its head points between two horizontal
    # axes, so every named tilt gives the network a body leaning 45 degrees (it was trained within ~7 of
    # upright; realval partial 32, a leap, lies so). The tilted retry also stands the scan's longest axis up,
    # both ways, and the fitted bodies choose (named tilts only: the body registered upside down, 91 cm).
    verts, points = _lying_body(engine)
    turn = yaw_matrix(np.pi / 4)
    verts, points = verts @ turn.T, points @ turn.T
    scan = Scan(points=points, faces=None, normals=None, file_type="ply")
    quick = dict(screen_yaws=4, max_retries=0, arm_restarts=False, limb_search=False, tilt_candidates=2,
                 polish_rounds=0)
    reg = register_scan(engine, scan, RegistrationOptions(**quick))
    error = np.linalg.norm(reg.vertices - verts, axis=1).mean()
    assert reg.metrics["tilt"].startswith("up("), (reg.metrics["tilt"], reg.metrics.get("retries"))
    assert error < 0.03, (error, reg.metrics.get("retries"))
    stood = scan_up(orientation_matrix(0.0, reg.metrics["tilt"]))
    head = turn @ np.array([0.0, 0.0, -1.0])  # the lying body's head direction (-Z), turned with it
    assert stood @ head > np.cos(np.radians(15))


def test_principal_tilts_stand_the_longest_axis_up_both_ways_unless_a_named_tilt_does():
    rng = np.random.default_rng(0)
    along = rng.normal(size=(3000, 3)) * [0.1, 0.15, 0.8]  # longest along Z: z_up / minus_z_up stand it up
    assert principal_tilts(along) == []
    axis = np.array([1.0, 0.3, -1.0]) / np.linalg.norm([1.0, 0.3, -1.0])
    turn = upright_turn(axis).T  # takes +Y onto the axis
    diagonal = (rng.normal(size=(3000, 3)) * [0.1, 0.8, 0.15]) @ turn.T + [0.2, 0.0, 0.1]
    tilts = principal_tilts(diagonal)
    assert len(tilts) == 2
    ups = [scan_up(orientation_matrix(0.3, t)) for t in tilts]
    assert abs(ups[0] @ axis) > 0.99 and ups[0] @ ups[1] < -0.999
    # a single view's: only the way whose head end points up the scan (the axis has +0.3 in Y)
    (upward,) = principal_tilts(diagonal, upward_only=True)
    assert scan_up(orientation_matrix(0.0, upward)) @ axis > 0.99
    (upward,) = principal_tilts(diagonal * [1, -1, 1], upward_only=True)  # the same body the other way up
    assert scan_up(orientation_matrix(0.0, upward))[1] > 0
    for t in tilts:  # each a rotation that takes its direction onto +Y
        rot = orientation_matrix(0.0, t)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(rot @ scan_up(rot), [0, 1, 0], atol=1e-9)
    assert tilt_towards([0.0, -2.0, 0.0]) == "up(0.0000,-1.0000,0.0000)"  # unit, and no "-0.0000"
    np.testing.assert_allclose(orientation_matrix(0.0, tilt_towards([1.0, 0.0, 0.0])), TILTS["x_up"], atol=1e-12)
    with pytest.raises(ValueError, match="unknown tilt"):
        orientation_matrix(0.0, "sideways")


def test_righting_stands_a_leaning_spine_up_and_leaves_an_upright_one_alone(engine):
    from model.pipeline import FitOutcome, righted_tilt

    def outcome(lean: float, tilt: str = "upright") -> FitOutcome:
        params = BodyParams(betas=torch.zeros(1, 10), body_pose=torch.zeros(1, 69),
                            global_orient=torch.tensor([[0.0, 0.0, lean]]), transl=torch.zeros(1, 3),
                            scale=torch.ones(1, 1))
        return FitOutcome(params, params, None, np.zeros((690, 3)), {"yaw": 0.3, "tilt": tilt})

    assert righted_tilt(engine, outcome(0.1), min_angle=0.26) is None  # leaning 6 degrees: as it was estimated
    tilt = righted_tilt(engine, outcome(0.7), min_angle=0.26)  # leaning 40 degrees towards -X
    stood = scan_up(orientation_matrix(0.0, tilt))
    assert np.degrees(np.arccos(stood @ [-np.sin(0.7), np.cos(0.7), 0.0])) < 5.0, tilt
    # against the direction its estimate stood up, not against +Y: lying along +X, estimated with x_up
    lying = outcome(-np.pi / 2, "x_up")
    assert righted_tilt(engine, lying, min_angle=0.26) is None
    assert righted_tilt(engine, lying, min_angle=np.pi) is None  # pi: never
