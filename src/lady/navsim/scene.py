"""The official NAVSIM scorer's inputs for tokens of the synthetic world, in the devkit's own types.

One recorded drive of a log (:func:`record_log`) gives every token of that log as a :class:`Scene`
(:func:`build_scene`): the ego's ``EgoState``, the route centerline as a ``PDMPath``, the on-route lane
ids, a ``PDMDrivableMap`` of roadblock / intersection / lane / lane-connector polygons, the
``PDMObservation`` of the objects (and, with the v2 devkit, of the red lights), and the expert's drive in
PDM-Closed's place as an ``InterpolatedTrajectory``. ``Scene.metric_cache()`` packs them into the
devkit's ``MetricCache`` with the fields ``MetricCacheProcessor`` fills for a real log.

Everything is taken from the world (its road geometry, actors and lights), not from the rasterised
metric record. The observation is built by the devkit's own ``MetricCacheProcessor`` methods from a
view of the recorded drive that answers like a nuPlan scenario: the objects are sampled at 2 Hz over the
horizon (5 s with v1.1, 4 s with v2) and interpolated to 10 Hz, exactly as for a real log.

    log = record_log(job)                       # job: lady.synth.generate.LogJob
    scene = build_scene(log, frame=3)
    cache = scene.metric_cache()                # navsim.planning.metric_caching.MetricCache
    job, frame = find_token(cache_dir, token)   # a token of a written synthetic cache (log_job: a log)

The map: ``lady.navsim.synthetic_map``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from lady.navsim import require_devkit

DEVKIT = require_devkit()

from navsim.planning.metric_caching.metric_cache import MetricCache  # noqa: E402
from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor  # noqa: E402
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import (  # noqa: E402
    PDMObservation,
)
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import (  # noqa: E402
    PDMDrivableMap,
)
from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath  # noqa: E402
from nuplan.common.actor_state.agent import Agent  # noqa: E402
from nuplan.common.actor_state.ego_state import EgoState  # noqa: E402
from nuplan.common.actor_state.oriented_box import OrientedBox  # noqa: E402
from nuplan.common.actor_state.scene_object import SceneObjectMetadata  # noqa: E402
from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint  # noqa: E402
from nuplan.common.actor_state.static_object import StaticObject  # noqa: E402
from nuplan.common.actor_state.tracked_objects import TrackedObjects  # noqa: E402
from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType  # noqa: E402
from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters  # noqa: E402
from nuplan.common.maps.maps_datatypes import (  # noqa: E402
    TrafficLightStatusData,
    TrafficLightStatusType,
)
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks  # noqa: E402
from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory  # noqa: E402
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling  # noqa: E402

from lady.data.schema import NUM_POSES, ObjectType  # noqa: E402
from lady.navsim.synthetic_map import MAP_RADIUS_M, MapObject, SyntheticMap, synthetic_map  # noqa: E402
from lady.synth.actors import DT, light_state  # noqa: E402
from lady.synth.generate import TIMESTAMP_BASE_US, LogJob, build_world, token_name  # noqa: E402
from lady.synth.geometry import poses_to_local  # noqa: E402
from lady.synth.world import WHEELBASE_M, Snapshot, World  # noqa: E402

FUTURE_STEPS = 50  # 5 s at 10 Hz: PDM-Closed's trajectory horizon (and v1.1's observation)
PAST_STEPS = 15  # 1.5 s of ego history (v2's past human trajectory)
STEPS_PER_FRAME = 5
CENTERLINE_BEHIND_M, CENTERLINE_AHEAD_M = 50.0, 250.0
_TRACKED_TYPES = {
    int(ObjectType.VEHICLE): TrackedObjectType.VEHICLE,
    int(ObjectType.PEDESTRIAN): TrackedObjectType.PEDESTRIAN,
    int(ObjectType.BICYCLE): TrackedObjectType.BICYCLE,
    int(ObjectType.STATIC): TrackedObjectType.GENERIC_OBJECT,
}
_LIGHTS = (TrafficLightStatusType.GREEN, TrafficLightStatusType.YELLOW, TrafficLightStatusType.RED)


# ---------------------------------------------------------------------- a recorded drive
@dataclass
class RecordedStep:
    """One 10 Hz step of a recorded drive: the snapshot plus what it leaves out."""

    snap: Snapshot
    vels: np.ndarray  # (N,) x 2 world velocities of snap.ids
    yaw_rate: float  # the ego's, rad/s
    lights: tuple[int, ...]  # per junction: 0 green, 1 yellow, 2 red for the route's axis; -1 no light


@dataclass
class RecordedLog:
    """A log's world and its drive: ``steps[5 f]`` is frame ``f``; 5 s recorded past the last frame."""

    name: str
    world: World
    steps: list[RecordedStep]
    frames: int
    map: SyntheticMap = field(init=False)

    def __post_init__(self) -> None:
        self.map = synthetic_map(self.world.route)

    def token(self, frame: int) -> str:
        return token_name(self.name, frame)

    @property
    def snaps(self) -> list[Snapshot]:
        return [s.snap for s in self.steps]


