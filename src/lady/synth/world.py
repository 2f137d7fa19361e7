"""The steppable synthetic world: route, actors, a privileged expert ego, and per-step events.

Usage (open loop: the expert drives; closed loop: a planner's controller sets the ego)::

    world = World.from_seed(0, families=["traffic_light", "emergency_brake"])
    for _ in range(50):                       # 5 s at 10 Hz
        events = world.step()                 # or world.step(EgoControl(accel, steer)) / EgoPose(...)
    feats = world.observe("tiny")             # camera_feature, lidar_feature, status_feature
    plan = world.expert_plan()                # (8, 3) expert poses over 4 s in the ego frame

The world runs at 10 Hz (``DT``); NAVSIM frames are every 5th step. Everything is deterministic
given the seed and the sequence of controls.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from lady.data.schema import SCENARIO_FAMILIES, ObjectType
from lady.synth.actors import DT, Pedestrian, StaticObject, Traffic, light_state
from lady.synth.boxes import LIGHT_COLOURS, light_geometry, object_rows, static_rows
from lady.synth.expert import EGO_FRONT_M, EGO_LENGTH_M, EGO_REAR_TO_CENTER_M, EGO_WIDTH_M, Expert
from lady.synth.geometry import box_corners, boxes_overlap, clip_scalar, poses_to_local
from lady.synth.render import Renderer
from lady.synth.roads import ARM_LENGTH_M, CROSSWALK_M, GroundMap, Route
from lady.synth.scenarios import GOAL_AT, RoutePlan, make_route
from lady.synth.spawning import Spawning

WHEELBASE_M = 3.089  # Pacifica, as NAVSIM's motion model


@dataclass
class EgoControl:
    """Acceleration (m/s^2) and front-wheel steering angle (rad) for one kinematic-bicycle step."""

    accel: float
    steer: float


@dataclass
class EgoPose:
    """An externally computed ego state that replaces the ego's for this step (rear-axle pose)."""

    x: float
    y: float
    heading: float
    v: float
    accel: float = 0.0


@dataclass
class Collision:
    object_id: int
    object_type: ObjectType


@dataclass
class StepEvents:
    """What happened during one step (what closed-loop scoring needs)."""

    t: float
    collisions: list[Collision] = field(default_factory=list)  # objects the ego box overlaps now
    red_light: list[int] = field(default_factory=list)  # junctions whose stop line was crossed at red
    off_road: bool = False  # a corner of the ego box is off the drivable area
    route_s: float = 0.0  # ego position along the route, metres
    route_progress: float = 0.0  # fraction of the route driven, [0, 1]
    route_completed: bool = False
    family: str = ""


@dataclass
class Snapshot:
    """Everything the renderers and target builders need from one step."""

    t: float
    ego_pose: np.ndarray  # (3,) world rear-axle pose
    ego_dynamics: np.ndarray  # (4,) [vx, vy, ax, ay] in the ego frame
    ego_s: float
    home_lane: int
    ids: np.ndarray  # (N,) objects (vehicles, pedestrians, statics)
    types: np.ndarray  # (N,) ObjectType
    boxes: np.ndarray  # (N, 5) world boxes
    z: np.ndarray  # (N, 2) bottom and top
    colours: np.ndarray  # (N, 3) uint8
    extras_boxes: np.ndarray  # (M, 5) camera-only boxes (traffic-light heads and poles)
    extras_z: np.ndarray  # (M, 2)
    extras_colours: np.ndarray  # (M, 3)
    family: str
    target_ids: tuple[int, ...] = ()  # objects the current family is about (the hidden pedestrian)


