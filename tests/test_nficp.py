import numpy as np
import torch

from model.nficp import encode_scan, nficp_loss, nficp_refine, vertex_descent
from model.scan_io import normalize
from model.synthetic import ScanOptions, make_bodies, make_scan
from model.train import start_points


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
