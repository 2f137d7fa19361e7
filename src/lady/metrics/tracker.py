"""From 2 Hz candidate poses to 41 ego states at 10 Hz: linear interpolation, optionally tracked by a
kinematic bicycle model.

NAVSIM (its PDM pipeline, steps 2-4) prepends the current ego state, interpolates the
poses linearly, and simulates them with an LQR tracker on a kinematic bicycle model. ``interpolate_states``
is the ``tracker="none"`` path (score the interpolated poses themselves); ``bicycle_rollout`` replaces the
LQR controller with pure pursuit + proportional speed control on the same bicycle model (deviations are
listed at the function).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from lady.metrics.geometry import PACIFICA, VehicleParameters, wrap_angle

STATE_DT = 0.1  # 10 Hz, NAVSIM's simulation interval
NUM_STATES = 41  # t = 0.0 ... 4.0 s
POSE_DT = 0.5  # candidates are 2 Hz


@dataclass
class EgoStates:
    """Ego rear-axle states over time; every field is (B, M, T).

    speed is the magnitude of the rear-axle velocity; a_lon / a_lat are body-frame accelerations.
    """

    x: Tensor
    y: Tensor
    heading: Tensor
    speed: Tensor
    a_lon: Tensor
    a_lat: Tensor

    @property
    def position(self) -> Tensor:
        return torch.stack([self.x, self.y], dim=-1)  # (B, M, T, 2)


@lru_cache(maxsize=8)
def _interp_matrix(num_poses: int, steps_per_pose: int) -> Tensor:
    """(T, num_poses + 1) linear-interpolation weights from knots at t = 0, 0.5, ... to 10 Hz states."""
    t = num_poses * steps_per_pose + 1
    w = np.zeros((t, num_poses + 1))
    for k in range(t):
        j, r = divmod(k, steps_per_pose)
        if j >= num_poses:
            w[k, num_poses] = 1.0
        else:
            w[k, j] = 1.0 - r / steps_per_pose
            w[k, j + 1] = r / steps_per_pose
    # Cached: a normal tensor even when first built under the scorer's inference mode.
    with torch.inference_mode(False):
        return torch.from_numpy(w)


def interpolate_poses(trajectories: Tensor) -> Tensor:
    """Prepend the origin pose and interpolate linearly (heading unwrapped) to 10 Hz.

    trajectories (B, M, P, 3) at t = 0.5 ... P / 2 s in the rear-axle frame -> (B, M, 5 P + 1, 3).
    """
    b, m, p, _ = trajectories.shape
    knots = torch.cat([trajectories.new_zeros(b, m, 1, 3), trajectories], dim=2)  # (B, M, P + 1, 3)
    step = wrap_angle(torch.diff(knots[..., 2], dim=-1))
    heading = torch.cat([knots[..., :1, 2], torch.cumsum(step, dim=-1)], dim=-1)  # unwrapped
    knots = torch.cat([knots[..., :2], heading.unsqueeze(-1)], dim=-1)
    w = _interp_matrix(p, round(POSE_DT / STATE_DT)).to(trajectories)  # (T, P + 1)
    return torch.einsum("tp,bmpc->bmtc", w, knots)  # (B, M, T, 3)


def _interpolate_channels(trajectories: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``interpolate_poses`` as three contiguous (B, M, 5 P + 1) tensors x, y, heading."""
    b, m, p, _ = trajectories.shape
    knots = torch.cat([trajectories.new_zeros(b, m, 1, 3), trajectories], dim=2)  # (B, M, P + 1, 3)
    step = wrap_angle(torch.diff(knots[..., 2], dim=-1))
    heading = torch.cat([knots[..., :1, 2], torch.cumsum(step, dim=-1)], dim=-1)  # unwrapped
    knots = torch.stack([knots[..., 0], knots[..., 1], heading])  # (3, B, M, P + 1)
    w = _interp_matrix(p, round(POSE_DT / STATE_DT)).to(trajectories)  # (T, P + 1)
    x, y, h = knots @ w.T  # (B, M, T) each
    return x, y, h


