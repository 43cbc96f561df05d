import json

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.network import LVD16, NetworkConfig, clamp_offsets, distance_grid
from model.checkpoint import load_training_state
from model.train import (batch_tensors, ema_update, export_checkpoint, make_bodies, make_example, offset_loss,
                         train)

SMALL = NetworkConfig(grid=16, stages=(8, 16), trunk=32, head=16)


def test_distance_grid_channels(rng):
    pts = rng.uniform(-0.4, 0.4, (500, 3))
    g = distance_grid(pts, SMALL)
    assert g.shape == (SMALL.in_channels, 16, 16, 16)
    assert (g[0] >= 0).all() and g[1:4].max() <= 1.0 + 1e-6
    assert np.allclose(np.linalg.norm(g[4:7], axis=0), 1.0, atol=1e-3)


def test_heads_own_their_segments(template):
    net = LVD16(SMALL, template.segments)
    x = torch.zeros(1, net.heads.trunk.in_features, requires_grad=True)
    out = net.heads(x)
    assert out.shape == (1, 690, 3)
    # the offsets of segment 3 depend on head 3's weights only
    seg = torch.as_tensor(template.segments == 3)
    out[0, seg].sum().backward()
    grads = net.heads.w2.grad.abs().sum(dim=(1, 2))
    assert grads[3] > 0 and float(grads.sum() - grads[3]) == 0.0


def test_clamped_offsets():
    v = torch.tensor([[3.0, 4.0, 0.0], [0.01, 0.0, 0.0]])
    c = clamp_offsets(v, 1.0)
    assert torch.allclose(c[0].norm(), torch.tensor(1.0)) and torch.allclose(c[1], v[1])


def test_training_lowers_the_loss_on_a_fixed_batch(body_model, template, rng):
    torch.manual_seed(0)
    net = LVD16(SMALL, template.segments)
    examples = [make_example(b, template, SMALL, rng, num_queries=200) for b in make_bodies(body_model, 2, rng)]
    batch = batch_tensors(examples, "cpu")
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = offset_loss(net, *batch).item()
    for _ in range(40):
        loss = offset_loss(net, *batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.7 * first


def test_train_command_is_resumable_and_exports_a_loadable_checkpoint(tmp_path, body_model):
    out = tmp_path / "run"
    s1 = train(out, steps=2, batch=1, cfg=SMALL, num_queries=100, log_every=1, save_every=1, device="cpu")
    assert s1["steps"] == 2
    s2 = train(out, steps=4, batch=1, cfg=SMALL, num_queries=100, log_every=1, save_every=1, device="cpu")
    assert s2["steps"] == 4  # resumed at step 2, not restarted
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    ckpt = load_checkpoint(out / "lvd16.pt", body_model=body_model)
    assert ckpt.network.cfg.grid == 16 and ckpt.meta["steps"] == 4 and ckpt.id.startswith("lvd16-")


def test_a_new_run_can_start_from_a_shipped_checkpoint(tmp_path, body_model):
    first = tmp_path / "first"
    train(first, steps=1, batch=1, cfg=SMALL, num_queries=100, device="cpu")
    start = load_checkpoint(first / "lvd16.pt", body_model=body_model)
    out = tmp_path / "second"
    summary = train(out, steps=1, batch=1, num_queries=100, device="cpu", init=first / "lvd16.pt", lr=0.0)
    assert summary["init_from"] == start.id and summary["init_steps"] == 1
    resumed = load_checkpoint(out / "lvd16.pt", body_model=body_model)
    assert resumed.network.cfg == start.network.cfg  # the configuration comes with the weights
    # lr 0: Adam moves nothing, so the new run holds exactly the weights it started from
    for k, v in start.network.state_dict().items():
        assert torch.equal(v, resumed.network.state_dict()[k]), k


def test_ema_update_is_the_weighted_average_and_copies_integer_buffers():
    net = torch.nn.BatchNorm1d(3)
    average = {k: v.clone() for k, v in net.state_dict().items()}
    with torch.no_grad():
        net.weight.fill_(3.0)
        net.num_batches_tracked.fill_(7)
    ema_update(average, net, 0.75)
    assert torch.allclose(average["weight"], torch.full((3,), 0.75 * 1.0 + 0.25 * 3.0))
    assert int(average["num_batches_tracked"]) == 7


def test_an_ema_run_exports_the_average_between_its_start_and_its_last_weights(tmp_path, body_model):
    first = tmp_path / "first"
    train(first, steps=1, batch=1, cfg=SMALL, num_queries=100, device="cpu")
    start = load_checkpoint(first / "lvd16.pt", body_model=body_model).network.state_dict()
    out = tmp_path / "ema"
    summary = train(out, steps=3, batch=1, num_queries=100, device="cpu", init=first / "lvd16.pt", lr=1e-2,
                    ema=0.5, save_every=1)
    assert summary["ema"] == 0.5
    last = load_training_state(out / "last.pt")["net"]
    exported = load_checkpoint(out / "lvd16.pt", body_model=body_model).network.state_dict()
    moved = [k for k, v in start.items() if v.is_floating_point() and not torch.equal(v, last[k])]
    assert moved  # training changed the weights
    for k in moved:  # the export is neither the start nor the last step, but lies between them
        assert not torch.equal(exported[k], last[k]) and not torch.equal(exported[k], start[k]), k
    # export_checkpoint from the saved state writes the same average
    export_checkpoint(out, tmp_path / "again.pt", body_model=body_model)
    again = load_checkpoint(tmp_path / "again.pt", body_model=body_model).network.state_dict()
    assert all(torch.equal(again[k], exported[k]) for k in exported)
