"""The official scorer's inputs built from the synthetic world (lady.navsim.scene), scored by the devkit."""

from __future__ import annotations

import gzip
import pickle

import numpy as np
import pytest

from lady.data.schema import TARGET_BUILDER
from lady.synth.generate import plan_jobs

pytestmark = pytest.mark.navsim

# 8 short logs of 8 frames, one per family (plan_jobs(0, 8, 8) is the tiny_cache fixture's plan)
JOBS = plan_jobs(0, 8, 8)


def _job(family: str):
    return next(j for j in JOBS if j.families == (family,))


@pytest.fixture(scope="module")
def logs():
    from lady.navsim import devkit_version

    if devkit_version() is None:
        pytest.skip("the NAVSIM devkit is not importable (docs/navsim.md)")
    from lady.navsim.scene import record_log

    out = {}
    for j in JOBS:  # the first log of each family (one family may come twice)
        out.setdefault(j.families[0], record_log(j))
    return out


def test_drive_is_the_cache_writers(navsim_any, logs, tiny_cache):
    """The recorded drive is the one the cache writer recorded: the scene's expert poses are the token's
    target trajectory, and the token names match."""
    from lady.data import cache
    from lady.navsim.scene import build_scene, find_token

    job = JOBS[0]
    log = logs[job.families[0]]
    for frame in (0, 5):
        scene = build_scene(log, frame)
        path = cache.builder_path(tiny_cache, job.name, scene.token, TARGET_BUILDER)
        target = pickle.loads(gzip.decompress(path.read_bytes()))["trajectory"].numpy()
        np.testing.assert_allclose(scene.expert_poses, target, atol=1e-9)
        assert find_token(tiny_cache, scene.token) == (job, frame)


def test_map_covers_the_road(navsim_any, logs):
    """Drivable polygons hold the ego footprint along the drive; lanes carry tokens; the route lanes and
    the light connectors are map objects; the centerline runs along the ego's lane."""
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from shapely import Point, unary_union

    from lady.navsim.scene import build_scene

    for family in ("traffic_light", "overtaking", "unprotected_turn"):
        log = logs.get(family)
        if log is None:
            continue
        smap = log.map
        assert set(smap.route_lane_ids) <= set(smap.tokens)
        for connectors in smap.light_connectors.values():
            assert set(connectors) <= set(smap.route_lane_ids)
        for frame in (0, 4, 7):
            scene = build_scene(log, frame)
            dmap = scene.drivable_area_map
            idx = dmap.get_indices_of_map_type([SemanticMapLayer.ROADBLOCK, SemanticMapLayer.INTERSECTION])
            drivable = unary_union([dmap._geometries[i] for i in idx])
            assert drivable.contains(scene.ego_state.car_footprint.geometry), (family, frame)
            lanes = dmap.get_indices_of_map_type([SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR])
            assert lanes and all(dmap.tokens[i].isdigit() for i in lanes)
            rear = scene.ego_state.rear_axle
            assert scene.centerline.linestring.distance(Point(rear.x, rear.y)) < 1.0


def test_official_scorer_expert_high_crash_low(navsim_v1, logs):
    """NAVSIM v1.1's scorer on synthetic metric caches: the expert scores ~1, a drive at twice the
    expert's pace into the car ahead collides, standing still loses progress."""
    from lady.navsim.scene import build_scene
    from lady.navsim.score import OfficialScorer

    scorer = OfficialScorer()
    for family in ("car_following", "lead_braking", "merging"):
        scene = build_scene(logs[family], 3)
        expert = scene.expert_poses
        cands = np.stack([expert, expert * [2.0, 1.0, 1.0], np.zeros_like(expert)])
        s = scorer(scene.metric_cache(), cands)
        assert s["pdms"][0] > 0.95 and s["nc"][0] == 1 and s["dac"][0] == 1, (family, s)
        assert s["ep"][2] < 0.5, (family, s)
    scene = build_scene(logs["car_following"], 3)
    s = scorer(scene.metric_cache(), (scene.expert_poses * [2.0, 1.0, 1.0])[None])
    assert s["nc"][0] == 0 and s["pdms"][0] == 0


def test_batched_equals_pdm_score(navsim_v1, logs):
    """OfficialScorer (all candidates in one simulation, EP normalised pair by pair) equals one call of
    navsim.evaluate.pdm_score.pdm_score per candidate."""
    from lady.navsim.scene import build_scene
    from lady.navsim.score import OfficialScorer, pdm_score_one

    scene = build_scene(logs["lead_braking"], 2)
    cache = scene.metric_cache()
    e = scene.expert_poses
    cands = np.stack([e, e * [1.3, 1, 1], e + [0, 1.5, 0], e * [0.4, 1, 1], e * [2.0, 1, 1]])
    s = OfficialScorer()(cache, cands)
    for i, c in enumerate(cands):
        r = pdm_score_one(cache, c)
        got = (s["nc"][i], s["dac"][i], s["ep"][i], s["ttc"][i], s["c"][i], s["pdms"][i])
        want = (r.no_at_fault_collisions, r.drivable_area_compliance, r.ego_progress,
                r.time_to_collision_within_bound, r.comfort, r.score)  # fmt: skip
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=str(i))


def test_metric_cache_pickles(navsim_any, logs, tmp_path):
    """A synthetic MetricCache dumps and loads as the devkit's (lzma pickle) with the same fields."""
    import lzma

    from navsim.planning.metric_caching.metric_cache import MetricCache

    from lady.navsim.scene import build_scene

    scene = build_scene(logs["traffic_light"], 1)
    path = tmp_path / "metric_cache.pkl"
    scene.metric_cache(path).dump()
    loaded = pickle.loads(lzma.decompress(path.read_bytes()))
    assert isinstance(loaded, MetricCache)
    assert loaded.route_lane_ids == scene.route_lane_ids
    assert len(loaded.drivable_area_map.tokens) == len(scene.drivable_area_map.tokens)