def interpolate_states(trajectories: Tensor, ego_dynamics: Tensor) -> EgoStates:
    """``tracker="none"``: the interpolated poses with finite-difference dynamics.

    trajectories (B, M, 8, 3); ego_dynamics (B, 4) = [vx, vy, ax, ay] at t = 0 -> EgoStates (B, M, 41).
    State 0 carries the measured velocity and acceleration; state k >= 1 the backward difference over
    (k - 1, k). Lateral acceleration is v_lon * yaw rate (the centripetal term), so a tight turn at speed
    fails comfort as it would after tracking.
    """
    x, y, h = _interpolate_channels(trajectories)  # (B, M, T) each
    b, m, t = x.shape
    dyn = ego_dynamics[:, None, None, :].expand(b, m, 1, 4)  # (B, M, 1, 4)
    # Velocities over (k - 1, k) in the world frame; state 0 carries the measured one (ego frame).
    vx = torch.cat([dyn[..., 0], torch.diff(x, dim=2) / STATE_DT], dim=2)
    vy = torch.cat([dyn[..., 1], torch.diff(y, dim=2) / STATE_DT], dim=2)
    cos, sin = torch.cos(h), torch.sin(h)
    v_lon = vx * cos + vy * sin
    speed = torch.hypot(vx, vy)
    a_lon = torch.cat([dyn[..., 0, 2:3], torch.diff(v_lon, dim=2) / STATE_DT], dim=2)
    yaw_rate = torch.cat([h.new_zeros(b, m, 1), torch.diff(h, dim=2) / STATE_DT], dim=2)
    a_lat = v_lon * yaw_rate
    a_lat = torch.cat([dyn[..., 0, 3:4], a_lat[..., 1:]], dim=2)
    return EgoStates(x=x, y=y, heading=h, speed=speed, a_lon=a_lon, a_lat=a_lat)


@dataclass(frozen=True)
class BicycleConfig:
    """Pure-pursuit + P speed tracker on NAVSIM's kinematic bicycle (Pacifica, 10 Hz)."""

    max_steer: float = torch.pi / 3  # NAVSIM's max steering angle
    accel_time_constant: float = 0.2  # NAVSIM's first-order lag on acceleration
    steer_time_constant: float = 0.05  # and on steering angle
    lookahead_time: float = 1.0  # pure-pursuit look-ahead distance = max(min, v * time)
    min_lookahead: float = 3.0
    speed_gain: float = 2.0  # 1/s: acceleration per m/s of speed error
    position_gain: float = 1.0  # 1/s^2: acceleration per metre of along-track position error
    max_accel: float = 4.0  # physical limits (wider than the comfort bounds, so discomfort still shows)
    max_decel: float = 8.0


def _point_at_arc(
    points: Tensor, arc: Tensor, query: Tensor, table: tuple[Tensor, Tensor] | None = None
) -> Tensor:
    """Point at arc length `query` on polylines, extrapolated along the last segment's direction.

    points (N, T, 2), arc (N, T) non-decreasing, query (N,) -> (N, 2). table: ``_arc_table(points, arc)``
    when the same polylines are queried repeatedly.
    """
    n, t, _ = points.shape
    table = _arc_table(points, arc) if table is None else table
    idx = torch.searchsorted(arc, query.unsqueeze(-1)).squeeze(-1).clamp_(1, t - 1)  # (N,)
    # Flat rows of (N, T) with index_select (faster on CPU than two-dimensional indexing).
    row1 = idx.add_(table[1])
    start, end = table[0].index_select(0, row1 - 1), table[0].index_select(0, row1)  # (N, 3) arc, x, y
    seg = (end[:, 0] - start[:, 0]).clamp_min(1e-6)
    r = (query - start[:, 0]) / seg  # > 1 past the end: extrapolate
    return start[:, 1:] + r.unsqueeze(-1) * (end[:, 1:] - start[:, 1:])


