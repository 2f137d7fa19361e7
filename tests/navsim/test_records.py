"""Metric caches in: hand-built NAVSIM MetricCache files -> lady_metric.gz, checked field by field and by
scoring the same trajectories with our scorer and NAVSIM's pdm_score."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lady.data.cache import builder_path, load_token
from lady.data.index import read_index
from lady.data.random_cache import write_random_cache
from lady.data.schema import METRIC_BUILDER

pytestmark = pytest.mark.navsim

# a straight 3.5 m lane along a global heading, a car stopped 30 m ahead in it, a cone beside the road
ORIGIN = (100.0, 50.0, 0.3)  # global rear-axle pose of the ego
SPEED = 8.0


def _global(x: float, y: float, origin=ORIGIN) -> tuple[float, float]:
    c, s = math.cos(origin[2]), math.sin(origin[2])
    return origin[0] + c * x - s * y, origin[1] + s * x + c * y


def build_metric_cache(path: Path, speed: float = SPEED, lead_x: float = 30.0):
    """A MetricCache of the scene above, written to ``path`` with the devkit's own dump()."""
    from navsim.planning.metric_caching.metric_cache import MetricCache
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import PDMObservation
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.scene_object import SceneObjectMetadata
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.static_object import StaticObject
    from nuplan.common.actor_state.tracked_objects import TrackedObjects
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters
    from nuplan.common.maps.abstract_map import SemanticMapLayer
    from nuplan.planning.simulation.observation.observation_type import DetectionsTracks
    from nuplan.planning.simulation.trajectory.interpolated_trajectory import InterpolatedTrajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
    from shapely.geometry import Polygon

    h = ORIGIN[2]
    t0 = TimePoint(1_600_000_000_000_000)
    params = get_pacifica_parameters()

    def ego_at(x: float, v: float, t_us: int) -> EgoState:
        return EgoState.build_from_rear_axle(
            StateSE2(*_global(x, 0.0), h), StateVector2D(v, 0.0), StateVector2D(0.0, 0.0), 0.0,
            TimePoint(t0.time_us + t_us), params,
        )  # fmt: skip

    ego = ego_at(0.0, speed, 0)
    # PDM-Closed stand-in: brakes to a stop 8 m behind the lead car
    stop = lead_x - 8.0 - 2.5
    decel = speed**2 / (2 * stop)
    states = []
    for k in range(51):
        t = 0.1 * k
        v = max(speed - decel * t, 0.0)
        x = stop if v == 0 else speed * t - 0.5 * decel * t * t
        states.append(ego_at(x, v, int(t * 1e6)))
    trajectory = InterpolatedTrajectory(states)
    road = Polygon([_global(x, y) for x, y in ((-60, -5.25), (150, -5.25), (150, 5.25), (-60, 5.25))])
    lane = Polygon([_global(x, y) for x, y in ((-60, -1.75), (150, -1.75), (150, 1.75), (-60, 1.75))])
    drivable = PDMDrivableMap(
        ["rb", "lane"],
        [SemanticMapLayer.ROADBLOCK, SemanticMapLayer.LANE],
        np.array([road, lane], dtype=object),
    )
    centerline = PDMPath([StateSE2(*_global(float(x), 0.0), h) for x in range(-50, 141)])

    def meta(tok: str, k: int) -> SceneObjectMetadata:
        return SceneObjectMetadata(t0.time_us + k * 100_000, f"{tok}_{k}", None, tok)

    detections = []
    for k in range(51):
        lead = Agent(
            TrackedObjectType.VEHICLE,
            OrientedBox(StateSE2(*_global(lead_x, 0.0), h), 4.8, 2.0, 1.6),
            StateVector2D(0.0, 0.0),
            meta("lead", k),
        )
        cone = StaticObject(
            TrackedObjectType.TRAFFIC_CONE,
            OrientedBox(StateSE2(*_global(12.0, 7.0), h), 0.5, 0.5, 1.0),
            meta("cone", k),
        )
        tracked = [lead, cone]
        if k >= 20:  # a pedestrian appears after 2 s, walking across far ahead
            ped_y = -6.0 + 1.2 * (k - 20) * 0.1
            tracked.append(
                Agent(
                    TrackedObjectType.PEDESTRIAN,
                    OrientedBox(StateSE2(*_global(60.0, ped_y), h + math.pi / 2), 0.6, 0.6, 1.7),
                    StateVector2D(0.0, 1.2),
                    meta("ped", k),
                )
            )
        detections.append(DetectionsTracks(TrackedObjects(tracked)))
    observation = PDMObservation(
        TrajectorySampling(num_poses=50, interval_length=0.1),
        TrajectorySampling(num_poses=40, interval_length=0.1),
        100,
        observation_sample_res=1,
    )
    observation.update_detections_tracks(detections)
    if "log_name" in MetricCache.__dataclass_fields__:  # the v2 devkit's MetricCache
        from navsim.common.enums import SceneFrameType
        from navsim.planning.metric_caching.metric_cache import MapParameters

        past = InterpolatedTrajectory([ego_at(-SPEED * 0.5 * k, speed, -500_000 * k) for k in (3, 2, 1, 0)])
        mc = MetricCache(
            path, "log", t0, SceneFrameType.ORIGINAL, trajectory, None, past, ego, observation, centerline,
            ["lane"], drivable, [], detections[:1], detections,
            MapParameters("", "", "us-nv-las-vegas-strip"),
        )  # fmt: skip
    else:
        mc = MetricCache(path, trajectory, ego, observation, centerline, ["lane"], drivable)
    path.parent.mkdir(parents=True, exist_ok=True)
    mc.dump()
    return mc


