import math

import numpy as np
import pytest

from lady.sim.controller import EgoState, KinematicBicycle, TrajectoryTracker, ego_to_world, world_to_ego


def _arc_plan(ego: EgoState, radius: float, speed: float) -> np.ndarray:
    """Ego-frame poses on a left circle of ``radius`` around (0, radius), ``speed`` m/s, 0.5 s apart."""
    a0 = math.atan2(ego.x, radius - ego.y)
    a = a0 + speed * 0.5 * np.arange(1, 9) / radius
    world = np.stack([radius * np.sin(a), radius - radius * np.cos(a), a], -1)
    local = world_to_ego(world, ego)
    return np.concatenate([local, (a - ego.heading)[:, None]], -1)


def test_frames_round_trip():
    ego = EgoState(3.0, -2.0, 0.7, 5.0)
    poses = np.array([[1.0, 2.0, 0.1], [-4.0, 0.5, -0.3]])
    back = world_to_ego(ego_to_world(poses, ego), ego)
    np.testing.assert_allclose(back, poses[:, :2], atol=1e-12)


def test_tracks_arc_at_plan_speed():
    bike, tracker = KinematicBicycle(), TrajectoryTracker()
    ego, radius, speed = EgoState(0.0, 0.0, 0.0, 5.0), 40.0, 8.0
    errors = []
    for tick in range(300):
        if tick % 5 == 0:  # 2 Hz plans, 10 Hz control
            tracker.set_plan(_arc_plan(ego, radius, speed), ego)
        ego = bike.step(ego, tracker.control(ego, 0.1), 0.1)
        errors.append(math.hypot(ego.x, ego.y - radius) - radius)
    assert np.abs(errors[100:]).max() < 0.1  # metres off the circle once settled
    assert ego.speed == pytest.approx(speed, abs=0.05)


def test_stops_on_a_stand_still_plan_and_stays():
    bike, tracker = KinematicBicycle(), TrajectoryTracker()
    ego = EgoState(0.0, 0.0, 0.0, 8.0)
    for tick in range(60):
        if tick % 5 == 0:
            tracker.set_plan(np.zeros((8, 3)), ego)
        ego = bike.step(ego, tracker.control(ego, 0.1), 0.1)
    assert ego.speed == 0.0
    assert 4.0 < ego.x < 8.0  # braked at the 8 m/s^2 limit: ~4 m stopping distance plus lag


def test_rejects_bad_plans_and_missing_plan():
    tracker = TrajectoryTracker()
    with pytest.raises(RuntimeError, match="set_plan"):
        tracker.control(EgoState(0, 0, 0, 0), 0.1)
    with pytest.raises(ValueError, match=r"\(8, 3\)"):
        tracker.set_plan(np.zeros((6, 3)), EgoState(0, 0, 0, 0))
    bad = np.zeros((8, 3))
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        tracker.set_plan(bad, EgoState(0, 0, 0, 0))