def _arc_table(points: Tensor, arc: Tensor) -> tuple[Tensor, Tensor]:
    """(N T, 3) rows of (arc, x, y) and the (N,) offsets of each polyline's first row."""
    n, t, _ = points.shape
    rows = torch.cat([arc.unsqueeze(-1), points], dim=-1).reshape(n * t, 3)
    return rows, torch.arange(0, n * t, t, device=points.device)


def bicycle_rollout(
    trajectories: Tensor,
    ego_dynamics: Tensor,
    vehicle: VehicleParameters = PACIFICA,
    config: BicycleConfig | None = None,
) -> EgoStates:
    """``tracker="bicycle"``: track the interpolated reference with a kinematic bicycle model.

    trajectories (B, M, 8, 3); ego_dynamics (B, 4) -> EgoStates (B, M, 41). Vectorised over B * M,
    a Python loop over the 40 time steps only.

    Deviations from NAVSIM's ``PDMSimulator`` (BatchLQRTracker + BatchKinematicBicycleModel):
    - pure pursuit (look-ahead on the reference path's arc length) instead of the lateral LQR, and
      a P controller on speed and along-track position instead of the longitudinal LQR; no stopping
      controller below 0.2 m/s (the P law already brings the ego to rest);
    - the ego starts with zero steering angle and never reverses (speed clipped at 0);
    - the reference speed is the interpolated path's own (NAVSIM's tracker also ignores the reference
      velocities and re-derives them from the poses).
    The lags (0.2 s on acceleration, 0.05 s on steering) and the steering limit follow NAVSIM.
    """
    cfg = config or BicycleConfig()
    ref = interpolate_poses(trajectories)  # (B, M, T, 3)
    b, m, t, _ = ref.shape
    n = b * m
    ref = ref.reshape(n, t, 3)
    ref_xy = ref[..., :2]
    seg = torch.linalg.vector_norm(torch.diff(ref_xy, dim=1), dim=-1)  # (N, T-1)
    arc = torch.cat([ref.new_zeros(n, 1), torch.cumsum(seg, dim=1)], dim=1)  # (N, T)
    ref_speed = torch.cat([seg, seg[:, -1:]], dim=1) / STATE_DT  # (N, T): speed over (k, k+1)
    dyn = ego_dynamics.repeat_interleave(m, dim=0)  # (N, 4)

    dt, wb = STATE_DT, vehicle.wheel_base
    x, y, h = ref.new_zeros(n), ref.new_zeros(n), ref.new_zeros(n)
    v = torch.linalg.vector_norm(dyn[:, :2], dim=-1)
    accel = dyn[:, 2].clone()
    steer = ref.new_zeros(n)
    progress = ref.new_zeros(n)  # arc position of the ego along the reference
    out = {k: [] for k in ("x", "y", "heading", "speed", "a_lon", "a_lat")}
    tan_steer = torch.tan(steer)
    table = _arc_table(ref_xy, arc)
    for k in range(t):
        yaw_rate = v * tan_steer / wb
        for key, val in zip(out, (x, y, h, v, accel, v * yaw_rate)):
            out[key].append(val)
        if k == t - 1:
            break
        # Longitudinal: reach the reference speed of the next interval, correcting the along-track lag.
        ahead = progress + v * dt  # the arc position after this step
        pos_err = arc[:, k + 1] - ahead
        ideal_accel = cfg.speed_gain * (ref_speed[:, k + 1] - v) + cfg.position_gain * pos_err
        ideal_accel = ideal_accel.clamp(-cfg.max_decel, cfg.max_accel)
        # Lateral: pure pursuit towards the reference point one look-ahead distance ahead.
        lookahead = torch.clamp(v * cfg.lookahead_time, min=cfg.min_lookahead)
        target = _point_at_arc(ref_xy, arc, progress + lookahead, table)  # (N, 2)
        dx, dy = target[:, 0] - x, target[:, 1] - y
        cos_h, sin_h = torch.cos(h), torch.sin(h)
        local_y = dy * cos_h - dx * sin_h
        dist2 = (dx * dx + dy * dy).clamp_min_(1e-6)
        ideal_steer = torch.atan(2.0 * wb * local_y / dist2).clamp(-cfg.max_steer, cfg.max_steer)
        # NAVSIM's first-order actuator lags, then forward-Euler propagation of the bicycle model.
        accel = accel + dt / (dt + cfg.accel_time_constant) * (ideal_accel - accel)
        steer = steer + dt / (dt + cfg.steer_time_constant) * (ideal_steer - steer)
        x = x + v * cos_h * dt
        y = y + v * sin_h * dt
        tan_steer = torch.tan(steer)
        h = h + v * tan_steer / wb * dt
        progress = ahead
        v_next = (v + accel * dt).clamp_min(0.0)
        accel = torch.where(v_next <= 0.0, (v_next - v) / dt, accel)
        v = v_next
    states = {key: torch.stack(vals, dim=1).reshape(b, m, t) for key, vals in out.items()}
    return EgoStates(**states)