def record_log(job: LogJob, frames: int | None = None) -> RecordedLog:
    """Replay ``job``'s drive (the same world and steps as the cache writer) for ``frames`` frames (default
    the job's) plus ``FUTURE_STEPS`` steps."""
    frames = job.frames if frames is None else frames
    world = build_world(job)
    steps = []
    for k in range((frames - 1) * STEPS_PER_FRAME + FUTURE_STEPS + 1):
        if k:
            world.step(events=False)
        steps.append(_record_step(world))
    return RecordedLog(job.name, world, steps, frames)


def _record_step(world: World) -> RecordedStep:
    snap = world.snapshot()
    _, _, _, vels, _, _ = world.objects()
    lights = tuple(
        light_state(world.route, ji, 0, world.t) if j.control == "signal" else -1
        for ji, j in enumerate(world.route.junctions)
    )
    return RecordedStep(snap, np.array(vels, dtype=np.float64), float(world.expert.yaw_rate), lights)


def log_job(cache_dir: str | Path, log: str) -> LogJob:
    """The :class:`LogJob` of a log of a synthetic cache, from its manifest ``<log>/log.json``."""
    import json

    path = Path(cache_dir) / log / "log.json"
    try:
        man = json.loads(path.read_text())
        return LogJob(log, int(man["seed"]), tuple(man["families"]), len(man["tokens"]))
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a synthetic log manifest (seed, families, tokens): {e}") from e


def find_token(cache_dir: str | Path, token: str) -> tuple[LogJob, int]:
    """(the log's job, the frame) of ``token`` in a synthetic cache (its ``index.json``)."""
    import json

    path = Path(cache_dir) / "index.json"
    index = json.loads(path.read_text())
    logs = index.get("logs", index)
    for log, entry in logs.items():
        tokens = entry.get("tokens", []) if isinstance(entry, dict) else []
        if token in tokens:
            return log_job(cache_dir, log), tokens.index(token)
    raise KeyError(f"{path}: no token {token!r}")


# ---------------------------------------------------------------------- devkit types of one step
def time_point(t: float) -> TimePoint:
    return TimePoint(TIMESTAMP_BASE_US + int(round(t * 1e6)))


def ego_state(step: RecordedStep) -> EgoState:
    """The ego's ``EgoState`` (rear axle, ego-frame velocity / acceleration, steering from the yaw rate)."""
    snap = step.snap
    x, y, h = (float(v) for v in snap.ego_pose)
    vx, vy, ax, ay = (float(v) for v in snap.ego_dynamics)
    steer = math.atan(WHEELBASE_M * step.yaw_rate / vx) if vx > 0.1 else 0.0
    return EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(x, y, h),
        rear_axle_velocity_2d=StateVector2D(vx, vy),
        rear_axle_acceleration_2d=StateVector2D(ax, ay),
        tire_steering_angle=float(np.clip(steer, -math.pi / 3, math.pi / 3)),
        time_point=time_point(snap.t),
        vehicle_parameters=get_pacifica_parameters(),
        angular_vel=step.yaw_rate,
    )


