"""The map of a synthetic route in nuPlan's terms, for the official NAVSIM scorer (``lady.navsim.scene``).

Map representation (the synthetic road has one cross section everywhere):
- ROADBLOCK: each direction's half of the road (lanes and shoulder: what the world paints as road),
  in pieces of at most ``ROADBLOCK_M`` metres between junctions, plus the junctions' side arms;
- INTERSECTION: each junction's square;
- LANE: 3.5 m lanes of both directions outside the junction zones, and the cross roads' lanes;
- LANE_CONNECTOR: the lanes through a junction zone (stop line to the far crosswalk's end);
  the route lanes' connectors carry the junction's light for the route's axis.
``route_lane_ids`` are the route direction's lanes and lane connectors over the whole route (PDM-Closed's
route lane dict: every lane of the route's roadblocks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lady.navsim import require_devkit

DEVKIT = require_devkit()

import shapely  # noqa: E402  (after the devkit check: shapely comes with the [navsim] extra)
from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import (  # noqa: E402
    PDMDrivableMap,
)
from nuplan.common.maps.maps_datatypes import SemanticMapLayer  # noqa: E402

from lady.synth.geometry import Polyline  # noqa: E402
from lady.synth.roads import CROSSWALK_M, LANE_WIDTH_M, Route  # noqa: E402

__all__ = ["MAP_RADIUS_M", "MapObject", "SyntheticMap", "synthetic_map"]

MAP_RADIUS_M = 100.0  # MetricCacheProcessor's map radius
ROADBLOCK_M = 50.0  # longest roadblock piece between junctions
JOIN_M = 1.0  # overlap of the approach roadblocks with their junction square


@dataclass
class MapObject:
    """What the devkit reads of a nuPlan lane / lane connector: its id and polygon."""

    id: str
    polygon: shapely.Polygon


@dataclass
class SyntheticMap:
    """Polygons of a route's map (module docstring) with numeric-string tokens, as nuPlan's map ids."""

    tokens: list[str]
    types: list[SemanticMapLayer]
    polygons: np.ndarray  # (K,) shapely polygons
    route_lane_ids: list[str]
    light_connectors: dict[int, list[str]]  # signalised junction -> its route lane connectors

    def __post_init__(self) -> None:
        self._tree = shapely.STRtree(self.polygons)
        self._index = {t: i for i, t in enumerate(self.tokens)}

    def drivable_map(self, xy: np.ndarray, radius: float = MAP_RADIUS_M) -> PDMDrivableMap:
        """The ``PDMDrivableMap`` of the map objects within ``radius`` of ``xy`` (the ego's centre)."""
        near = np.sort(self._tree.query(shapely.Point(*xy).buffer(radius), predicate="intersects"))
        return PDMDrivableMap(
            [self.tokens[i] for i in near], [self.types[i] for i in near], self.polygons[near].copy()
        )

    def route_lane_dict(self) -> dict[str, MapObject]:
        return {t: MapObject(t, self.polygons[self._index[t]]) for t in self.route_lane_ids}


def _band(ref: Polyline, s0: float, s1: float, d0: float, d1: float) -> shapely.Polygon:
    """The polygon between lateral offsets d0 and d1 (left positive) of ``ref`` over arc [s0, s1]."""
    s = np.concatenate([[s0], ref.s[(ref.s > s0 + 1e-6) & (ref.s < s1 - 1e-6)], [s1]])
    p = ref.interp(s)
    normal = np.stack([-np.sin(p[:, 2]), np.cos(p[:, 2])], -1)
    a, b = p[:, :2] + d0 * normal, p[:, :2] + d1 * normal
    poly = shapely.Polygon(np.concatenate([a, b[::-1]]))
    return poly if poly.is_valid else poly.buffer(0)


@lru_cache(maxsize=16)
def synthetic_map(route: Route) -> SyntheticMap:
    """The map of ``route`` (cached per route object)."""
    return _build_map(route)


def _build_map(route: Route) -> SyntheticMap:
    tokens: list[str] = []
    types: list[SemanticMapLayer] = []
    polys: list[shapely.Polygon] = []
    route_lanes: list[str] = []
    lights: dict[int, list[str]] = {}
    squares: dict[int, shapely.Polygon] = {}

    def add(poly: shapely.Polygon, kind: SemanticMapLayer) -> str:
        token = str(1000 + len(tokens))
        tokens.append(token)
        types.append(kind)
        polys.append(poly)
        return token

    ref, hw, half_lane = route.reference, route.half_width, LANE_WIDTH_M / 2
    zones = [
        (ji, max(j.s_entry - CROSSWALK_M - 1.0, 0.0), min(j.s_exit + CROSSWALK_M + 1.0, route.length))
        for ji, j in enumerate(route.junctions)
    ]
    # the road between junction zones, in roadblocks of at most ROADBLOCK_M
    cuts = [0.0] + [s for _, a, b in zones for s in (a, b)] + [route.length]
    for a, b in zip(cuts[::2], cuts[1::2]):
        if b - a < 1e-3:
            continue
        n = max(int(math.ceil((b - a) / ROADBLOCK_M)), 1)
        edges = np.linspace(a, b, n + 1)
        for s0, s1 in zip(edges[:-1], edges[1:]):
            add(_band(ref, s0, s1, -hw, 0.0), SemanticMapLayer.ROADBLOCK)
            add(_band(ref, s0, s1, 0.0, hw), SemanticMapLayer.ROADBLOCK)
            for o in route.lane_offsets:
                route_lanes.append(
                    add(_band(ref, s0, s1, o - half_lane, o + half_lane), SemanticMapLayer.LANE)
                )
                add(_band(ref, s0, s1, -o - half_lane, -o + half_lane), SemanticMapLayer.LANE)
    for ji, s0, s1 in zones:
        j = route.junctions[ji]
        u = np.array([np.cos(j.heading), np.sin(j.heading)])
        v = np.array([-u[1], u[0]])
        square = shapely.Polygon(
            [j.center + j.half * (a * u + b * v) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        )
        add(square, SemanticMapLayer.INTERSECTION)
        squares[ji] = square
        # the stop-line and crosswalk stretches before and after the square, reaching JOIN_M into it: the
        # reference's heading at the square's edge already bends into the turn, so a band ending exactly
        # there would leave a thin wedge of road in no polygon
        for a, b in ((s0, min(j.s_entry + JOIN_M, j.s_exit)), (max(j.s_exit - JOIN_M, j.s_entry), s1)):
            if b - a > 1e-3:
                add(_band(ref, a, b, -hw, 0.0), SemanticMapLayer.ROADBLOCK)
                add(_band(ref, a, b, 0.0, hw), SemanticMapLayer.ROADBLOCK)
        connectors = []
        for o in route.lane_offsets:
            connectors.append(
                add(_band(ref, s0, s1, o - half_lane, o + half_lane), SemanticMapLayer.LANE_CONNECTOR)
            )
            add(_band(ref, s0, s1, -o - half_lane, -o + half_lane), SemanticMapLayer.LANE_CONNECTOR)
        route_lanes += connectors
        if j.control == "signal":
            lights[ji] = connectors
        route_arms = [float(np.mod(a, 2 * np.pi)) for a in j.route_arms]
        for arm in j.arms:
            if any(np.isclose(np.mod(arm, 2 * np.pi), a) for a in route_arms):
                continue
            au = np.array([np.cos(arm), np.sin(arm)])
            arm_line = Polyline(np.stack([j.center + j.half * au, j.center + (j.half + 45.0) * au]))
            add(_band(arm_line, 0.0, arm_line.length, -hw, 0.0), SemanticMapLayer.ROADBLOCK)
            add(_band(arm_line, 0.0, arm_line.length, 0.0, hw), SemanticMapLayer.ROADBLOCK)
    for lane in route.lanes:
        if lane.kind != "cross":
            continue
        square = squares[lane.junction]
        strip = shapely.LineString(lane.path.points).buffer(half_lane, cap_style="flat")
        inside, outside = strip.intersection(square), strip.difference(square)
        for part, kind in ((outside, SemanticMapLayer.LANE), (inside, SemanticMapLayer.LANE_CONNECTOR)):
            for g in getattr(part, "geoms", [part]):
                if isinstance(g, shapely.Polygon) and g.area > 0.5:
                    add(g, kind)
    return SyntheticMap(tokens, types, np.array(polys, dtype=object), route_lanes, lights)
