"""Metric caches in: NAVSIM's ``metric_cache.pkl`` files -> the scorer records (``lady_metric.gz``).

    python -m lady.navsim.records --metric-cache $NAVSIM_EXP_ROOT/metric_cache \
        --cache $NAVSIM_EXP_ROOT/training_cache [--workers 4] [--missing missing.txt]

NAVSIM's ``run_metric_caching.py`` writes ``<metric_cache>/<log>/<scenario_type>/<token>/metric_cache.pkl``
(an lzma-compressed pickle of ``MetricCache``) and ``<metric_cache>/metadata/*.csv`` listing them. For
every token of the training cache (its ``index.json``) that has a metric cache, this writes the token's
``lady_metric.gz`` (schema.py), in the ego frame of ``MetricCache.ego_state``'s rear axle:

* ``drivable_area``: the profile's raster, a cell drivable when its centre lies in a ROADBLOCK,
  INTERSECTION, DRIVABLE_AREA or CARPARK_AREA polygon of ``PDMDrivableMap`` (the layers NAVSIM's DAC uses);
* ``centerline``: ``PDMPath`` sampled at 1 m from 10 m behind the ego's projection to 90 m ahead;
* ``objects``: the boxes of ``PDMObservation``'s 10 Hz occupancy maps at t = 0 ... 4.9 s (centre, heading
  and size read from each box polygon's FL, RL, RR, FR corners), the 64 nearest tracks (those present
  at t = 0 first), type from ``unique_objects``; an observation shorter than 4.9 s (the v2 devkit's
  covers 4 s) leaves the later states invalid;
* ``expert_progress``: the PDM-Closed trajectory's box-centre progress along the centerline over 4 s
  (NAVSIM's EP reference); ``ego_dynamics``: the rear axle's velocity and acceleration.

Unpickling runs code by the design of pickle: a metric cache is loaded only with the devkit present,
only from under the ``--metric-cache`` root the user named (paths resolving elsewhere, symlinks
included, are refused). Tokens of the training cache with no metric cache are listed, not dropped
silently.
"""

from __future__ import annotations

import argparse
import csv
import lzma
import os
import pickle
import sys
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lady.data.cache import builder_path, dump_builder
from lady.data.index import profile_from_meta, read_index, read_meta
from lady.data.schema import (
    CENTERLINE_POINTS,
    CENTERLINE_START_M,
    CENTERLINE_STEP_M,
    METRIC_BUILDER,
    METRIC_MAX_OBJECTS,
    METRIC_NUM_STATES,
    ObjectType,
    Profile,
)
from lady.synth.geometry import poses_to_local, to_world
from lady.utils.io import atomic_write_bytes

METRIC_CACHE_FILE = "metric_cache.pkl"
OBJECT_RADIUS_M = 100.0  # as the synthetic records: tracks farther than this at first sight are left out
HORIZON_S = 4.0


class MetricCacheError(ValueError):
    """A metric cache file that cannot be read (names the file and what to do)."""


# ---------------------------------------------------------------------------------------- finding files


def _confined(path: Path, root: Path) -> Path:
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise MetricCacheError(
            f"{path} resolves to {resolved}, outside the metric cache root {root}; metric caches are "
            "pickles (loading one runs code), so only files under the root you named are read"
        )
    return resolved


