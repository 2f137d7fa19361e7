import math

import torch

from lady.metrics.tracker import bicycle_rollout, interpolate_poses, interpolate_states


def _arc(speed=8.0, yaw_rate=0.2):
    """(1, 1, 8, 3) poses on a circle driven at constant speed and yaw rate."""
    t = torch.arange(1, 9) * 0.5
    r = speed / yaw_rate
    h = yaw_rate * t
    return torch.stack([r * torch.sin(h), r * (1 - torch.cos(h)), h], -1)[None, None]


def test_interpolation_prepends_origin_and_hits_the_knots():
    plan = _arc()
    poses = interpolate_poses(plan)  # (1, 1, 41, 3)
    assert poses.shape == (1, 1, 41, 3)
    assert torch.count_nonzero(poses[0, 0, 0]) == 0
    assert torch.allclose(poses[0, 0, 5::5], plan[0, 0])
    assert torch.allclose(poses[0, 0, 2], 0.4 * plan[0, 0, 0])  # linear between the origin and t = 0.5


def test_heading_interpolates_across_the_wrap():
    plan = torch.zeros(1, 1, 8, 3)
    plan[..., 2] = torch.tensor([3.0, -3.0, 3.0, -3.0, 3.0, -3.0, 3.0, -3.0])  # oscillates across +-pi
    h = interpolate_poses(plan)[0, 0, 5:, 2]
    assert torch.diff(h).abs().max() < 0.1  # unwrapped, never swings through zero


def test_finite_difference_dynamics_of_a_constant_turn():
    states = interpolate_states(_arc(8.0, 0.2), torch.tensor([[8.0, 0.0, 0.0, 0.0]]))
    assert torch.allclose(states.speed[0, 0, 1:], torch.full((40,), 8.0), atol=0.02)  # chord ~ arc
    assert torch.allclose(states.a_lat[0, 0, 1:], torch.full((40,), 1.6), atol=0.02)  # v * yaw rate
    assert states.a_lon[0, 0, 1:].abs().max() < 0.1  # ripple: the heading turns within each chord


def test_bicycle_tracks_a_curve_and_keeps_speed():
    plan = _arc(8.0, 0.2)
    states = bicycle_rollout(plan, torch.tensor([[8.0, 0.0, 0.0, 0.0]]))
    ref = interpolate_poses(plan)[0, 0]
    err = torch.hypot(states.x[0, 0] - ref[:, 0], states.y[0, 0] - ref[:, 1])
    assert err.max() < 0.6  # pure pursuit cuts the curve slightly
    assert (states.speed[0, 0] - 8.0).abs().max() < 0.3
    assert abs(float(states.heading[0, 0, -1]) - 0.8) < 0.1


def test_bicycle_stops_and_never_reverses():
    plan = torch.zeros(2, 3, 8, 3)  # standing still from 5 m/s: has to brake
    states = bicycle_rollout(plan, torch.tensor([[5.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))
    assert states.speed.min() >= 0
    assert float(states.speed[1].abs().max()) == 0.0
    assert float(states.speed[0, :, -1].max()) < 0.3
    assert math.isfinite(float(states.x.sum()))


def test_interpolation_matrix_cached_in_inference_mode_serves_autograd():
    from lady.metrics import tracker

    tracker._interp_matrix.cache_clear()
    traj = torch.randn(2, 3, 8, 3, dtype=torch.float64)
    with torch.inference_mode():
        tracker.interpolate_poses(traj)
    leaf = traj.clone().requires_grad_(True)
    tracker.interpolate_poses(leaf).sum().backward()
    assert leaf.grad is not None and torch.isfinite(leaf.grad).all()


def test_lqr_tracks_a_curve_and_keeps_speed():
    """tracker="lqr" on a constant turn at the measured speed: stays on the arc, holds the speed."""
    from lady.metrics.lqr import lqr_rollout

    plan = _arc(8.0, 0.2)
    # the steering angle of the measured yaw rate: a_y = v * yaw rate
    states = lqr_rollout(plan, torch.tensor([[8.0, 0.0, 0.0, 1.6]]))
    ref = interpolate_poses(plan)[0, 0]
    err = torch.hypot(states.x[0, 0] - ref[:, 0], states.y[0, 0] - ref[:, 1])
    assert states.x.shape == (1, 1, 41)
    assert err.max() < 0.15
    assert torch.allclose(states.speed[0, 0], torch.full((41,), 8.0), atol=0.1)
    assert torch.count_nonzero(states.a_lat[0, 0, 1:]) == 0  # NAVSIM's model reports no lateral accel


def test_lqr_stops_for_a_standstill_plan_and_batches_independently():
    from lady.metrics.lqr import lqr_rollout

    plan = torch.cat([torch.zeros(1, 1, 8, 3), _arc(8.0, 0.2)], dim=1)  # (1, 2, 8, 3)
    dyn = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
    both = lqr_rollout(plan, dyn)
    alone = lqr_rollout(plan[:, 1:], dyn)
    assert both.x[0, 0].abs().max() < 1e-6 and both.speed[0, 0].abs().max() < 1e-6  # stopping controller
    assert torch.allclose(both.x[0, 1], alone.x[0, 0]) and torch.allclose(
        both.heading[0, 1], alone.heading[0, 0]
    )
    assert both.x[0, 1, -1] > 10.0  # accelerates towards the plan from standstill