# ---------------------------------------------------------------------- tracker="lqr"
@dataclass(frozen=True)
class LQRConfig:
    """NAVSIM's ``PDMSimulator`` settings: its LQR tracker's weights and horizon, the profile fit's penalties,
    the stopping controller, and the kinematic bicycle's steering limit and actuator lags (10 Hz)."""

    q_longitudinal: float = 10.0  # weight of the speed error at the end of the horizon
    r_longitudinal: float = 1.0  # weight of the acceleration
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
    r_lateral: float = 1.0  # weight of the steering rate
    horizon: int = 10  # look-ahead steps
    jerk_penalty: float = 1e-4  # speed profile fit
    curvature_rate_penalty: float = 1e-2  # curvature profile fit
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5  # P controller on speed when both the ego and the reference are slow
    stopping_speed: float = 0.2
    max_steer: float = math.pi / 3
    accel_time_constant: float = 0.2
    steer_time_constant: float = 0.05


@lru_cache(maxsize=8)
def _profile_matrices(num_steps: int, dt: float, jerk_penalty: float) -> tuple[Tensor, Tensor, Tensor]:
    """Constant matrices of the profile fits over ``num_steps`` displacements (float64):

    - ``W`` (S, S): a displacement's dependence on [v0, a_0 .. a_{S-2}] (row i: dt, then dt^2 for the
      accelerations before step i); the curvature fit uses the same shape scaled by the speed;
    - ``speed_map`` (S, S): projected displacements -> the fitted speed profile (the regularised least
      squares of the speed fit, whose normal matrix does not depend on the headings, composed with the
      integration of the accelerations);
    - ``integrate`` (S, S): [x0, rates] -> the integrated profile x0 + dt * cumsum(rates).
    """
    s = num_steps
    w = np.zeros((s, s))
    w[:, 0] = dt
    for i in range(s):
        w[i, 1 : i + 1] = dt * dt
    # The "jerk" penalty matrix as NAVSIM's fit ends up with it: its banded-difference helper writes the
    # -1 diagonal over the +1 one, leaving -1 on each row's acceleration and a single +1 at the end of
    # the last row; in effect it penalises the accelerations themselves. Kept, to track as NAVSIM does.
    jerk = np.zeros((s - 2, s))
    for r in range(s - 2):
        jerk[r, r + 1] = -1.0
    jerk[s - 3, s - 1] = 1.0
    fit = np.linalg.pinv(w.T @ w + jerk_penalty * jerk.T @ jerk) @ w.T
    integrate = np.zeros((s, s))
    integrate[:, 0] = 1.0
    for k in range(s):
        integrate[k, 1 : k + 1] = dt
    with torch.inference_mode(False):
        return torch.from_numpy(w), torch.from_numpy(integrate @ fit), torch.from_numpy(integrate)