def find_metric_caches(root: str | os.PathLike) -> dict[tuple[str, str], Path]:
    """(log, token) -> metric_cache.pkl under ``root``: the files the metadata CSVs list when there are
    any (``<root>/metadata/*.csv``, NAVSIM's index), else every ``<log>/<type>/<token>/metric_cache.pkl``."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"metric cache root {root} is not a directory (--metric-cache)")
    files: list[Path] = []
    metadata = sorted((root / "metadata").glob("*.csv")) if (root / "metadata").is_dir() else []
    for csv_path in metadata:
        with open(csv_path, newline="") as f:
            for row in csv.DictReader(f):
                name = row.get("file_name")
                if not name:
                    raise MetricCacheError(
                        f"{csv_path}: expected a 'file_name' column (NAVSIM's metadata CSV)"
                    )
                # the CSV holds the paths of caching time; a moved cache keeps <log>/<type>/<token>/file
                p = Path(name)
                files.append(root.joinpath(*p.parts[-4:]) if p.is_absolute() else root / p)
    if not metadata:
        files = sorted(root.glob(f"*/*/*/{METRIC_CACHE_FILE}"))
    out: dict[tuple[str, str], Path] = {}
    for p in files:
        rel = _confined(p, root).relative_to(root).parts
        if len(rel) != 4 or rel[-1] != METRIC_CACHE_FILE:
            raise MetricCacheError(
                f"{p}: expected <log>/<scenario_type>/<token>/{METRIC_CACHE_FILE} under {root}"
            )
        out[(rel[-4], rel[-2])] = p
    return out


def load_metric_cache(path: str | os.PathLike, root: str | os.PathLike) -> Any:
    """Unpickle one ``metric_cache.pkl`` (lzma) that lies under ``root``; needs the devkit."""
    from lady.navsim import require_devkit

    require_devkit()
    from navsim.planning.metric_caching.metric_cache import MetricCache

    resolved = _confined(Path(path), Path(root).resolve())
    try:
        obj = pickle.loads(lzma.decompress(resolved.read_bytes()))
    except (lzma.LZMAError, EOFError, pickle.UnpicklingError, AttributeError, ModuleNotFoundError) as e:
        raise MetricCacheError(
            f"{path}: not a readable NAVSIM metric cache ({type(e).__name__}: {e}); expected an "
            "lzma-compressed pickle of MetricCache written by run_metric_caching.py with the devkit "
            "version on the path"
        ) from None
    if not isinstance(obj, MetricCache):
        raise MetricCacheError(f"{path}: holds a {type(obj).__name__}, expected a navsim MetricCache")
    return obj


# ---------------------------------------------------------------------------------------- conversion


def _box_from_polygon(polygon: Any) -> np.ndarray:
    """(x, y, heading, length, width) of an nuPlan OrientedBox polygon (corners FL, RL, RR, FR)."""
    c = np.asarray(polygon.exterior.coords, np.float64)[:4]  # (4, 2)
    fl, rl, _, fr = c
    centre = c.mean(0)
    along, across = fl - rl, fl - fr
    return np.array(
        [centre[0], centre[1], np.arctan2(along[1], along[0]), np.hypot(*along), np.hypot(*across)]
    )


def _object_type(tracked_object_type: Any) -> int:
    name = getattr(tracked_object_type, "name", str(tracked_object_type)).upper()
    if name in ("VEHICLE", "EGO"):
        return int(ObjectType.VEHICLE)
    if name == "PEDESTRIAN":
        return int(ObjectType.PEDESTRIAN)
    if name == "BICYCLE":
        return int(ObjectType.BICYCLE)
    return int(ObjectType.STATIC)  # cones, barriers, signs, generic objects


def drivable_raster(drivable_map: Any, origin: np.ndarray, profile: Profile) -> np.ndarray:
    """(Hd, Wd) bool: cell centres (ego frame of ``origin``) inside a drivable polygon of the map."""
    import shapely
    from nuplan.common.maps.abstract_map import SemanticMapLayer

    layers = [
        SemanticMapLayer.ROADBLOCK,
        SemanticMapLayer.INTERSECTION,
        SemanticMapLayer.DRIVABLE_AREA,
        SemanticMapLayer.CARPARK_AREA,
    ]
    h, w = profile.drivable_hw
    (x0, y0), r = profile.drivable_origin_m, profile.drivable_resolution_m
    gx, gy = np.meshgrid(x0 + (np.arange(h) + 0.5) * r, y0 + (np.arange(w) + 0.5) * r, indexing="ij")
    world = to_world(np.stack([gx, gy], -1), origin)  # (Hd, Wd, 2)
    out = np.zeros((h, w), bool)
    idx = drivable_map.get_indices_of_map_type(layers)
    if idx:
        area = shapely.union_all([drivable_map._geometries[i] for i in idx])
        out = shapely.contains_xy(area, world[..., 0], world[..., 1])
    return out


def record_from_metric_cache(mc: Any, profile: Profile) -> dict[str, torch.Tensor]:
    """The scorer's record (schema.py) of one ``MetricCache``."""
    from nuplan.common.actor_state.state_representation import TimePoint
    from shapely.geometry import Point

    ego = mc.ego_state
    ra = ego.rear_axle
    origin = np.array([ra.x, ra.y, ra.heading])
    path = mc.centerline
    s_ego = float(path.project(Point(ra.x, ra.y)))
    s = s_ego + CENTERLINE_START_M + CENTERLINE_STEP_M * np.arange(CENTERLINE_POINTS)
    # the path ends where NAVSIM's centerline ends; beyond, it is extended straight along its end headings
    inside = path.interpolate(np.clip(s, 0.0, path.length), as_array=True)  # (101, 3)
    over = np.where(s > path.length, s - path.length, np.where(s < 0, s, 0.0))
    cl = inside.copy()
    cl[:, 0] += over * np.cos(inside[:, 2])
    cl[:, 1] += over * np.sin(inside[:, 2])

    # objects: boxes of the 10 Hz occupancy maps, t = 0 ... 4.9 s (as far as the observation reaches)
    tracks: dict[str, np.ndarray] = {}
    unique = mc.observation.unique_objects
    for t in range(min(METRIC_NUM_STATES, len(mc.observation._global_to_local_idcs))):
        occ = mc.observation[t]
        for token, polygon in zip(occ.tokens, occ._geometries):
            if token not in unique:
                continue  # the v2 devkit also puts red-light polygons in the maps; the record has no lights
            if token not in tracks:
                tracks[token] = np.full((METRIC_NUM_STATES, 5), np.nan)
            tracks[token][t] = _box_from_polygon(polygon)
    objects = np.zeros((METRIC_MAX_OBJECTS, METRIC_NUM_STATES, 5), np.float32)
    valid = np.zeros((METRIC_MAX_OBJECTS, METRIC_NUM_STATES), bool)
    otype = np.full(METRIC_MAX_OBJECTS, int(ObjectType.VEHICLE), np.int64)
    ranked = []
    for token, boxes in tracks.items():
        ok = ~np.isnan(boxes[:, 0])
        first = int(np.argmax(ok))
        local = poses_to_local(boxes[first, :3], origin)
        dist = float(np.hypot(local[0], local[1]))
        if dist < OBJECT_RADIUS_M:
            ranked.append((first > 0, dist, token))
    ranked.sort()
    for slot, (_, _, token) in enumerate(ranked[:METRIC_MAX_OBJECTS]):
        boxes = tracks[token]
        ok = ~np.isnan(boxes[:, 0])
        loc = np.concatenate([poses_to_local(np.nan_to_num(boxes[:, :3]), origin), boxes[:, 3:]], -1)
        objects[slot] = np.where(ok[:, None], loc, 0.0)
        valid[slot] = ok
        otype[slot] = _object_type(unique[token].tracked_object_type)

    # PDM-Closed's progress over the horizon: box centres at 0 and 4 s projected on the centerline
    start = mc.trajectory.get_state_at_time(ego.time_point)
    end_us = min(ego.time_point.time_us + int(HORIZON_S * 1e6), mc.trajectory.end_time.time_us)
    end = mc.trajectory.get_state_at_time(TimePoint(end_us))
    s0, s1 = path.project([Point(start.center.x, start.center.y), Point(end.center.x, end.center.y)])
    vel = ego.dynamic_car_state.rear_axle_velocity_2d
    acc = ego.dynamic_car_state.rear_axle_acceleration_2d
    (x0, y0), res = profile.drivable_origin_m, profile.drivable_resolution_m
    return {
        "drivable_area": torch.from_numpy(drivable_raster(mc.drivable_area_map, origin, profile)),
        "drivable_origin_res": torch.tensor([x0, y0, res], dtype=torch.float32),
        "centerline": torch.from_numpy(poses_to_local(cl, origin).astype(np.float32)),
        "objects": torch.from_numpy(objects),
        "objects_valid": torch.from_numpy(valid),
        "objects_type": torch.from_numpy(otype),
        "expert_progress": torch.tensor(max(float(s1 - s0), 0.0), dtype=torch.float32),
        "ego_dynamics": torch.tensor([vel.x, vel.y, acc.x, acc.y], dtype=torch.float32),
    }


