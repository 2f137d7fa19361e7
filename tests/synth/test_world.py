"""The steppable world: expert behaviour, external control, events, and what the families show."""

import numpy as np
import pytest

from lady.data.schema import SCENARIO_FAMILIES, ObjectType
from lady.synth.generate import LogJob, build_world, simulate
from lady.synth.render import Renderer
from lady.synth.scenarios import short_log_plan
from lady.synth.world import EgoControl, EgoPose, World


@pytest.mark.parametrize("family", SCENARIO_FAMILIES)
def test_expert_drives_each_family_safely(family):
    world = World(short_log_plan(11, family), 11)
    acc = []
    for _ in range(120):
        ev = world.step()
        assert not ev.collisions, f"{family}: expert hit {ev.collisions}"
        assert not ev.off_road and not ev.red_light
        assert ev.family == family
        acc.append(world.expert.a)
        assert 0.0 <= world.ego_speed <= 15.0
    assert min(acc) > -6.01 and max(acc) <= 1.5


def test_emergency_brake_hides_the_walker_in_the_current_frame():
    """Some frame shows no pixel and no LiDAR point of the walker while an earlier frame showed both."""
    r = Renderer.get("tiny")
    world = build_world(LogJob("t", 2, ("emergency_brake",), 30))
    snaps = simulate(world, 30)
    seen_lidar, seen_cam = [], []
    for f in range(30):
        s = snaps[5 * f]
        pid = s.target_ids[0] if s.target_ids else -1
        _, owner = r.lidar_points(s)
        _, ids = r.camera(s, world.ground, return_ids=True)
        seen_lidar.append(int((owner == pid).sum()))
        seen_cam.append(int((ids == pid).sum()))
    hidden_after_seen = [
        f
        for f in range(1, 30)
        if seen_lidar[f] == 0
        and seen_cam[f] == 0
        and any(seen_lidar[g] > 0 and seen_cam[g] > 0 for g in range(max(f - 3, 0), f))
    ]
    assert hidden_after_seen, (seen_lidar, seen_cam)
    # ... and it then steps into view again, in front of the ego, which has slowed down
    f = hidden_after_seen[0]
    assert max(seen_lidar[f:]) > 10
    assert min(s.ego_dynamics[0] for s in snaps[5 * f :]) < snaps[5 * f].ego_dynamics[0] - 1.0


def test_external_control_and_events():
    world = World.from_seed(4, families=["overtaking"])
    obstacle = world.statics[0]
    # drive straight at the obstacle, full throttle, no steering, posing the ego on the lane
    for _ in range(400):
        lane = world.route.lanes[world.expert.home_lane].path
        s, _ = lane.project(world.ego_pose[:2], world.expert.s)
        p = lane.interp(s + max(world.ego_speed, 5.0) * 0.1)
        ev = world.step(EgoPose(p[0], p[1], p[2], v=max(world.ego_speed, 5.0)))
        if ev.collisions:
            break
    assert [c.object_id for c in ev.collisions] == [obstacle.id]
    assert ev.collisions[0].object_type in (ObjectType.STATIC, ObjectType.VEHICLE)
    # bicycle control: steering left turns the ego left
    world = World.from_seed(5, families=["car_following"])
    h0 = world.ego_pose[2]
    for _ in range(10):
        world.step(EgoControl(accel=0.0, steer=0.2))
    assert world.ego_pose[2] > h0 + 0.05
    with pytest.raises(TypeError, match="EgoControl or EgoPose"):
        world.step("fast")


def test_red_light_violation_is_reported():
    world = World.from_seed(1, families=["traffic_light"])
    j = world.route.junctions[0]
    ref = world.route.reference
    from lady.synth.actors import light_state

    while light_state(world.route, 0, 0, world.t + 0.1) != 2:
        world.step()
    p = ref.interp(j.s_entry - 10.0)
    world.step(EgoPose(p[0], p[1], p[2], v=10.0))
    p = ref.interp(j.s_entry + 2.0)
    ev = world.step(EgoPose(p[0], p[1], p[2], v=10.0))
    assert ev.red_light == [0]


