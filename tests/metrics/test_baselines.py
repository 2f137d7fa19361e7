import pytest
import torch

from lady.metrics.baselines import ConstantVelocityPlanner, EgoStatusMLP
from lady.metrics.pdm import PDMScorer


def _status(vx, vy=0.0):
    return torch.tensor([[0.0, 1.0, 0.0, 0.0, vx, vy, 0.0, 0.0]])


def test_constant_velocity_drives_straight_at_current_speed():
    plan = ConstantVelocityPlanner()(_status(3.0, 4.0))  # |v| = 5 m/s
    assert plan.shape == (1, 8, 3)
    assert torch.allclose(plan[0, :, 0], torch.arange(1, 9) * 2.5)
    assert torch.count_nonzero(plan[..., 1:]) == 0


def test_constant_velocity_scores_one_on_an_empty_road(road):
    plan = ConstantVelocityPlanner()(_status(5.0))
    out = PDMScorer()(plan[:, None], road.batch(speed=5.0, expert_progress=20.0))
    assert float(out["pdms"]) == pytest.approx(1.0)


def test_ego_status_mlp_fits_a_speed_rule():
    g = torch.Generator().manual_seed(0)
    speed = torch.rand(128, generator=g) * 10
    status = torch.zeros(128, 8)
    status[:, 1] = 1
    status[:, 4] = speed
    target = ConstantVelocityPlanner()(status)  # learn constant velocity from status
    mlp = EgoStatusMLP(hidden=32)
    history = mlp.fit(status, target, epochs=150, lr=1e-2, batch_size=128)
    assert history[-1] < 0.1 * history[0]
    with torch.no_grad():
        err = (mlp(status) - target).abs().mean()
    assert err < 0.3


def test_baselines_reject_history_shaped_status():
    with pytest.raises(ValueError, match=r"status\[:, -1\]"):
        ConstantVelocityPlanner()(torch.zeros(2, 4, 8))
    with pytest.raises(ValueError, match="trajectories"):
        EgoStatusMLP().fit(torch.zeros(4, 8), torch.zeros(4, 3, 3), epochs=1)
