import numpy as np
import pytest

from lady.sim.metrics import BLOCKED, COMPLETED, PENALTIES
from lady.sim.planners import ConstantVelocityPlanner, ExpertPlanner, StandStillPlanner
from lady.sim.runner import RunConfig, drive_route

from .toy_world import ToyWorld


def test_expert_completes_route_with_full_score():
    outcome, trace = drive_route(ToyWorld(), ExpertPlanner())
    assert outcome.status == COMPLETED
    assert outcome.success
    assert outcome.driving_score == pytest.approx(100.0)
    assert outcome.infractions == []
    # Cruising beside traffic at the same speed is 100 % efficient, and smooth.
    assert outcome.efficiency == pytest.approx(100.0, abs=3.0)
    assert outcome.comfort == pytest.approx(100.0)
    assert trace.progress[-1] >= 0.99


def test_stand_still_gets_low_completion_and_efficiency():
    world = ToyWorld(ego_speed=0.0)
    outcome, _ = drive_route(world, StandStillPlanner(), config=RunConfig(blocked_s=5.0))
    assert outcome.status == BLOCKED
    assert outcome.completion < 1.0
    assert outcome.driving_score < 1.0
    assert not outcome.success
    assert outcome.efficiency is not None and outcome.efficiency < 5.0
    assert outcome.frames == 50  # blocked after exactly 5 s at 10 Hz


def test_injected_collision_applies_static_penalty_once():
    # Constant velocity drives straight through a box in its lane; the expert stops before it.
    world = ToyWorld(obstacle_x=60.0, traffic_speed=None)
    outcome, _ = drive_route(world, ConstantVelocityPlanner())
    kinds = [inf.kind for inf in outcome.infractions]
    assert kinds == ["collision_static"]
    assert outcome.status == COMPLETED
    assert outcome.penalty == pytest.approx(PENALTIES["collision_static"])
    assert outcome.driving_score == pytest.approx(65.0)
    assert not outcome.success

    expert, _ = drive_route(
        ToyWorld(obstacle_x=60.0, traffic_speed=None), ExpertPlanner(), config=RunConfig(blocked_s=3.0)
    )
    assert expert.infractions == []
    assert expert.status == BLOCKED  # the lane stays blocked, as in Bench2Drive
    assert 40.0 < expert.completion < 50.0


def test_red_light_counted_once_and_expert_waits():
    cv, _ = drive_route(
        ToyWorld(light_x=50.0, green_at_s=20.0, traffic_speed=None), ConstantVelocityPlanner()
    )
    assert [i.kind for i in cv.infractions] == ["red_light"]
    assert cv.driving_score == pytest.approx(70.0)

    expert, trace = drive_route(ToyWorld(light_x=50.0, green_at_s=12.0, traffic_speed=None), ExpertPlanner())
    assert expert.success and expert.driving_score == pytest.approx(100.0)
    assert min(trace.speed) < 0.1  # it did stop at the light


def test_record_keeps_boxes_and_plans_per_tick():
    outcome, trace = drive_route(ToyWorld(length=30.0), ExpertPlanner(), config=RunConfig(record=True))
    assert len(trace.boxes) == len(trace.plans) == outcome.frames
    assert trace.plans[0].shape == (9, 3)
    assert trace.centerline is not None and trace.centerline.shape[1] == 2
    assert np.all(np.diff(trace.progress) >= 0)


def test_constant_velocity_in_the_loop_is_the_open_loop_baseline():
    import numpy as np
    import torch

    from lady.metrics.baselines import ConstantVelocityPlanner as OpenLoop

    status = torch.tensor([0, 1, 0, 0, 3.0, 4.0, 0.5, 0.0], dtype=torch.float64)  # |v| = 5 m/s
    plan = ConstantVelocityPlanner().plan({"status_feature": status}, None)
    assert plan.dtype == np.float64 and plan.shape == (8, 3)
    np.testing.assert_allclose(plan, OpenLoop()(status[None])[0].numpy())
    np.testing.assert_allclose(plan[:, 0], 5.0 * 0.5 * np.arange(1, 9))  # straight ahead at |v|
    assert not plan[:, 1:].any()
