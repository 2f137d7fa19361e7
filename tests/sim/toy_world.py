"""A straight two-lane road implementing the SimWorld protocol, for runner and metric tests.

Small enough to reason about exactly: the route runs along +x from 0 to ``length`` in the right lane
(y = 0); an optional traffic car drives in the left lane at constant speed; an optional static box
sits in the ego lane; an optional traffic light at ``light_x`` is red until ``green_at_s``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from lady.data.schema import ObjectType
from lady.sim.controller import Control, EgoState, KinematicBicycle, TrajectoryTracker
from lady.sim.interface import Box, StepInfo

EGO_LENGTH, EGO_WIDTH, EGO_REAR_TO_CENTER = 4.9, 2.0, 1.4


class ToyWorld:
    dt = 0.1

    def __init__(
        self,
        length: float = 120.0,
        ego_speed: float = 8.0,
        cruise: float = 8.0,
        traffic_speed: float | None = 8.0,
        obstacle_x: float | None = None,
        light_x: float | None = None,
        green_at_s: float = 0.0,
        tags: tuple[str, ...] = ("car_following",),
    ) -> None:
        self.route_length_m = length
        self.tags = tags
        self.cruise = cruise
        self._ego = EgoState(0.0, 0.0, 0.0, ego_speed)
        self._bike = KinematicBicycle()
        self._autopilot = TrajectoryTracker()  # drives the ego on step(None)
        self._t = 0.0
        self.traffic = None if traffic_speed is None else [5.0, 3.5, traffic_speed]  # x, y, speed
        self.obstacle_x = obstacle_x
        self.light_x, self.green_at_s = light_x, green_at_s

    @property
    def ego(self) -> EgoState:
        return self._ego

    def _front(self) -> float:
        return self._ego.x + EGO_REAR_TO_CENTER + EGO_LENGTH / 2

    def observe(self) -> dict[str, torch.Tensor]:
        status = torch.zeros(8)
        status[1] = 1.0
        status[4] = self._ego.speed
        return {
            "camera_feature": torch.zeros(3, 8, 32),
            "lidar_feature": torch.zeros(1, 8, 8),
            "status_feature": status,
        }

    def expert_plan(self) -> np.ndarray:
        """Cruise in the lane, braking at 2 m/s^2 for the obstacle or a red light ahead."""
        stops = []
        if self.obstacle_x is not None:
            stops.append(self.obstacle_x - 2.5)
        if self.light_x is not None and self._t < self.green_at_s:
            stops.append(self.light_x)
        x, v, out = 0.0, self._ego.speed, []
        for _ in range(8):
            for _ in range(5):
                gap = min([s - (self._ego.x + x) - EGO_LENGTH for s in stops], default=1e9)
                v_max = math.sqrt(2 * 2.0 * max(gap, 0.0))
                target = min(self.cruise, v_max)
                v = float(np.clip(target, v - 0.3, v + 0.2))
                x += v * 0.1
            out.append([x, -self._ego.y, -self._ego.heading])
        return np.asarray(out)

    def _contacts(self) -> list[tuple[int, int]]:
        cx = self._ego.x + EGO_REAR_TO_CENTER * math.cos(self._ego.heading)
        cy = self._ego.y + EGO_REAR_TO_CENTER * math.sin(self._ego.heading)
        out = []
        if self.obstacle_x is not None and abs(cx - self.obstacle_x) < (EGO_LENGTH + 1.0) / 2 and abs(cy) < 2:
            out.append((7, int(ObjectType.STATIC)))
        if self.traffic is not None:
            tx, ty, _ = self.traffic
            if abs(cx - tx) < EGO_LENGTH and abs(cy - ty) < EGO_WIDTH:
                out.append((1, int(ObjectType.VEHICLE)))
        return out

    def step(self, control: Control | None) -> StepInfo:
        front_before = self._front()
        if control is None:
            if round(self._t / self.dt) % 5 == 0:
                self._autopilot.set_plan(self.expert_plan(), self._ego)
            control = self._autopilot.control(self._ego, self.dt)
        self._ego = self._bike.step(self._ego, control, self.dt)
        self._t += self.dt
        if self.traffic is not None:
            self.traffic[0] += self.traffic[2] * self.dt
        red = (
            self.light_x is not None
            and self._t < self.green_at_s
            and front_before <= self.light_x < self._front()
        )
        near = self.traffic is not None and abs(self.traffic[0] - self._ego.x) < 50.0
        return StepInfo(
            progress_m=self._ego.x,
            lateral_offset_m=self._ego.y,
            off_road=abs(self._ego.y) > 3.0,
            contacts=self._contacts(),
            red_lights=[0] if red else [],
            traffic_speed=self.traffic[2] if near else float("nan"),
        )

    def boxes(self) -> list[Box]:
        e = self._ego
        out = [Box(e.x, e.y, e.heading, EGO_LENGTH, EGO_WIDTH, -1)]
        if self.traffic is not None:
            out.append(Box(self.traffic[0], self.traffic[1], 0.0, 4.5, 1.9, int(ObjectType.VEHICLE)))
        if self.obstacle_x is not None:
            out.append(Box(self.obstacle_x, 0.0, 0.0, 1.0, 1.0, int(ObjectType.STATIC)))
        return out

    def centerline(self) -> np.ndarray:
        xs = np.arange(0.0, self.route_length_m + 1.0)
        return np.stack([xs, np.zeros_like(xs)], -1)
