"""Agent prediction head: targets from the metric record's 10 Hz boxes, the matched loss, its ADE."""

from __future__ import annotations

import torch

from lady.data.schema import NUM_AGENTS
from lady.model.prediction import PREDICTION_STEPS, AgentPredictionHead, prediction_loss, prediction_targets

from .conftest import build_micro, make_batch, moving_objects


def test_targets_are_the_matched_objects_future_displacement():
    batch = make_batch(b=2, t=1)
    states, labels = batch["agent_states"], batch["agent_labels"]
    metric = moving_objects(states, labels)
    # Shuffle the metric slots: matching is by position, not by slot.
    perm = torch.randperm(64, generator=torch.Generator().manual_seed(0))
    metric = {k: v[:, perm] for k, v in metric.items()}
    target, valid = prediction_targets(states, labels, metric)
    assert target.shape == (2, NUM_AGENTS, 8, 2) and valid.shape == (2, NUM_AGENTS, 8)
    assert torch.equal(valid, labels[..., None].expand(-1, -1, 8))
    expected_dx = 5.0 * torch.tensor(PREDICTION_STEPS, dtype=torch.float32) * 0.1  # 2.5 m ... 20 m
    assert torch.allclose(target[labels][..., 0], expected_dx.expand(int(labels.sum()), -1), atol=1e-4)
    assert torch.allclose(target[labels][..., 1], torch.zeros(()), atol=1e-5)


def test_unmatched_and_vanished_agents_are_not_supervised():
    states, labels = torch.zeros(1, NUM_AGENTS, 5), torch.zeros(1, NUM_AGENTS, dtype=torch.bool)
    states[0, :3, :2] = torch.tensor([[10.0, 0.0], [0.0, 8.0], [-6.0, -4.0]])
    labels[0, :3] = True
    metric = moving_objects(states, labels)
    metric["objects"][0, 1, :, :2] += 5.0  # agent 1 has no metric object within 1 m
    metric["objects_valid"][0, 2, 21:] = False  # agent 2 leaves the record after 2 s
    _, valid = prediction_targets(states, labels, metric)
    assert valid[0, 0].all()
    assert not valid[0, 1].any()
    assert valid[0, 2, :4].all() and not valid[0, 2, 4:].any()  # steps 0.5 .. 2 s kept
    assert not valid[0, 3:].any()


def test_loss_is_zero_for_the_exact_future_and_ade_is_the_mean_distance():
    target = torch.zeros(1, 3, 8, 2)
    target[..., 0] = torch.arange(1, 9).float()
    valid = torch.ones(1, 3, 8, dtype=torch.bool)
    perm = torch.tensor([[2, 0, 1]])  # prediction perm[i] detects GT slot i
    future = torch.zeros(1, 3, 8, 2)
    future[0, perm[0]] = target[0]
    l1, ade = prediction_loss(future, perm, target, valid)
    assert float(l1) == 0.0 and float(ade) == 0.0
    future[0, 2, :, 1] += 3.0  # GT slot 0's prediction is 3 m off laterally at every step
    valid[0, 2] = False  # and slot 2 is not supervised
    l1, ade = prediction_loss(future, perm, target, valid)
    assert abs(float(l1) - 3.0 * 8 / 16) < 1e-6 and abs(float(ade) - 3.0 * 8 / 16) < 1e-6


def test_head_starts_at_a_standing_agent():
    head = AgentPredictionHead(16, 32)
    assert torch.equal(head(torch.randn(2, 5, 16)), torch.zeros(2, 5, 8, 2))