def _reference_profiles(ref: Tensor, dt: float, cfg: LQRConfig) -> tuple[Tensor, Tensor]:
    """Speed and curvature profiles (N, T - 1) fitted to reference poses (N, T, 3), float64.

    Speed: least squares of the displacements along the headings by an initial speed and accelerations,
    with a jerk penalty. Curvature: least squares of the heading changes by speed x curvature, with a
    curvature-rate penalty (a batched linear solve: its normal matrix depends on the speeds).
    """
    n, t, _ = ref.shape
    s = t - 1
    w, speed_map, integrate = (m.to(ref.device) for m in _profile_matrices(s, dt, cfg.jerk_penalty))
    d = torch.diff(ref, dim=1)
    h = ref[:, :-1, 2]
    along = d[..., 0] * torch.cos(h) + d[..., 1] * torch.sin(h)  # (N, S)
    speed = along @ speed_map.T  # (N, S)
    dh = wrap_angle(d[..., 2])
    a = speed.unsqueeze(-1) * w  # (N, S, S): diag(speed) @ W
    penalty = torch.full((s,), cfg.curvature_rate_penalty, dtype=ref.dtype, device=ref.device)
    penalty[0] = cfg.initial_curvature_penalty
    normal = a.transpose(1, 2) @ a + torch.diag(penalty)
    rhs = (a.transpose(1, 2) @ dh.unsqueeze(-1)).squeeze(-1)
    x = torch.linalg.solve(normal, rhs)
    curvature = x @ integrate.T
    return speed, curvature


