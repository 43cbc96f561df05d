import numpy as np
import torch

from model.nficp import encode_scan, nficp_loss, nficp_refine, vertex_descent
from model.scan_io import normalize
from model.synthetic import ScanOptions, make_bodies, make_scan
from model.nficp import start_points


def _heldout_scan(body_model, seed=3):
    rng = np.random.default_rng(seed)
    body = make_bodies(body_model, 1, rng, split="eval")[0]
    scan = make_scan(body, ScanOptions(num_points=4000, noise=0.002), rng)
    pts, norm = normalize(scan.points)
    return body, pts, norm


def test_nficp_loss_is_the_smallest_squared_offset():
    offsets = torch.tensor([[[3.0, 0, 0], [0, 1.0, 0]], [[0, 0, 2.0], [0, 0, 4.0]]])
    assert torch.isclose(nficp_loss(offsets), torch.tensor((1.0 + 4.0) / 2))


def test_nficp_lowers_its_loss_and_leaves_the_pristine_weights_alone(engine, body_model):
    net = engine.checkpoint.network
    before = {k: v.clone() for k, v in net.state_dict().items()}
    _, pts, _ = _heldout_scan(body_model)
    result = nficp_refine(net, pts, steps=10, num_queries=300)
    assert result.losses[-1] < result.losses[0]
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert result.network is not net


def test_vertex_descent_brings_the_template_onto_the_scan(engine, body_model):
    body, pts, norm = _heldout_scan(body_model, seed=4)
    net, tpl = engine.checkpoint.network, engine.checkpoint.template
    start = start_points(tpl)
    feats = encode_scan(net, pts)
    result = vertex_descent(net, feats, start, steps=30)
    truth = norm.apply(body.vertices[tpl.indices])
    err_start = np.linalg.norm(start - truth, axis=1).mean()
    err_end = np.linalg.norm(result.points - truth, axis=1).mean()
    assert err_end < 0.5 * err_start
    assert result.residual < 0.02


def test_votes_from_the_scan_points_place_the_template_on_the_body(engine, body_model):
    from model.nficp import vote_template_points

    body, pts, norm = _heldout_scan(body_model, seed=5)
    net, tpl = engine.checkpoint.network, engine.checkpoint.template
    vote = vote_template_points(net, encode_scan(net, pts), pts, segments=tpl.segments)
    truth = norm.apply(body.vertices[tpl.indices])
    err = np.linalg.norm(vote.points - truth, axis=1)
    start_err = np.linalg.norm(start_points(tpl) - truth, axis=1).mean()
    assert np.median(err) < 0.25 * start_err  # about 5 cm on a 1.7 m body, from ~30 cm at the rest template
    assert vote.labels.shape == (len(pts),) and vote.confidence.shape == (len(tpl.indices),)
    assert ((vote.confidence >= 0) & (vote.confidence <= 1)).all()
    # the eq. 5 labels mostly name a template point of the right body part
    labelled = tpl.segments[vote.labels]
    true_seg = tpl.segments[np.argmin(np.linalg.norm(pts[:, None] - truth[None], axis=2), axis=1)]
    assert (labelled == true_seg).mean() > 0.6


def test_a_segment_no_scan_point_is_labelled_with_gets_no_confidence(engine, body_model):
    from model.nficp import vote_template_points

    _, pts, _ = _heldout_scan(body_model, seed=6)
    net, tpl = engine.checkpoint.network, engine.checkpoint.template
    feats = encode_scan(net, pts)
    free = vote_template_points(net, feats, pts, segments=tpl.segments)
    # template points that no scan point is labelled with, put in a segment of their own: no witnesses
    segs = tpl.segments.copy()
    lonely = np.setdiff1d(np.arange(len(segs)), free.labels)
    assert len(lonely) > 0
    segs[lonely] = segs.max() + 1
    voted = vote_template_points(net, feats, pts, segments=segs)
    assert (voted.confidence[lonely] == 0).all() and (free.confidence[lonely] > 0).any()
