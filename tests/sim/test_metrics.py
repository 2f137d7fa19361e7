import numpy as np
import pytest

from lady.data.schema import ObjectType
from lady.sim.metrics import (
    BLOCKED,
    COMPLETED,
    Infraction,
    RouteOutcome,
    collision_kind,
    route_comfort,
    route_efficiency,
    summarize,
)


def test_penalties_multiply_and_outside_lane_scales():
    infs = [Infraction("collision_pedestrian", 3), Infraction("red_light", 9)]
    o = RouteOutcome(
        0, ("merging",), completion=80.0, status=COMPLETED, infractions=infs, outside_lane_pct=10.0
    )
    assert o.penalty == pytest.approx(0.5 * 0.7 * 0.9)
    assert o.driving_score == pytest.approx(80.0 * 0.315)
    assert not o.success
    assert o.infraction_counts()["collision_pedestrian"] == 1


def test_collision_kinds_follow_object_type():
    assert collision_kind(ObjectType.PEDESTRIAN) == "collision_pedestrian"
    assert collision_kind(ObjectType.VEHICLE) == "collision_vehicle"
    assert collision_kind(ObjectType.BICYCLE) == "collision_vehicle"
    assert collision_kind(ObjectType.STATIC) == "collision_static"
    with pytest.raises(ValueError, match="unknown object type"):
        collision_kind(9)


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown infraction kind"):
        Infraction("speeding", 0)
    with pytest.raises(ValueError, match="unknown route status"):
        RouteOutcome(0, (), 10.0, "Crashed")
    with pytest.raises(ValueError, match="unknown scenario tags"):
        RouteOutcome(0, ("drifting",), 10.0, COMPLETED)


def test_comfort_counts_harsh_chunks():
    speed = np.full(100, 10.0)  # five 2 s chunks
    heading = np.zeros(100)
    assert route_comfort(speed, heading) == pytest.approx(100.0)
    harsh = speed.copy()
    harsh[45:] = np.maximum(10.0 - 6.0 * 0.1 * np.arange(55), 0.0)  # -6 m/s^2 from frame 45
    # chunk 2 (frames 40-59) and chunk 3 (60-79) brake; chunk 4 is at rest again after the stop at ~frame 62
    c = route_comfort(harsh, heading)
    assert 20.0 <= c <= 60.0
    yaw = np.cumsum(np.full(100, 1.2 * 0.1))  # 1.2 rad/s yaw rate > 0.95
    assert route_comfort(speed, yaw) == pytest.approx(0.0)
    assert route_comfort(speed[:19], heading[:19]) is None


def test_efficiency_is_ego_over_traffic_speed_by_section():
    n = 40
    progress = np.linspace(0, 1, n)
    ego = np.full(n, 5.0)
    traffic = np.full(n, 10.0)
    assert route_efficiency(progress, ego, traffic) == pytest.approx(50.0)
    traffic[:10] = np.nan  # section 0 saw no traffic: skipped, not counted as 0
    ego[:10] = 0.0
    assert route_efficiency(progress, ego, traffic) == pytest.approx(50.0)
    assert route_efficiency(progress, ego, np.full(n, np.nan)) is None
    assert route_efficiency(progress, np.full(n, 200.0), np.full(n, 0.1)) is None  # > 1000 % dropped


def test_summarize_driving_score_success_and_abilities():
    routes = [
        RouteOutcome(0, ("merging", "traffic_light"), 100.0, COMPLETED, efficiency=100.0, comfort=90.0),
        RouteOutcome(
            1, ("overtaking",), 100.0, COMPLETED, [Infraction("collision_vehicle", 5)], comfort=50.0
        ),
        RouteOutcome(2, ("emergency_brake",), 40.0, BLOCKED, efficiency=20.0),
        RouteOutcome(3, ("car_following",), 100.0, COMPLETED),
    ]
    s = summarize(routes)
    assert s["driving_score"] == pytest.approx((100 + 60 + 40 + 100) / 4)
    # The interval over resampled routes holds the mean, within the routes' range; one route repeated: none.
    assert 40.0 <= s["ci_lo/driving_score"] < s["driving_score"] < s["ci_hi/driving_score"] <= 100.0
    same = summarize([routes[2]] * 3)
    assert same["ci_lo/driving_score"] == same["ci_hi/driving_score"] == pytest.approx(40.0)
    assert s["success_rate"] == pytest.approx(50.0)
    assert s["efficiency"] == pytest.approx(60.0)
    assert s["comfort"] == pytest.approx(70.0)
    assert s["abilities"] == {
        "merging": 100.0,
        "overtaking": 0.0,
        "emergency_brake": 0.0,
        "give_way": None,
        "traffic_signs": 100.0,
    }
    assert s["ability_mean"] == pytest.approx(50.0)
    assert s["infractions"]["collision_vehicle"] == 1
    with pytest.raises(ValueError, match="at least one"):
        summarize([])