@pytest.fixture
def cache_and_metric(tmp_path):
    """A 1-log random training cache (no metric records), a metric cache tree for all but its last token."""
    cache = tmp_path / "cache"
    write_random_cache(cache, "tiny", n_logs=1, frames_per_log=4, metric=False)
    index = read_index(cache)
    log, entry = next(iter(index.logs.items()))
    root = tmp_path / "metric_cache"
    for tok in entry.tokens[:-1]:
        build_metric_cache(root / log / "unknown" / tok / "metric_cache.pkl")
    return cache, root, log, list(entry.tokens)


def test_records_from_metric_caches_field_by_field(navsim_any, cache_and_metric):
    from lady.navsim.records import write_records

    cache, root, log, tokens = cache_and_metric
    report = write_records(root, cache, progress=False)
    assert report.written == 3 and report.missing == [(log, tokens[-1])] and report.unused == 0
    assert not builder_path(cache, log, tokens[-1], METRIC_BUILDER).exists()
    rec = load_token(cache, log, tokens[0], (METRIC_BUILDER,))

    # drivable raster: the 10.5 m road around the ego is drivable, beyond it is not; the lane is no area
    x0, y0, r = rec["drivable_origin_res"].tolist()

    def cell(x, y):
        return rec["drivable_area"][int((x - x0) / r), int((y - y0) / r)].item()

    assert cell(0.0, 0.0) and cell(20.0, 4.6) and cell(-10.0, -4.6)
    assert not cell(20.0, 5.6) and not cell(0.0, -20.0)
    # centerline: x = -10 ... 90 m along the ego's heading, y = 0
    cl = rec["centerline"]
    torch.testing.assert_close(cl[:, 0], torch.arange(-10.0, 91.0), atol=1e-3, rtol=0)
    assert cl[:, 1:].abs().max() < 1e-3
    # objects, nearest first among those present at t = 0: the cone (static), the lead car; then the
    # pedestrian that appears at 2 s
    obj, valid, kind = rec["objects"], rec["objects_valid"], rec["objects_type"]
    assert valid.sum(1)[:4].tolist() == [50, 50, 30, 0]  # t = 0 ... 4.9 s (record version 2)
    assert kind[:3].tolist() == [3, 0, 1]  # STATIC, VEHICLE, PEDESTRIAN
    torch.testing.assert_close(obj[1, 0], torch.tensor([30.0, 0.0, 0.0, 4.8, 2.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(obj[0, 0, :2], torch.tensor([12.0, 7.0]), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        obj[2, 40, :3], torch.tensor([60.0, -6.0 + 1.2 * 2.0, math.pi / 2]), atol=1e-3, rtol=0
    )
    torch.testing.assert_close(
        obj[2, 49, :3], torch.tensor([60.0, -6.0 + 1.2 * 2.9, math.pi / 2]), atol=1e-3, rtol=0
    )
    # PDM-Closed brakes to stop 19.5 m ahead (at 4.9 s): 4 s of it cover 8 * 4 - a * 4^2 / 2 m
    decel = SPEED**2 / (2 * 19.5)
    assert rec["expert_progress"].item() == pytest.approx(SPEED * 4 - 8 * decel, abs=0.01)
    torch.testing.assert_close(rec["ego_dynamics"], torch.tensor([SPEED, 0.0, 0.0, 0.0]))


def test_records_score_like_navsim_pdm_score(navsim_v1, cache_and_metric):
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer as NavsimScorer
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from lady.metrics import PDMScorer
    from lady.navsim.records import load_metric_cache, write_records

    cache, root, log, tokens = cache_and_metric
    write_records(root, cache, progress=False)
    rec = load_token(cache, log, tokens[0], (METRIC_BUILDER,))
    mc = load_metric_cache(root / log / "unknown" / tokens[0] / "metric_cache.pkl", root)
    t = np.arange(1, 9) * 0.5
    keep = np.stack([SPEED * t, 0 * t, 0 * t], 1)  # into the stopped car
    brake = np.stack([np.minimum(SPEED * t - 1.6 * t * t, 10.0), 0 * t, 0 * t], 1)  # stops 20 m ahead
    offroad = np.stack([SPEED * t, 0.8 * t * t, 0.2 * t], 1)  # swerves off the road
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    ours = PDMScorer(tracker="none")(torch.tensor(np.stack([keep, brake, offroad]))[None].float(),
                                     {k: v[None] for k, v in rec.items()})  # fmt: skip
    for m, poses in enumerate((keep, brake, offroad)):
        official = pdm_score(mc, Trajectory(poses.astype(np.float32)), sampling, PDMSimulator(sampling),
                             NavsimScorer(sampling))  # fmt: skip
        assert ours["nc"][0, m].item() == official.no_at_fault_collisions, m
        assert ours["dac"][0, m].item() == official.drivable_area_compliance, m
    assert ours["nc"][0].tolist() == [0.0, 1.0, 1.0] and ours["dac"][0].tolist() == [1.0, 1.0, 0.0]


def test_metric_cache_outside_the_root_is_refused(navsim_any, cache_and_metric, tmp_path):
    from lady.navsim.records import MetricCacheError, find_metric_caches, write_records

    cache, root, log, tokens = cache_and_metric
    elsewhere = tmp_path / "elsewhere" / "metric_cache.pkl"
    build_metric_cache(elsewhere)
    link = root / log / "unknown" / tokens[-1]
    link.mkdir(parents=True)
    (link / "metric_cache.pkl").symlink_to(elsewhere)
    with pytest.raises(MetricCacheError, match="outside the metric cache root"):
        write_records(root, cache, progress=False)
    # a metadata CSV naming a file outside the tree is refused too
    (link / "metric_cache.pkl").unlink()
    (root / "metadata").mkdir()
    (root / "metadata" / "m.csv").write_text("file_name\n../elsewhere/metric_cache.pkl\n")
    with pytest.raises(MetricCacheError, match="outside the metric cache root"):
        find_metric_caches(root)


def test_corrupt_metric_cache_names_the_file(navsim_any, cache_and_metric):
    from lady.navsim.records import MetricCacheError, write_records

    cache, root, log, tokens = cache_and_metric
    bad = root / log / "unknown" / tokens[0] / "metric_cache.pkl"
    bad.write_bytes(b"not lzma")
    with pytest.raises(MetricCacheError, match=str(bad.name)):
        write_records(root, cache, progress=False)


def test_records_cli_lists_missing_tokens(navsim_any, cache_and_metric, tmp_path, capsys):
    from lady.navsim.records import main

    cache, root, log, tokens = cache_and_metric
    missing = tmp_path / "missing.txt"
    assert main(["--metric-cache", str(root), "--cache", str(cache), "--missing", str(missing)]) == 0
    assert "wrote 3" in capsys.readouterr().out
    assert missing.read_text() == f"{log} {tokens[-1]}\n"