def lqr_rollout(
    trajectories: Tensor,
    ego_dynamics: Tensor,
    vehicle: VehicleParameters = PACIFICA,
    config: LQRConfig | None = None,
) -> EgoStates:
    """``tracker="lqr"``: NAVSIM's ``PDMSimulator`` (LQR tracker + kinematic bicycle, 10 Hz), batched.

    trajectories (B, M, 8, 3); ego_dynamics (B, 4) = [vx, vy, ax, ay] -> EgoStates (B, M, 41). Computed in
    float64; a Python loop over the 40 steps, everything else vectorised over B * M.

    The reference is the interpolated candidate (``interpolate_poses``). Once per candidate its speed and
    curvature profiles are fitted (``_reference_profiles``). At each step the tracker picks an acceleration
    that minimises the speed error against the profile ``horizon`` steps ahead (one-step LQR with the
    acceleration held), then simulates the linearised lateral error dynamics (lateral error, heading
    error, steering angle; speed from that acceleration, curvature from the profile) over the horizon
    and picks the steering rate that minimises the weighted final error (one-step LQR). When both the
    ego and the reference speed are below ``stopping_speed`` a P controller on speed takes over (no
    steering). The bicycle applies the commands through first-order lags and integrates with forward
    Euler. The initial steering angle is the one that gives the measured yaw rate (a_y / v_x), as the
    synthetic scenes' ``EgoState`` sets it; after the first state the lateral acceleration is 0, as in
    NAVSIM's simulated states (its model reports only the longitudinal one).
    """
    cfg = config or LQRConfig()
    dt, wb = STATE_DT, vehicle.wheel_base
    out_dtype = trajectories.dtype
    ref = interpolate_poses(trajectories.double())  # (B, M, T, 3)
    b, m, t, _ = ref.shape
    n = b * m
    ref = ref.reshape(n, t, 3)
    speed_prof, curv_prof = _reference_profiles(ref, dt, cfg)  # (N, T - 1)
    last = t - 2  # the last profile index
    dyn = ego_dynamics.double().repeat_interleave(m, dim=0)  # (N, 4)

    x, y, h = ref.new_zeros(n), ref.new_zeros(n), ref.new_zeros(n)
    v = dyn[:, 0].clone()
    accel = dyn[:, 2].clone()
    moving = v.abs() > 0.1
    steer = torch.where(
        moving, torch.atan(wb * dyn[:, 3] / torch.where(moving, v * v, torch.ones_like(v))), 0.0
    )
    steer = steer.clamp(-cfg.max_steer, cfg.max_steer)
    q_e, q_h, _ = cfg.q_lateral
    hor = cfg.horizon
    ks = torch.arange(hor, device=ref.device, dtype=ref.dtype)
    xs, ys, hs, vs, acc = [x], [y], [h], [v], [accel]
    for i in range(t - 1):
        # tracking errors against the reference pose of this step
        rx, ry, rh = ref[:, i, 0], ref[:, i, 1], ref[:, i, 2]
        sin_r, cos_r = torch.sin(rh), torch.cos(rh)
        lat_err = -(x - rx) * sin_r + (y - ry) * cos_r
        head_err = wrap_angle(h - rh)
        j = min(i + hor, last)
        v_ref = speed_prof[:, j]
        # longitudinal: speed after the horizon with the acceleration held = v + (hor dt) a
        gain = hor * dt
        a_cmd = (
            -gain * cfg.q_longitudinal * (v - v_ref) / (gain * gain * cfg.q_longitudinal + cfg.r_longitudinal)
        )
        # lateral: simulate the linearised error dynamics with no input (z) and a unit input (r)
        idx = torch.clamp(i + ks.long(), max=last)
        kappa = curv_prof.index_select(1, idx)  # (N, hor)
        v_k = v.unsqueeze(1) + ks * dt * a_cmd.unsqueeze(1)  # (N, hor)
        z = [lat_err, head_err, steer]
        r = [torch.zeros_like(v), torch.zeros_like(v), torch.zeros_like(v)]
        for k in range(hor):
            vk = v_k[:, k]
            z = [z[0] + vk * dt * z[1], z[1] + vk * dt / wb * z[2] - vk * kappa[:, k] * dt, z[2]]
            r = [r[0] + vk * dt * r[1], r[1] + vk * dt / wb * r[2], r[2] + dt]
        z[1], z[2] = wrap_angle(z[1]), wrap_angle(z[2])
        steer_rate = -(q_e * r[0] * z[0] + q_h * r[1] * z[1]) / (
            q_e * r[0] ** 2 + q_h * r[1] ** 2 + cfg.r_lateral
        )
        stop = (v_ref <= cfg.stopping_speed) & (v <= cfg.stopping_speed)
        a_cmd = torch.where(stop, -cfg.stopping_gain * (v - v_ref), a_cmd)
        steer_rate = torch.where(stop, torch.zeros_like(steer_rate), steer_rate)
        # kinematic bicycle: first-order lags on the commands, then forward Euler
        accel = accel + dt / (dt + cfg.accel_time_constant) * (a_cmd - accel)
        steer_target = steer + dt * steer_rate
        steer_lagged = steer + dt / (dt + cfg.steer_time_constant) * (steer_target - steer)
        x = x + dt * v * torch.cos(h)
        y = y + dt * v * torch.sin(h)
        h = h + dt * v * torch.tan(steer) / wb
        v = v + dt * accel
        steer = steer_lagged.clamp(-cfg.max_steer, cfg.max_steer)
        for lst, val in zip((xs, ys, hs, vs, acc), (x, y, h, v, accel)):
            lst.append(val)
    a_lat = torch.zeros(n, t, dtype=ref.dtype, device=ref.device)
    a_lat[:, 0] = dyn[:, 3]
    fields = {
        "x": torch.stack(xs, 1),
        "y": torch.stack(ys, 1),
        "heading": torch.stack(hs, 1),
        "speed": torch.stack(vs, 1).abs(),
        "a_lon": torch.stack(acc, 1),
        "a_lat": a_lat,
    }
    return EgoStates(**{k: v.reshape(b, m, t).to(out_dtype) for k, v in fields.items()})
