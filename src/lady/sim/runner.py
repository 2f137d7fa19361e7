"""The closed loop: a planner drives the ego of a :class:`~lady.sim.interface.SimWorld` along a route.

Every ``plan_every`` ticks (0.5 s at 10 Hz) the planner gets that frame's sensors and returns an
(8, 3) plan; the :class:`~lady.sim.controller.TrajectoryTracker` follows it at every tick until the
next plan. The route ends when it is completed (>= 99 % of its length, the leaderboard's threshold),
when the ego deviates from it, when the ego stands still for ``blocked_s`` seconds, or when the
route's time budget runs out. Collisions are counted once per contact with an actor, red lights once
per light (as CARLA's criteria do).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lady.sim.controller import TrajectoryTracker
from lady.sim.interface import Box, Planner, SimWorld
from lady.sim.metrics import (
    BLOCKED,
    COMPLETED,
    DEVIATED,
    TIMED_OUT,
    Infraction,
    RouteOutcome,
    collision_kind,
    route_comfort,
    route_efficiency,
)

COMPLETION_THRESHOLD = 99.0  # % of the route, RouteCompletionTest's success threshold


@dataclass
class RunConfig:
    """Termination rules and loop timing."""

    plan_every: int = 5  # ticks between plans: 10 Hz world, 2 Hz planner
    blocked_s: float = 60.0  # standing still this long ends the route (ActorBlockedTest)
    blocked_speed: float = 0.1  # m/s
    deviation_m: float = 15.0  # this far from the centerline ends the route (InRouteTest)
    min_route_speed: float = 2.0  # time budget: route length / this speed ...
    extra_time_s: float = 30.0  # ... plus this margin
    record: bool = False  # keep per-frame boxes and plans for rendering


@dataclass
class RouteTrace:
    """Per-tick log of a driven route (and, if recorded, what a renderer needs)."""

    speed: list[float] = field(default_factory=list)
    heading: list[float] = field(default_factory=list)
    progress: list[float] = field(default_factory=list)
    traffic_speed: list[float] = field(default_factory=list)
    boxes: list[list[Box]] = field(default_factory=list)
    plans: list[np.ndarray] = field(default_factory=list)  # (9, 3) world-frame plan in force at each tick
    centerline: np.ndarray | None = None


def drive_route(
    world: SimWorld,
    planner: Planner,
    route_id: int = 0,
    seed: int = 0,
    tracker: TrajectoryTracker | None = None,
    config: RunConfig | None = None,
) -> tuple[RouteOutcome, RouteTrace]:
    """Drive one route closed loop and score it with Bench2Drive's rules."""
    cfg = config or RunConfig()
    tracker = tracker or TrajectoryTracker(wheelbase=getattr(world, "wheelbase", TrajectoryTracker.wheelbase))
    tracker.reset()
    planner.reset()
    trace = RouteTrace(centerline=world.centerline() if cfg.record else None)
    max_ticks = int(round((world.route_length_m / cfg.min_route_speed + cfg.extra_time_s) / world.dt))
    blocked_ticks = int(round(cfg.blocked_s / world.dt))

    infractions: list[Infraction] = []
    touching: set[int] = set()  # actors in contact at the previous tick
    lights_run: set[int] = set()
    best_progress, off_road_m, driven_m = 0.0, 0.0, 0.0
    still, status, tick = 0, TIMED_OUT, 0
    # The privileged expert drives the world's own ego policy: an upper bound free of tracking error.
    autopilot = bool(getattr(planner, "drives_itself", False))
    for tick in range(max_ticks):
        if tick % cfg.plan_every == 0 and (not autopilot or cfg.record):
            # Privileged planners skip the (costly) sensor rendering.
            frame = world.observe() if getattr(planner, "uses_sensors", True) else {}
            tracker.set_plan(planner.plan(frame, world), world.ego)
        before = world.ego
        info = world.step(None if autopilot else tracker.control(before, world.dt))
        ego = world.ego
        step_m = float(np.hypot(ego.x - before.x, ego.y - before.y))
        driven_m += step_m
        if info.off_road:
            off_road_m += step_m

        now = {actor for actor, _ in info.contacts}
        for actor, kind in info.contacts:
            if actor not in touching:
                infractions.append(Infraction(collision_kind(kind), tick, f"actor {actor}"))
        touching = now
        for light in info.red_lights:
            if light not in lights_run:
                lights_run.add(light)
                infractions.append(Infraction("red_light", tick, f"light {light}"))

        best_progress = max(best_progress, info.progress_m)
        trace.speed.append(ego.speed)
        trace.heading.append(ego.heading)
        trace.progress.append(best_progress / world.route_length_m)
        trace.traffic_speed.append(info.traffic_speed)
        if cfg.record:
            trace.boxes.append(world.boxes())
            trace.plans.append(tracker.path_world.copy())

        if 100.0 * best_progress / world.route_length_m >= COMPLETION_THRESHOLD:
            status = COMPLETED
            break
        if abs(info.lateral_offset_m) > cfg.deviation_m:
            status = DEVIATED
            break
        still = still + 1 if ego.speed < cfg.blocked_speed else 0
        if still >= blocked_ticks:
            status = BLOCKED
            break

    completion = 100.0 if status == COMPLETED else min(100.0 * best_progress / world.route_length_m, 100.0)
    speed = np.asarray(trace.speed)
    outcome = RouteOutcome(
        route_id=route_id,
        tags=tuple(world.tags),
        completion=completion,
        status=status,
        infractions=infractions,
        outside_lane_pct=100.0 * off_road_m / driven_m if driven_m > 0 else 0.0,
        efficiency=route_efficiency(np.asarray(trace.progress), speed, np.asarray(trace.traffic_speed)),
        comfort=route_comfort(speed, np.asarray(trace.heading), world.dt),
        frames=tick + 1,
        seed=seed,
    )
    return outcome, trace