def detections(step: RecordedStep) -> DetectionsTracks:
    """The objects of a step as nuPlan tracked objects (vehicles, pedestrians: ``Agent`` with velocity;
    static objects: ``StaticObject``), tracked by their world id."""
    snap = step.snap
    stamp = time_point(snap.t).time_us
    objects = []
    for oid, otype, box, z, vel in zip(snap.ids, snap.types, snap.boxes, snap.z, step.vels):
        kind = _TRACKED_TYPES[int(otype)]
        oriented = OrientedBox(
            StateSE2(*(float(v) for v in box[:3])), float(box[3]), float(box[4]), float(z[1] - z[0])
        )
        meta = SceneObjectMetadata(stamp, f"{int(oid)}-{stamp}", int(oid), str(int(oid)), kind.fullname)
        if kind == TrackedObjectType.GENERIC_OBJECT:
            objects.append(StaticObject(kind, oriented, meta))
        else:
            objects.append(Agent(kind, oriented, StateVector2D(float(vel[0]), float(vel[1])), meta))
    return DetectionsTracks(TrackedObjects(objects))


def traffic_lights(step: RecordedStep, smap: SyntheticMap) -> list[TrafficLightStatusData]:
    """The lights of the route's lane connectors at a step."""
    stamp = time_point(step.snap.t).time_us
    return [
        TrafficLightStatusData(_LIGHTS[step.lights[ji]], int(token), stamp)
        for ji, connectors in smap.light_connectors.items()
        for token in connectors
    ]


class _ScenarioView:
    """The part of nuPlan's ``AbstractScenario`` that ``MetricCacheProcessor``'s observation builders read,
    answered from a recorded drive from step ``k`` on."""

    database_interval = DT

    def __init__(self, log: RecordedLog, k: int):
        self.log, self.k = log, k

    def _step(self, iteration: int) -> RecordedStep:
        k = self.k + iteration
        if not 0 <= k < len(self.log.steps):
            raise IndexError(f"{self.log.name}: step {k} is not recorded (0 .. {len(self.log.steps) - 1})")
        return self.log.steps[k]

    def get_tracked_objects_at_iteration(self, iteration: int) -> DetectionsTracks:
        return detections(self._step(iteration))

    def get_traffic_light_status_at_iteration(self, iteration: int) -> list[TrafficLightStatusData]:
        return traffic_lights(self._step(iteration), self.log.map)


@lru_cache(maxsize=1)
def _processor() -> MetricCacheProcessor:
    if DEVKIT == "v2":
        return MetricCacheProcessor(None, False, TrajectorySampling(num_poses=40, interval_length=0.1))
    return MetricCacheProcessor(None, False)


# ---------------------------------------------------------------------- a scene
@dataclass
class Scene:
    """The official scorer's inputs for one synthetic token (module docstring)."""

    token: str
    log_name: str
    frame: int
    family: str
    ego_state: EgoState
    reference: InterpolatedTrajectory  # the expert's drive, in PDM-Closed's place
    observation: PDMObservation
    centerline: PDMPath
    route_lane_ids: list[str]
    drivable_area_map: PDMDrivableMap
    expert_poses: np.ndarray  # (8, 3) the expert's poses at 0.5 ... 4 s in the ego frame (the target)
    past_ego_states: list[EgoState]  # 2 Hz, oldest first, ending with the current state
    detections: list[DetectionsTracks]  # 10 Hz from the current step (v2: the interpolated tracks)
    past_detections: list[DetectionsTracks]  # 2 Hz, oldest first, before the current step

    def metric_cache(self, file_path: str | Path | None = None) -> MetricCache:
        """The devkit's ``MetricCache`` of this token, with the fields ``MetricCacheProcessor`` fills."""
        path = Path(file_path) if file_path is not None else None
        if DEVKIT == "v1.1":
            return MetricCache(
                path,
                self.reference,
                self.ego_state,
                self.observation,
                self.centerline,
                list(self.route_lane_ids),
                self.drivable_area_map,
            )
        from navsim.common.dataclasses import Trajectory
        from navsim.common.enums import SceneFrameType
        from navsim.planning.metric_caching.metric_cache import MapParameters

        return MetricCache(
            file_path=path,
            log_name=self.log_name,
            timepoint=self.ego_state.time_point,
            scene_type=SceneFrameType.ORIGINAL,
            trajectory=self.reference,
            human_trajectory=Trajectory(
                self.expert_poses.copy(), TrajectorySampling(num_poses=NUM_POSES, interval_length=0.5)
            ),
            past_human_trajectory=InterpolatedTrajectory(self.past_ego_states),
            ego_state=self.ego_state,
            observation=self.observation,
            centerline=self.centerline,
            route_lane_ids=list(self.route_lane_ids),
            drivable_area_map=self.drivable_area_map,
            past_detections_tracks=list(self.past_detections),
            current_tracked_objects=[self.detections[0]],
            future_tracked_objects=list(self.detections[1:]),
            map_parameters=MapParameters(map_root="", map_version="", map_name="synthetic"),
        )