def test_model_loss_has_prediction_terms_that_reach_the_temporal_fusion():
    torch.manual_seed(0)
    model = build_micro("gla", "lica", fused_dropout=0.0, status_dropout=0.0)
    batch = make_batch(b=2, t=2)
    batch["metric"] = moving_objects(batch["agent_states"], batch["agent_labels"])
    out, _ = model(batch, generator=torch.Generator().manual_seed(0))
    assert out["agent_future"].shape == (2, NUM_AGENTS, 8, 2)
    losses = model.loss(out, batch)
    assert float(losses["agent_prediction"]) > 0 and float(losses["agent_ade"]) > 0
    model.zero_grad(set_to_none=True)
    losses["agent_prediction"].backward()
    grads = {n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    # The zero-initialised last layer gets a gradient first; the rest follows after one step.
    assert any(n.startswith("prediction_head.net.4") for n in grads)
    assert not any(n.startswith(("decoder", "bev_head", "agent_head")) for n in grads)


def test_a_few_steps_fit_the_future_and_reach_the_encoder():
    torch.manual_seed(0)
    model = build_micro("gla", "lica", fused_dropout=0.0, status_dropout=0.0)
    batch = make_batch(b=2, t=2)
    batch["metric"] = moving_objects(batch["agent_states"], batch["agent_labels"])

    def reached(m):
        assert m.encoder.fusions[0].parameters().__next__().grad is not None

    first, last = _fit(model, batch, "agent_prediction", 30, reached)
    assert last < 0.3 * first


def _fit(model, batch, term: str, steps: int, after_second_backward) -> tuple[float, float]:
    """Adam steps on the loss term ``term`` alone; the first and the last loss. ``after_second_backward``
    (model) runs once, after the second step's backward pass."""
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for step in range(steps):
        out, _ = model(batch, generator=torch.Generator().manual_seed(step))
        loss = model.loss(out, batch)[term]
        losses.append(float(loss))
        opt.zero_grad()
        loss.backward()
        if step == 1:
            after_second_backward(model)
        opt.step()
    return losses[0], losses[-1]


def test_motion_targets_paint_each_box_with_its_velocity():
    from lady.model.prediction import motion_targets

    objects = torch.zeros(1, 64, 50, 5)
    valid = torch.zeros(1, 64, 50, dtype=torch.bool)
    t = torch.arange(50).float() * 0.1
    # A 4 x 2 m car at x = 10, y = -4 heading +y at 6 m/s, and a walker standing at x = 20, y = 5.
    objects[0, 0, :, 0], objects[0, 0, :, 1] = 10.0, -4.0 + 6.0 * t
    objects[0, 0, :, 2:] = torch.tensor([torch.pi / 2, 4.0, 2.0])
    objects[0, 1, :, :2] = torch.tensor([20.0, 5.0])
    objects[0, 1, :, 3:] = 1.0
    valid[0, :2] = True
    objects[0, 2] = objects[0, 0]  # a third box at the car's place that is gone 0.5 s later: not painted
    valid[0, 2, :3] = True
    target, occupied = motion_targets({"objects": objects, "objects_valid": valid}, (32, 64), 1.0)
    assert target.shape == (1, 2, 32, 64) and occupied.shape == (1, 32, 64)
    rows, cols = torch.nonzero(occupied[0], as_tuple=True)
    car = rows < 15
    # pixel centres (r + 0.5, c + 0.5 - 32): the car covers x 9..11 (rows 9, 10), y -6..-2 (cols 26..29)
    assert set(rows[car].tolist()) == {9, 10} and set(cols[car].tolist()) == {26, 27, 28, 29}
    assert set(rows[~car].tolist()) == {19, 20} and set(cols[~car].tolist()) == {36, 37}
    assert torch.allclose(target[0, :, 9, 27], torch.tensor([0.0, 6.0]), atol=1e-4)
    assert torch.equal(target[0, :, 20, 36], torch.zeros(2))
    assert torch.equal(target[0][:, ~occupied[0]], torch.zeros(2, int((~occupied[0]).sum())))
    # relative to an ego driving at 5 m/s along x: the car moves back and across, the walker back
    ego = torch.tensor([[5.0, 0.0]])
    rel, same = motion_targets({"objects": objects, "objects_valid": valid}, (32, 64), 1.0, ego)
    assert torch.equal(same, occupied)
    assert torch.allclose(rel[0, :, 9, 27], torch.tensor([-5.0, 6.0]), atol=1e-4)
    assert torch.allclose(rel[0, :, 20, 36], torch.tensor([-5.0, 0.0]))
    assert torch.equal(rel[0][:, ~occupied[0]], torch.zeros(2, int((~occupied[0]).sum())))


def test_motion_head_is_built_only_when_trained_and_starts_at_standing_agents():
    from lady.model.prediction import motion_loss

    plain = build_micro("gla", "lica")
    assert plain.motion_head is None
    batch = make_batch(b=2, t=2)
    batch["metric"] = moving_objects(batch["agent_states"], batch["agent_labels"], speed=5.0)
    out, _ = plain(batch, generator=torch.Generator().manual_seed(0))
    assert "bev_motion" not in out and "bev_motion" not in plain.loss(out, batch)
    torch.manual_seed(0)
    model = build_micro(
        "gla", "lica", loss_weights={"bev_motion": 2.0}, fused_dropout=0.0, status_dropout=0.0
    )
    out, _ = model(batch, generator=torch.Generator().manual_seed(0))
    assert out["bev_motion"].shape == (2, 2, *model.bev_hw)
    losses = model.loss(out, batch)
    assert float(losses["bev_motion_standing"]) > 0
    # zero-initialised: the head starts as the standing predictor, which the loss is read against
    assert torch.allclose(losses["bev_motion"], losses["bev_motion_standing"])
    without = {**model.loss_weights, "bev_motion": 0.0}
    model.loss_weights, weighted = without, model.loss_weights
    assert torch.allclose(losses["loss"] - model.loss(out, batch)["loss"], 2.0 * losses["bev_motion"])
    model.loss_weights = weighted
    model.bev_motion_relative = True  # the target then subtracts the current frame's status velocity
    batch["status"][:, -1, 4:6] = torch.tensor([3.0, 0.0])
    relative = model.loss(out, batch)
    assert not torch.allclose(relative["bev_motion"], losses["bev_motion"])
    pred = torch.zeros_like(out["bev_motion"])
    target = torch.ones_like(pred)
    occupied = torch.zeros(2, *model.bev_hw, dtype=torch.bool)
    occupied[0, :2, :3] = True
    l1, standing = motion_loss(pred + 0.5, target, occupied)
    assert abs(float(l1) - 1.0) < 1e-6 and abs(float(standing) - 2.0) < 1e-6


def test_a_few_motion_steps_reach_the_temporal_fusion():
    torch.manual_seed(0)
    model = build_micro(
        "gla", "lica", loss_weights={"bev_motion": 1.0}, fused_dropout=0.0, status_dropout=0.0
    )
    batch = make_batch(b=2, t=2)
    batch["metric"] = moving_objects(batch["agent_states"], batch["agent_labels"], speed=5.0)

    def reached(m):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.encoder.fusions.parameters())

    first, last = _fit(model, batch, "bev_motion", 25, reached)
    assert last < 0.5 * first
