"""The synthetic world (:mod:`lady.synth.world`) behind the runner's :class:`SimWorld` protocol.

A route is fixed by ``(seed, families)``, so every planner meets exactly the same road, traffic and
scenario events; what differs is only how the ego drives (and how the IDM traffic reacts to it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from lady.data.schema import SCENARIO_FAMILIES
from lady.sim.controller import Control, EgoState
from lady.sim.interface import Box, StepInfo
from lady.synth.boxes import POLE_COLOUR
from lady.synth.roads import DRIVABLE_CODES, MARK_WHITE, MARK_YELLOW, SIDEWALK
from lady.synth.world import WHEELBASE_M, EgoControl, World

TRAFFIC_RADIUS_M = 50.0  # "surrounding traffic" for the efficiency metric


@dataclass(frozen=True)
class RouteSpec:
    """One route of the evaluation set."""

    index: int
    seed: int
    families: tuple[str, ...]


def route_specs(
    n_routes: int, seed: int, families: list[str] | tuple[str, ...], families_per_route: int = 1
) -> list[RouteSpec]:
    """``n_routes`` routes cycling through ``families``; route ``i`` has seed ``seed + i`` and the
    ``families_per_route`` families from position ``i`` on, met in sequence."""
    if n_routes < 1:
        raise ValueError(f"sim.routes must be >= 1, got {n_routes}")
    families = tuple(families)
    bad = [f for f in families if f not in SCENARIO_FAMILIES]
    if not families or bad:
        raise ValueError(
            f"sim.families {list(families)} must be a non-empty list of names from {SCENARIO_FAMILIES}"
        )
    if families_per_route < 1:
        raise ValueError(f"sim.families_per_route must be >= 1, got {families_per_route}")
    return [
        RouteSpec(i, seed + i, tuple(families[(i + k) % len(families)] for k in range(families_per_route)))
        for i in range(n_routes)
    ]


class SynthSimWorld:
    """A :class:`lady.synth.world.World` as a :class:`~lady.sim.interface.SimWorld`.

    Args:
        spec: which route.
        profile: the sensor resolution profile of ``observe()`` (the planner's).
    """

    wheelbase = WHEELBASE_M

    def __init__(self, spec: RouteSpec, profile: str = "tiny") -> None:
        self.spec = spec
        self.profile = profile
        self.world = World.from_seed(spec.seed, list(spec.families))
        self.dt = 0.1
        self._start_s = float(self.world.plan.ego_start_s)
        self.route_length_m = float(self.world.goal_s - self._start_s)
        self.tags = tuple(f for f, _, _ in self.world.plan.segments)
        self._steer = 0.0

    @property
    def ego(self) -> EgoState:
        e = self.world.expert
        return EgoState(float(e.pose[0]), float(e.pose[1]), float(e.pose[2]), float(e.v), self._steer)

    def observe(self) -> dict[str, torch.Tensor]:
        return self.world.observe(self.profile)

    def expert_plan(self) -> np.ndarray:
        return self.world.expert_plan()

    def step(self, control: Control | None) -> StepInfo:
        if control is None:  # the world's expert drives
            self._steer = 0.0
            ev = self.world.step(None)
        else:
            self._steer = float(control.steer)
            ev = self.world.step(EgoControl(accel=float(control.accel), steer=float(control.steer)))
        return StepInfo(
            progress_m=float(ev.route_progress) * self.route_length_m,
            lateral_offset_m=float(self.world.expert.d),
            off_road=bool(ev.off_road),
            contacts=[(c.object_id, int(c.object_type)) for c in ev.collisions],
            red_lights=list(ev.red_light),
            traffic_speed=self._traffic_speed(),
        )

    def _traffic_speed(self) -> float:
        traffic = self.world.traffic
        if len(traffic) == 0:
            return float("nan")
        near = np.linalg.norm(traffic.poses()[:, :2] - self.world.expert.pose[:2], axis=1) < TRAFFIC_RADIUS_M
        return float(np.mean(traffic.v[near])) if near.any() else float("nan")

    def boxes(self) -> list[Box]:
        _, types, boxes, _, _, _ = self.world.objects()
        ego = self.world.ego_box()
        out = [Box(*map(float, ego[:5]), kind=-1)]
        out += [Box(*map(float, b[:5]), kind=int(t)) for b, t in zip(boxes, types)]
        # Traffic-light heads in their current colour (poles are left out: grey on grey).
        snap = self.world.snapshot()
        for b, c in zip(snap.extras_boxes, snap.extras_colours):
            if not np.array_equal(c, POLE_COLOUR):
                x, y, h, length, width = map(float, b[:5])
                out.append(Box(x, y, h, 2.0 * length, 2.0 * width, kind=-2, color=tuple(int(v) for v in c)))
        return out

    def centerline(self) -> np.ndarray:
        return np.asarray(self.world.route.reference.points[:, :2], dtype=np.float64)

    def background(self) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """The ground raster as an RGB image (rows = y) and its extent, for :func:`render_frames`."""
        g = self.world.ground
        image = np.full((*g.surface.shape, 3), (196, 214, 170), np.uint8)  # grass
        image[np.isin(g.surface, DRIVABLE_CODES)] = (120, 120, 120)
        image[g.surface == SIDEWALK] = (205, 200, 190)
        image[g.surface == MARK_WHITE] = (235, 235, 235)
        image[g.surface == MARK_YELLOW] = (230, 200, 60)
        nx, ny = g.surface.shape
        extent = (g.x0, g.x0 + nx * g.res, g.y0, g.y0 + ny * g.res)
        return image.transpose(1, 0, 2), extent  # surface is (x, y): imshow wants (y, x)
