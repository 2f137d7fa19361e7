"""Closed-loop planners that need no checkpoint: the privileged expert and the simple baselines.

LADY itself is adapted in :mod:`lady.sim.lady_planner`. Every planner implements
:class:`~lady.sim.interface.Planner`.
"""

from __future__ import annotations

import numpy as np
import torch

from lady.data.schema import NUM_POSES
from lady.metrics.baselines import ConstantVelocityPlanner as BaselineConstantVelocity
from lady.sim.interface import SimWorld


class ExpertPlanner:
    """The world's privileged expert: the upper bound of the closed-loop table.

    By default the expert drives the ego with the world's own policy (``drives_itself``), like a
    simulator's autopilot; ``tracked=True`` instead sends its 2 Hz plans through the same tracking
    controller as every other planner, which measures what tracking costs.
    """

    uses_sensors = False

    def __init__(self, tracked: bool = False) -> None:
        self.drives_itself = not tracked
        self.name = "expert_tracked" if tracked else "expert"

    def reset(self) -> None:
        pass

    def plan(self, frame: dict[str, torch.Tensor], world: SimWorld) -> np.ndarray:
        return np.asarray(world.expert_plan(), dtype=np.float64)


class ConstantVelocityPlanner:
    """The open-loop baseline in the loop: NAVSIM's ConstantVelocityAgent (straight ahead at the speed
    |(vx, vy)| of the status feature, :class:`lady.metrics.baselines.ConstantVelocityPlanner`)."""

    name = "constant_velocity"
    uses_sensors = True
    drives_itself = False

    def __init__(self) -> None:
        self.rule = BaselineConstantVelocity()

    def reset(self) -> None:
        pass

    def plan(self, frame: dict[str, torch.Tensor], world: SimWorld) -> np.ndarray:
        status = frame["status_feature"].detach().double().cpu()  # (8,)
        with torch.no_grad():
            return self.rule(status[None])[0].numpy()  # (8, 3) float64


class StandStillPlanner:
    """Never moves: the lower bound of route completion."""

    name = "stand_still"
    uses_sensors = False
    drives_itself = False

    def reset(self) -> None:
        pass

    def plan(self, frame: dict[str, torch.Tensor], world: SimWorld) -> np.ndarray:
        return np.zeros((NUM_POSES, 3))