# ---------------------------------------------------------------------------------------- the command


@dataclass
class RecordsReport:
    written: int = 0
    missing: list[tuple[str, str]] = field(default_factory=list)  # cache tokens without a metric cache
    unused: int = 0  # metric caches of tokens the training cache does not index

    def summary(self) -> str:
        return (
            f"wrote {self.written} {METRIC_BUILDER}.gz records; {len(self.missing)} cached tokens have no "
            f"metric cache; {self.unused} metric caches name tokens the training cache does not index"
        )


def _convert_one(args: tuple[str, str, str, str, str, str]) -> tuple[str, str]:
    mc_path, root, cache_dir, log, token, profile_name = args
    from lady.data.schema import get_profile

    record = record_from_metric_cache(load_metric_cache(mc_path, root), get_profile(profile_name))
    dump_builder(builder_path(cache_dir, log, token, METRIC_BUILDER), record)
    return log, token


def write_records(
    metric_cache: str | os.PathLike,
    cache_dir: str | os.PathLike,
    workers: int = 0,
    tokens: Iterable[tuple[str, str]] | None = None,
    progress: bool = True,
) -> RecordsReport:
    """Write ``lady_metric.gz`` for every indexed token of ``cache_dir`` that has a metric cache."""
    from tqdm import tqdm

    from lady.navsim import require_devkit

    require_devkit()
    cache_dir = Path(cache_dir)
    root = Path(metric_cache).resolve()
    profile = profile_from_meta(read_meta(cache_dir), None, path=cache_dir / "meta.json")
    index = read_index(cache_dir)
    wanted = (
        list(tokens) if tokens is not None else [(lg, t) for lg, e in index.logs.items() for t in e.tokens]
    )
    found = find_metric_caches(root)
    report = RecordsReport(unused=len(set(found) - set(wanted)))
    jobs = []
    for log, token in wanted:
        path = found.get((log, token))
        if path is None:
            report.missing.append((log, token))
        else:
            jobs.append((str(path), str(root), str(cache_dir), log, token, profile.name))
    bar = tqdm(total=len(jobs), desc="metric caches -> records", unit="tok", disable=not progress)
    if workers > 0:
        with ProcessPoolExecutor(workers) as pool:
            for _ in pool.map(_convert_one, jobs, chunksize=8):
                report.written += 1
                bar.update()
    else:
        for job in jobs:
            _convert_one(job)
            report.written += 1
            bar.update()
    bar.close()
    return report


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lady.navsim.records", description=__doc__.split("\n\n")[0])
    ap.add_argument("--metric-cache", required=True, type=Path, help="NAVSIM's metric cache root")
    ap.add_argument("--cache", required=True, type=Path, help="the training cache (with index.json)")
    ap.add_argument("--workers", type=int, default=0, help="processes (0: this one)")
    ap.add_argument("--missing", type=Path, help="write the tokens without a metric cache here (log token)")
    args = ap.parse_args(argv)
    report = write_records(args.metric_cache, args.cache, workers=args.workers)
    print(report.summary())
    if report.missing:
        shown = ", ".join(f"{lg}/{t}" for lg, t in report.missing[:5])
        print(f"tokens without a metric cache (first 5): {shown}", file=sys.stderr)
        if args.missing is not None:
            text = "".join(f"{lg} {t}\n" for lg, t in report.missing)
            atomic_write_bytes(args.missing, text.encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
