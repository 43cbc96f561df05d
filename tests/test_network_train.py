import json

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.network import LVD16, NetworkConfig, clamp_offsets, distance_grid
from model.train import batch_tensors, make_bodies, make_example, offset_loss, train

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
