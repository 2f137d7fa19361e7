"""Trajectory tracking for closed loop: a kinematic bicycle driven by pure pursuit and a speed PI loop.

The planner speaks at 2 Hz (an (8, 3) plan of poses 0.5 s apart in the ego frame at planning time);
the world ticks at 10 Hz. Between two plans the :class:`TrajectoryTracker` follows the last plan:
pure pursuit on its path for the steering angle, and a PI loop with feed-forward on its speed profile
for the acceleration. Poses are rear-axle poses (as NAVSIM's), which is what pure pursuit assumes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PLAN_INTERVAL_S = 0.5  # NAVSIM pose spacing


@dataclass
class EgoState:
    """Rear-axle pose in the world frame and forward speed."""

    x: float
    y: float
    heading: float  # rad, counter-clockwise
    speed: float  # m/s, >= 0
    steer: float = 0.0  # front wheel angle, rad


@dataclass(frozen=True)
class Control:
    accel: float  # m/s^2
    steer: float  # front wheel angle, rad


def ego_to_world(poses: np.ndarray, ego: EgoState) -> np.ndarray:
    """(N, 3) ego-frame poses (x forward, y left) -> (N, 3) world-frame poses."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    out = np.empty_like(np.asarray(poses, dtype=np.float64))
    out[:, 0] = ego.x + c * poses[:, 0] - s * poses[:, 1]
    out[:, 1] = ego.y + s * poses[:, 0] + c * poses[:, 1]
    out[:, 2] = poses[:, 2] + ego.heading
    return out