class World(Spawning):
    """A route with traffic and an ego; see the module docstring."""

    def __init__(self, plan: RoutePlan, seed: int = 0):
        self.plan = plan
        self.rng = np.random.default_rng(seed + 104729)
        self.route = Route(plan.pieces, plan.n_lanes)
        self.ground = GroundMap(self.route)
        self.traffic = Traffic(self.route)
        self.lane_junction = np.array([l.junction if l.kind == "cross" else -1 for l in self.route.lanes])
        self.lane_axis = np.array([l.axis for l in self.route.lanes])
        # the light axis of a cross lane's stop line (see actors.light_state); -1 for other lanes
        self.lane_stop_axis = np.array([l.stops[0][2] if l.kind == "cross" else -1 for l in self.route.lanes])
        self.statics: list[StaticObject] = []
        self.peds: list[Pedestrian] = []
        self.t = 0.0
        self.steps = 0
        self.goal_s = self.route.length - 140.0 if plan.goal_s is None else float(plan.goal_s)
        for j in self.route.junctions:
            if j.control == "signal":
                g = float(self.rng.uniform(7.0, 11.0))
                j.light_period = (g, 3.0, g + 4.0)
                j.light_offset = float(self.rng.uniform(0, 2 * (g + 4.0)))
        self.expert = Expert(self)
        self._init_spawning()
        self._objects_cache: tuple | None = None
        self._statics_cache: tuple | None = None
        self._lights_cache: tuple | None = None
        self._lights_states: tuple | None = None
        self._lights_colours: np.ndarray | None = None
        self._spawn()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_seed(cls, seed: int, families: list[str] | None = None, plan: RoutePlan | None = None) -> World:
        """A world for ``families`` (default: one random family) built from ``seed``."""
        if plan is None:
            if families is None:
                families = [SCENARIO_FAMILIES[np.random.default_rng(seed).integers(len(SCENARIO_FAMILIES))]]
            plan = make_route(seed, list(families))
        return cls(plan, seed)

    def __deepcopy__(self, memo: dict) -> World:
        # the road network is immutable: share it between forks
        memo[id(self.route)] = self.route
        memo[id(self.ground)] = self.ground
        new = copy.copy(self)
        for k, v in self.__dict__.items():
            if k not in ("route", "ground", "plan"):
                setattr(new, k, copy.deepcopy(v, memo))
        new.expert.world = new
        return new

    # ------------------------------------------------------------------ state
    def family_at(self, s: float) -> str:
        """The scenario family of the route segment at arc length ``s``."""
        fam = self.plan.segments[0][0] if self.plan.segments else SCENARIO_FAMILIES[0]
        for f, s0, _ in self.plan.segments:
            if s >= s0:
                fam = f
        return fam

    def ego_box(self) -> np.ndarray:
        """(5,) the ego's box (centre, heading, length, width) in the world frame."""
        x, y, h = self.expert.pose
        return np.array(
            [
                x + EGO_REAR_TO_CENTER_M * np.cos(h),
                y + EGO_REAR_TO_CENTER_M * np.sin(h),
                h,
                EGO_LENGTH_M,
                EGO_WIDTH_M,
            ]
        )

    def objects(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """ids (N,), types (N,), boxes (N, 5), world velocities (N, 2), z ranges (N, 2), colours (N, 3)."""
        key = (self.steps, len(self.traffic), len(self.peds), len(self.statics))
        if self._objects_cache is None or self._objects_cache[0] != key:
            self._objects_cache = (key, object_rows(self.traffic, self.peds, self._static_rows(), self.t))
        return self._objects_cache[1]

    def _static_rows(self) -> tuple[np.ndarray, ...] | None:
        # statics never move and are only ever appended to: cached by their count
        if not self.statics:
            return None
        if self._statics_cache is None or self._statics_cache[0] != len(self.statics):
            self._statics_cache = (len(self.statics), static_rows(self.statics))
        return self._statics_cache[1]

    def _light_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-only boxes of the traffic lights: (M, 5) boxes, (M, 2) z ranges, (M, 3) colours. The
        geometry is built once; only the heads' colours follow the light states."""
        if self._lights_cache is None:
            self._lights_cache = light_geometry(self.route)
        boxes, z, colours, heads = self._lights_cache
        states = tuple(light_state(self.route, ji, 0, self.t) for ji, _ in heads)
        if states != self._lights_states:
            colours = colours.copy()
            for (_, rows), st in zip(heads, states):
                colours[rows] = LIGHT_COLOURS[st]
            self._lights_states, self._lights_colours = states, colours
        return boxes, z, self._lights_colours

    def snapshot(self) -> Snapshot:
        ids, types, boxes, _, z, colours = self.objects()
        eb, ez, ec = self._light_boxes()
        e = self.expert
        return Snapshot(
            self.t,
            e.pose.copy(),
            e.dynamics(),
            e.s,
            e.home_lane,
            ids,
            types,
            boxes,
            z,
            colours,
            eb,
            ez,
            ec,
            self.family_at(e.s),
            tuple(sorted(self._target_ids)),
        )

    # ------------------------------------------------------------------ stepping
    def step(self, control: EgoControl | EgoPose | None = None, *, events: bool = True) -> StepEvents:
        """Advance the world by one 10 Hz step; ``None`` lets the expert drive the ego.

        ``events=False`` skips the collision, off-road and red-light checks (recording an expert drive
        does not need them); the returned events then hold only the time, route position and family.
        """
        ids, types, boxes, vels, _, _ = self.objects()
        front_before = self.expert.s + EGO_LENGTH_M - 1.127
        if control is None:
            self.expert.drive(ids, types, boxes, vels)
        elif isinstance(control, EgoControl):
            self.expert.apply_bicycle(control.accel, control.steer, WHEELBASE_M)
        elif isinstance(control, EgoPose):
            self.expert.set_pose(np.array([control.x, control.y, control.heading]), control.v, control.accel)
        else:
            raise TypeError(
                f"step(control=...) takes None, EgoControl or EgoPose, got {type(control).__name__}"
            )
        # other actors react to where the ego is now
        self._update_speeds()
        # objects() lists the moving traffic first: everything after it is an obstacle to traffic
        non_vehicle = np.arange(len(ids)) >= len(self.traffic)
        ego_v = self.expert.v * np.array([np.cos(self.expert.pose[2]), np.sin(self.expert.pose[2])])
        obst = np.concatenate([self.ego_box()[None], boxes[non_vehicle]])
        obst_v = np.concatenate([ego_v[None], vels[non_vehicle]])
        conflict = {
            ji: self.expert.junction_conflict(ji)
            for ji, j in enumerate(self.route.junctions)
            if j.control == "priority"
        }
        # the main road of a priority junction holds at its stop line while the ego is in the junction
        front, rear = self.expert.s + EGO_FRONT_M, self.expert.s - (EGO_LENGTH_M - EGO_FRONT_M)
        ego_inside = {
            ji: bool(front > j.s_entry - CROSSWALK_M - 1.0 and rear < j.s_exit + CROSSWALK_M)
            for ji in conflict
            for j in (self.route.junctions[ji],)
        }
        self.traffic.step(self.t, obst, obst_v, np.ones(len(obst), bool), conflict, ego_inside)
        self.t = round(self.t + DT, 6)
        self.steps += 1
        self._spawn()
        self._despawn()
        if not events:
            return StepEvents(t=self.t, route_s=self.expert.s, family=self.family_at(self.expert.s))
        return self._events(front_before)

    def _events(self, front_before: float) -> StepEvents:
        ids, types, boxes, _, _, _ = self.objects()
        ego = self.ego_box()
        ev = StepEvents(t=self.t, route_s=self.expert.s, family=self.family_at(self.expert.s))
        near = np.linalg.norm(boxes[:, :2] - ego[:2], axis=1) < 12.0 if len(boxes) else np.zeros(0, bool)
        hit = np.zeros(len(boxes), bool)
        hit[near] = boxes_overlap(ego, boxes[near])
        ev.collisions = [Collision(int(i), ObjectType(int(t))) for i, t in zip(ids[hit], types[hit])]
        corners = box_corners(ego[None])[0]
        ev.off_road = bool(not self.ground.sample(corners, "drivable").all())
        front_now = self.expert.s + EGO_LENGTH_M - 1.127
        for ji, j in enumerate(self.route.junctions):
            s_stop = j.s_entry - CROSSWALK_M - 1.0
            if (
                j.control == "signal"
                and front_before < s_stop <= front_now
                and light_state(self.route, ji, 0, self.t) == 2
            ):
                ev.red_light.append(ji)
        start = self.plan.ego_start_s
        ev.route_progress = float(clip_scalar((self.expert.s - start) / max(self.goal_s - start, 1.0), 0, 1))
        ev.route_completed = self.expert.s >= self.goal_s
        return ev

    # ------------------------------------------------------------------ planner-facing views
    def observe(self, profile: str = "tiny") -> dict:
        """The current frame's ``transfuser_feature`` dict (camera_feature, lidar_feature, status_feature)."""
        return Renderer.get(profile).features(self.snapshot(), self)

    def expert_plan(self, horizon_s: float = 4.0) -> np.ndarray:
        """(8, 3) float64 poses the expert would drive at +0.5 ... +4.0 s, in the current ego frame.

        Computed on a fork of the world (other actors react to the expert there), so the world
        itself does not move.
        """
        fork = copy.deepcopy(self)
        poses = []
        for k in range(int(round(horizon_s / DT))):
            fork.step(events=False)
            if (k + 1) % 5 == 0:
                poses.append(fork.expert.pose.copy())
        return poses_to_local(np.array(poses), self.expert.pose)

    @property
    def ego_pose(self) -> np.ndarray:
        return self.expert.pose.copy()

    @property
    def ego_speed(self) -> float:
        return float(self.expert.v)


def goal_for_frames(ego_s: np.ndarray, frames: int, route_length: float) -> float:
    """The goal (route s) of a route driven for ``frames`` frames: where the expert is at ``GOAL_AT`` of
    the log, given its position ``ego_s`` (T,) at every 10 Hz step from the start (capped 140 m before
    the road ends, where the goal of an unsized route is).
    """
    k = min(int(round(GOAL_AT * (frames - 1) * 5)), len(ego_s) - 1)
    return float(min(ego_s[k] - 1e-3, route_length - 140.0))


def size_route(plan: RoutePlan, seed: int, frames: int) -> RoutePlan:
    """``plan`` with its goal set so that the expert completes it at ~``GOAL_AT`` of a ``frames``-frame log.

    Runs the expert once over the log (no rendering); the goal does not change how the world moves, so
    a world built from the returned plan replays exactly that drive and fires ``route_completed`` there.
    """
    world = World(copy.copy(plan), seed)
    ego_s = [world.expert.s]
    for _ in range(int(round(GOAL_AT * (frames - 1) * 5))):
        world.step(events=False)
        ego_s.append(world.expert.s)
    sized = copy.copy(plan)
    sized.goal_s = goal_for_frames(np.array(ego_s), frames, world.route.length)
    return sized


__all__ = [
    "size_route",
    "goal_for_frames",
    "World",
    "EgoControl",
    "EgoPose",
    "StepEvents",
    "Collision",
    "Snapshot",
    "DT",
    "ARM_LENGTH_M",
]
