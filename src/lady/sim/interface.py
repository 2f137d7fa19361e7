"""What the closed-loop runner needs from a world and from a planner.

The runner only talks to these two protocols; :mod:`lady.sim.synth_world` adapts the synthetic world
to :class:`SimWorld`, and :mod:`lady.sim.planners` implements :class:`Planner` for LADY, the expert
and the baselines. Tests drive the runner with small hand-made worlds through the same protocol.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from lady.sim.controller import Control, EgoState


@dataclass
class StepInfo:
    """What happened during one 10 Hz tick of the world."""

    progress_m: float  # ego progress along the route centerline since the route start
    lateral_offset_m: float  # signed distance of the ego from the route centerline
    off_road: bool  # ego footprint left the drivable area
    contacts: list[tuple[int, int]] = field(default_factory=list)  # (actor id, ObjectType) touching the ego
    red_lights: list[int] = field(default_factory=list)  # lights whose stop line the ego crossed at red
    traffic_speed: float = float("nan")  # mean speed of surrounding vehicles, NaN if none


@dataclass
class Box:
    """An oriented box in the world frame (for rendering)."""

    x: float
    y: float
    heading: float
    length: float
    width: float
    kind: int  # ObjectType, -1 for the ego, -2 for scenery (traffic-light heads)
    color: tuple[int, int, int] | None = None  # RGB for scenery; actors are coloured by kind


@runtime_checkable
class SimWorld(Protocol):
    """A steppable world with an externally controlled ego."""

    dt: float  # seconds per tick (0.1)
    route_length_m: float
    tags: tuple[str, ...]  # scenario families met along the route, in order

    @property
    def ego(self) -> EgoState: ...

    def observe(self) -> dict[str, torch.Tensor]:
        """This frame's sensors: ``camera_feature`` (3, H, W), ``lidar_feature`` (1, H, W),
        ``status_feature`` (8,) as in ``transfuser_feature.gz``."""
        ...

    def expert_plan(self) -> np.ndarray:
        """(8, 3) the privileged expert's plan from the current state, ego frame."""
        ...

    def step(self, control: Control | None) -> StepInfo:
        """Advance one tick with the ego following ``control`` (``None``: the world's own expert
        drives); other actors react (IDM)."""
        ...

    def boxes(self) -> list[Box]:
        """Every actor's box (ego included, ``kind == -1``) for rendering."""
        ...

    def centerline(self) -> np.ndarray:
        """(N, 2) the whole route's centerline in the world frame (for rendering)."""
        ...


class Planner(Protocol):
    """A closed-loop planner: one plan per 0.5 s frame."""

    name: str
    uses_sensors: bool  # False: plan() ignores ``frame`` and the runner passes {} (privileged planners)
    drives_itself: bool  # True: the world's own expert drives the ego; plans are only recorded

    def reset(self) -> None:
        """Forget everything: a new route begins."""
        ...

    def plan(self, frame: dict[str, torch.Tensor], world: SimWorld) -> np.ndarray:
        """(8, 3) ego-frame poses at 0.5 ... 4.0 s from this frame's sensors (``world`` is for
        privileged planners such as the expert only)."""
        ...