def test_expert_plan_and_observe_leave_the_world_alone():
    world = World.from_seed(6, families=["lead_braking"])
    for _ in range(20):
        world.step()
    pose, t = world.ego_pose, world.t
    plan = world.expert_plan()
    assert plan.shape == (8, 3) and plan.dtype == np.float64
    assert np.all(np.diff(plan[:, 0]) >= -1e-6) and plan[-1, 0] > 0
    assert np.array_equal(world.ego_pose, pose) and world.t == t
    feats = world.observe("tiny")
    assert tuple(feats["camera_feature"].shape) == (3, 64, 256)
    assert tuple(feats["lidar_feature"].shape) == (1, 64, 64)
    assert float(feats["status_feature"][4]) == pytest.approx(world.ego_speed)
    # the fork's plan is what the expert then drives
    for _ in range(40):
        world.step()
    from lady.synth.geometry import to_local

    assert np.allclose(to_local(world.ego_pose[:2], pose), plan[-1, :2], atol=1e-6)


def test_long_route_runs_families_in_sequence():
    world = World.from_seed(8, families=["car_following", "traffic_light", "merging"])
    seen = []
    for _ in range(1500):
        ev = world.step()
        assert not ev.collisions
        if not seen or seen[-1] != ev.family:
            seen.append(ev.family)
        if ev.route_completed:
            break
    assert seen[:3] == ["car_following", "traffic_light", "merging"]


def _drive_to_goal(world: World, budget_s: float) -> tuple[float | None, list]:
    """Let the expert drive until the route is complete (its time then, or None) within ``budget_s``."""
    hits = []
    for _ in range(int(budget_s / 0.1)):
        ev = world.step()
        hits += [(round(ev.t, 1), c.object_id) for c in ev.collisions]
        assert not ev.red_light and not ev.off_road
        if ev.route_completed:
            return ev.t, hits
    return None, hits


@pytest.mark.parametrize(
    "seed, family",
    [
        (1004, "traffic_light"),  # a left turn at a light across a dense oncoming stream: no gap ever came
        (1001, "overtaking"),  # an oncoming car appeared while overtaking: both stopped nose to nose
    ],
)
def test_expert_completes_routes_that_used_to_stall(seed, family):
    world = World.from_seed(seed, families=[family])
    # the closed loop's time budget: route length at 2 m/s plus 30 s
    budget = (world.goal_s - world.plan.ego_start_s) / 2.0 + 30.0
    done, hits = _drive_to_goal(world, budget)
    assert not hits, hits
    assert done is not None, f"route {seed} not completed in {budget:.0f} s (at s={world.expert.s:.1f})"


def test_left_turn_at_a_light_has_a_protected_phase():
    """Oncoming cross traffic of a left turn at a light waits the first seconds of the route's green."""
    from lady.synth.actors import LEFT_TURN_LEAD_S, light_state, light_wait

    world = World.from_seed(1004, families=["traffic_light"])
    route = world.route
    (j,) = route.junctions
    assert j.control == "signal" and j.turn > 0
    oncoming = [l for l in route.lanes if l.kind == "cross" and l.axis == 0]
    assert oncoming and all(l.stops[0][2] == 2 for l in oncoming)
    ts = np.arange(0.0, 60.0, 0.1)
    route_green = np.array([light_state(route, 0, 0, t) == 0 for t in ts])
    onc_green = np.array([light_state(route, 0, 2, t) == 0 for t in ts])
    assert onc_green.any() and not (onc_green & ~route_green).any()
    # the first LEFT_TURN_LEAD_S of each route green are red for the oncoming stream
    n = int(round(LEFT_TURN_LEAD_S / 0.1))
    starts = [k for k in np.flatnonzero(route_green[1:] & ~route_green[:-1]) + 1 if k + n + 1 < len(ts)]
    assert len(starts) and all(not onc_green[k : k + n - 1].any() and onc_green[k + n + 1] for k in starts)
    # light_wait counts down to the green
    k = starts[0]
    assert light_wait(route, 0, 2, ts[k]) == pytest.approx(LEFT_TURN_LEAD_S, abs=0.1)
    assert light_wait(route, 0, 0, ts[k]) == 0.0