def build_scene(log: RecordedLog, frame: int) -> Scene:
    """The :class:`Scene` of ``log``'s frame ``frame``."""
    if not 0 <= frame < log.frames:
        raise ValueError(f"build_scene: frame {frame} is not in {log.name} (0 .. {log.frames - 1})")
    k = frame * STEPS_PER_FRAME
    step = log.steps[k]
    snap = step.snap
    ego = ego_state(step)
    view = _ScenarioView(log, k)
    proc = _processor()
    smap = log.map
    if DEVKIT == "v1.1":
        observation = proc._interpolate_gt_observation(view)
        tracks: list[DetectionsTracks] = []
    else:
        tracks = proc._interpolate_gt_observation(view)
        lights = proc._interpolate_traffic_light_status(view)
        observation = proc._build_pdm_observation(tracks, lights, smap.route_lane_dict())
    future = [ego_state(log.steps[i]) for i in range(k, min(k + FUTURE_STEPS, len(log.steps) - 1) + 1)]
    past_idx = sorted({max(k - d, 0) for d in range(PAST_STEPS, -1, -STEPS_PER_FRAME)})
    past = [ego_state(log.steps[i]) for i in past_idx]
    if len(past) == 1:  # the first step of a drive: a standstill-free history of one state is not
        past = [past[0], past[0]]  # interpolable; repeat it (InterpolatedTrajectory needs two)
        past[0] = EgoState.build_from_rear_axle(
            past[0].rear_axle, past[0].dynamic_car_state.rear_axle_velocity_2d,
            past[0].dynamic_car_state.rear_axle_acceleration_2d, past[0].tire_steering_angle,
            TimePoint(past[0].time_point.time_us - 1), get_pacifica_parameters(),
        )  # fmt: skip
    past_dets = [detections(log.steps[i]) for i in past_idx[:-1]]
    lane = log.world.route.lanes[snap.home_lane].path
    s0, _ = lane.project(snap.ego_pose[:2])
    s = np.arange(max(s0 - CENTERLINE_BEHIND_M, 0.0), min(s0 + CENTERLINE_AHEAD_M, lane.length), 1.0)
    centerline = PDMPath([StateSE2(*(float(v) for v in p)) for p in lane.interp(s)])
    expert = np.stack([log.steps[k + STEPS_PER_FRAME * (i + 1)].snap.ego_pose for i in range(NUM_POSES)])
    return Scene(
        token=log.token(frame),
        log_name=log.name,
        frame=frame,
        family=snap.family,
        ego_state=ego,
        reference=InterpolatedTrajectory(future),
        observation=observation,
        centerline=centerline,
        route_lane_ids=list(smap.route_lane_ids),
        drivable_area_map=smap.drivable_map(np.array([ego.center.x, ego.center.y])),
        expert_poses=poses_to_local(expert, snap.ego_pose),
        past_ego_states=past,
        detections=tracks,
        past_detections=past_dets,
    )


__all__ = [
    "DEVKIT",
    "MAP_RADIUS_M",
    "MapObject",
    "RecordedLog",
    "RecordedStep",
    "Scene",
    "SyntheticMap",
    "build_scene",
    "detections",
    "ego_state",
    "find_token",
    "log_job",
    "record_log",
    "synthetic_map",
    "traffic_lights",
]