def world_to_ego(points: np.ndarray, ego: EgoState) -> np.ndarray:
    """(N, 2+) world-frame points -> (N, 2) in the ego frame."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    dx, dy = points[:, 0] - ego.x, points[:, 1] - ego.y
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


@dataclass
class KinematicBicycle:
    """Rear-axle kinematic bicycle: x' = v cos h, y' = v sin h, h' = v tan(delta) / L, v' = a."""

    wheelbase: float = 2.9
    max_steer: float = 0.6
    max_accel: float = 3.0
    max_decel: float = 8.0

    def step(self, state: EgoState, control: Control, dt: float) -> EgoState:
        accel = float(np.clip(control.accel, -self.max_decel, self.max_accel))
        steer = float(np.clip(control.steer, -self.max_steer, self.max_steer))
        # Integrate with the mean speed over the step so braking to a stop does not overshoot.
        speed = max(state.speed + accel * dt, 0.0)
        v = 0.5 * (state.speed + speed)
        heading = state.heading + v * math.tan(steer) / self.wheelbase * dt
        mid = 0.5 * (state.heading + heading)
        return EgoState(
            x=state.x + v * math.cos(mid) * dt,
            y=state.y + v * math.sin(mid) * dt,
            heading=heading,
            speed=speed,
            steer=steer,
        )


@dataclass
class TrajectoryTracker:
    """Follows a 2 Hz plan at 10 Hz: pure pursuit for steering, PI + feed-forward for speed.

    Call :meth:`set_plan` each time the planner returns, then :meth:`control` at every tick.
    """

    wheelbase: float = 2.9
    lookahead_min_m: float = 3.0
    lookahead_gain_s: float = 0.8  # lookahead distance grows with speed: L = max(min, gain * v)
    speed_lead_s: float = 0.2  # track the plan speed slightly ahead to make up for actuation lag
    kp: float = 1.2
    ki: float = 0.2
    max_accel: float = 3.0
    max_decel: float = 8.0
    max_steer: float = 0.6
    max_steer_rate: float = 0.8  # rad/s: a steering wheel cannot jump
    stop_speed: float = 0.3  # below this the plan is treated as "stand still"

    def __post_init__(self) -> None:
        self._path: np.ndarray | None = None  # (9, 3) world poses, t = 0 ... 4 s
        self._t_plan = 0.0
        self._integral = 0.0

    def reset(self) -> None:
        self._path, self._t_plan, self._integral = None, 0.0, 0.0

    @property
    def path_world(self) -> np.ndarray:
        """(9, 3) the plan in force, world frame, starting at the pose it was made from."""
        if self._path is None:
            raise RuntimeError("the tracker has no plan yet; call set_plan() first")
        return self._path

    def set_plan(self, plan: np.ndarray, ego: EgoState) -> None:
        """Take a new plan.

        Args:
            plan: (8, 3) poses (x, y, heading) at t = 0.5 ... 4.0 s in the ego frame at planning time.
            ego: the ego state the plan was made from.
        """
        plan = np.asarray(plan, dtype=np.float64)
        if plan.shape != (8, 3) or not np.all(np.isfinite(plan)):
            raise ValueError(f"a plan must be a finite (8, 3) array of ego-frame poses, got {plan.shape}")
        start = np.array([[0.0, 0.0, 0.0]])
        self._path = ego_to_world(np.concatenate([start, plan]), ego)  # (9, 3)
        self._t_plan = 0.0

    def _plan_speed(self, t: float) -> tuple[float, float]:
        """Speed and acceleration of the plan's profile at time t since planning."""
        seg = np.linalg.norm(np.diff(self._path[:, :2], axis=0), axis=-1) / PLAN_INTERVAL_S  # (8,)
        t_mid = PLAN_INTERVAL_S * (np.arange(len(seg)) + 0.5)
        v = float(np.interp(t, t_mid, seg))
        dv = float(np.interp(t + 0.05, t_mid, seg) - np.interp(t - 0.05, t_mid, seg)) / 0.1
        return v, dv

    def _lookahead_point(self, ego: EgoState, distance: float) -> np.ndarray:
        """The point ``distance`` metres ahead of the ego's projection on the plan path, ego frame."""
        local = world_to_ego(self._path, ego)  # (9, 2)
        # Extend the path along its last heading so the lookahead point always exists.
        last = self._path[-1]
        tail = np.array([[last[0] + 50.0 * math.cos(last[2]), last[1] + 50.0 * math.sin(last[2])]])
        local = np.concatenate([local, world_to_ego(tail, ego)])  # (10, 2)
        seg = np.diff(local, axis=0)
        seg_len = np.linalg.norm(seg, axis=-1)
        # Project the ego (origin) on each segment, start from the closest one.
        t = np.clip(-(local[:-1] * seg).sum(-1) / np.maximum(seg_len**2, 1e-9), 0.0, 1.0)
        proj = local[:-1] + t[:, None] * seg
        i = int(np.argmin(np.linalg.norm(proj, axis=-1)))
        remaining = distance
        point, offset = proj[i], t[i] * seg_len[i]
        while i < len(seg):
            room = seg_len[i] - offset
            if room >= remaining:
                return point + remaining * seg[i] / max(seg_len[i], 1e-9)
            remaining -= room
            i, offset = i + 1, 0.0
            point = local[i] if i < len(local) else point
        return local[-1]

    def control(self, ego: EgoState, dt: float) -> Control:
        """The control for one tick of length ``dt``; advances the tracker's clock by ``dt``."""
        if self._path is None:
            raise RuntimeError("TrajectoryTracker.control() called before set_plan(); give it a plan first")
        v_ref, a_ff = self._plan_speed(self._t_plan + self.speed_lead_s)
        self._t_plan += dt
        if v_ref < self.stop_speed:
            v_ref, a_ff = 0.0, 0.0
        error = v_ref - ego.speed
        self._integral = float(np.clip(self._integral + error * dt, -2.0, 2.0))
        accel = a_ff + self.kp * error + self.ki * self._integral
        if v_ref == 0.0:
            # Hold the car at a stop instead of creeping on the integral term.
            self._integral = 0.0
            # Proportional braking alone only approaches zero; finish the stop once slow.
            accel = min(accel, -ego.speed / dt if ego.speed < 0.5 else 0.0)
        accel = float(np.clip(accel, -self.max_decel, self.max_accel))

        lookahead = max(self.lookahead_min_m, self.lookahead_gain_s * ego.speed)
        target = self._lookahead_point(ego, lookahead)
        alpha = math.atan2(target[1], max(target[0], 1e-3))
        steer = math.atan(2.0 * self.wheelbase * math.sin(alpha) / lookahead)
        if v_ref == 0.0 and ego.speed < 0.1:
            steer = ego.steer  # standing: keep the wheel where it is
        max_delta = self.max_steer_rate * dt
        steer = float(np.clip(steer, ego.steer - max_delta, ego.steer + max_delta))
        return Control(accel=accel, steer=float(np.clip(steer, -self.max_steer, self.max_steer)))
