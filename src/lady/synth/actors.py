"""Actors of the synthetic world: lane-following IDM vehicles, scripted pedestrians, static objects.

Vehicles are a struct of arrays so one 10 Hz step is a handful of vectorised numpy calls:
each vehicle follows its lane with IDM behind the nearest object in its forward corridor
(vehicles, the ego, pedestrians, static objects) and stops at stop lines when its light is not
green or, on the minor road of a priority junction, when cross traffic is near.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lady.data.schema import ObjectType
from lady.synth.geometry import to_local
from lady.synth.roads import Route

DT = 0.1  # simulation step, s (10 Hz)
IDM_T, IDM_S0, IDM_A, IDM_B = 1.4, 2.0, 1.5, 2.5
CORRIDOR_HALF_M = 1.6
VEHICLE_HEIGHT_M = 1.6
PED_SIZE_M = (0.6, 0.6, 1.75)
LIGHT_HEAD_Z = (4.0, 5.0)

# Camera colours of object kinds (vehicles get a per-vehicle body colour).
CAR_COLOURS = np.array(
    [
        [200, 30, 30],
        [30, 60, 190],
        [220, 220, 225],
        [25, 25, 28],
        [40, 140, 60],
        [230, 170, 20],
        [120, 120, 130],
    ],
    dtype=np.uint8,
)
PED_COLOUR = np.array([150, 40, 170], dtype=np.uint8)
STATIC_COLOUR = np.array([255, 110, 0], dtype=np.uint8)


# A signalised junction where the route turns left gives the route a protected phase: the oncoming
# cross traffic (stop-line axis 2) sees red for the first seconds of the route's green, so a left turn
# from a standstill can clear its lanes before it moves (the ego would otherwise find no gap in a dense
# stream; there is no box to wait in).
LEFT_TURN_LEAD_S = 6.0


def _phase(route: Route, junction: int, axis: int, t: float) -> tuple[float, float, float, float, float]:
    """(phase, green start, green end, yellow, cycle) of ``axis`` at time ``t``."""
    j = route.junctions[junction]
    g, y, _ = j.light_period
    cycle = 2 * (g + y + 1.0)  # all-red second between the two axes
    phase = (t + j.light_offset) % cycle
    if axis == 1:
        phase = (phase + g + y + 1.0) % cycle
    g0 = min(LEFT_TURN_LEAD_S, g - 1.0) if axis == 2 else 0.0
    return phase, g0, g, y, cycle


def light_state(route: Route, junction: int, axis: int, t: float) -> int:
    """0 green, 1 yellow, 2 red for ``axis`` (0 = the route's entry axis, 1 = lateral, 2 = the route's
    entry axis behind a protected left-turn phase of the route) at time ``t``."""
    if route.junctions[junction].control != "signal":
        return 0
    phase, g0, g, y, _ = _phase(route, junction, axis, t)
    if phase < g0:
        return 2
    return 0 if phase < g else 1 if phase < g + y else 2


def light_wait(route: Route, junction: int, axis: int, t: float) -> float:
    """Seconds from ``t`` until ``axis``'s light turns green (0 while it is green)."""
    if route.junctions[junction].control != "signal":
        return 0.0
    phase, g0, g, _, cycle = _phase(route, junction, axis, t)
    return 0.0 if g0 <= phase < g else float((g0 - phase) % cycle)


@dataclass
class Pedestrian:
    """A scripted walker: waypoints (K, 2) walked at ``speed`` once the ego's route position passes
    ``trigger_s``; ``waits`` (K,) seconds are spent standing at each waypoint on arrival."""

    id: int
    waypoints: np.ndarray
    waits: np.ndarray
    speed: float
    trigger_s: float
    trigger_tta: float | None = None  # start when the ego is this many seconds from trigger_s instead
    t_start: float | None = None
    # per leg k (waypoint k to k + 1): (vector, walking time, heading), computed on first use
    _legs: list | None = field(default=None, init=False, repr=False, compare=False)

    def _leg_table(self) -> list[tuple[np.ndarray, float, float]]:
        if self._legs is None:
            wp = self.waypoints
            self._legs = []
            for k in range(len(wp) - 1):
                seg = wp[k + 1] - wp[k]
                self._legs.append((seg, np.linalg.norm(seg) / self.speed, float(np.arctan2(seg[1], seg[0]))))
        return self._legs

    def position(self, t: float) -> tuple[np.ndarray, float]:
        """World position and heading at time ``t`` (standing at the first waypoint before the start)."""
        wp = self.waypoints
        legs = self._leg_table()
        if self.t_start is None or t <= self.t_start:
            return wp[0].copy(), legs[0][2]
        tau = t - self.t_start
        for k, (seg, dur, heading) in enumerate(legs):
            tau -= self.waits[k]
            if tau <= 0:
                return wp[k].copy(), heading
            if tau <= dur:
                return wp[k] + seg * (tau / dur), heading
            tau -= dur
        return wp[-1].copy(), heading


class Traffic:
    """Every moving vehicle on the route's lanes (struct of arrays, one row per vehicle)."""

    FIELDS = (
        "id",
        "lane",
        "s",
        "v",
        "a",
        "v0",
        "length",
        "width",
        "colour",
        "brake_t",
        "brake_a",
        "brake_hold",
    )

    def __init__(self, route: Route):
        self.route = route
        lanes = route.lanes
        self._n = np.array([len(l.path.s) for l in lanes])
        self._off = np.concatenate([[0], np.cumsum(self._n)[:-1]])
        self._pts = np.concatenate([l.path.points for l in lanes])
        self._head = np.concatenate([l.path.heading for l in lanes])
        self._len = np.array([l.path.length for l in lanes])
        n_stop = max([len(l.stops) for l in lanes] + [1])
        self._stop_s = np.full((len(lanes), n_stop), np.inf)
        self._stop_j = np.zeros((len(lanes), n_stop), np.int64)
        self._stop_axis = np.zeros((len(lanes), n_stop), np.int64)
        for li, l in enumerate(lanes):
            for k, (s_stop, ji, axis) in enumerate(l.stops):
                self._stop_s[li, k], self._stop_j[li, k], self._stop_axis[li, k] = s_stop, ji, axis
        self._cross = np.array([l.kind == "cross" for l in lanes])
        self.id = np.zeros(0, np.int64)
        self.lane = np.zeros(0, np.int64)
        for f in self.FIELDS[2:]:
            setattr(self, f, np.zeros(0, np.int64 if f == "colour" else np.float64))
        self._poses: tuple | None = None  # (s, lane, poses): valid while s and lane are these arrays

    def __len__(self) -> int:
        return len(self.id)

    def add(
        self,
        oid: int,
        lane: int,
        s: float,
        v: float,
        v0: float,
        length: float = 4.6,
        width: float = 1.9,
        colour: int = 0,
        brake_t: float = np.inf,
        brake_a: float = 0.0,
        brake_hold: float = 0.0,
    ) -> None:
        row = dict(
            id=oid,
            lane=lane,
            s=s,
            v=v,
            a=0.0,
            v0=v0,
            length=length,
            width=width,
            colour=colour,
            brake_t=brake_t,
            brake_a=brake_a,
            brake_hold=brake_hold,
        )
        for f in self.FIELDS:
            setattr(self, f, np.append(getattr(self, f), row[f]))

    def keep(self, mask: np.ndarray) -> None:
        if mask.all():
            return  # nobody leaves: the arrays (and the cached poses) stay as they are
        cached = self._poses is not None and self._poses[0] is self.s and self._poses[1] is self.lane
        for f in self.FIELDS:
            setattr(self, f, getattr(self, f)[mask])
        if cached:
            self._poses = (self.s, self.lane, self._poses[2][mask])

    def poses(self) -> np.ndarray:
        """(V, 3) world poses from (lane, s) (cached until the vehicles move, come or go)."""
        key = (self.s, self.lane)
        if self._poses is not None and self._poses[0] is key[0] and self._poses[1] is key[1]:
            return self._poses[2]
        out = self._compute_poses()
        self._poses = (self.s, self.lane, out)
        return out

    def _compute_poses(self) -> np.ndarray:
        f = np.clip(self.s / 0.5, 0, self._n[self.lane] - 1.000001)
        i = np.floor(f).astype(np.int64)
        w = (f - i)[:, None]
        k = self._off[self.lane] + i
        p = self._pts[k] * (1 - w) + self._pts[k + 1] * w
        h = self._head[k] * (1 - w[:, 0]) + self._head[k + 1] * w[:, 0]
        return np.concatenate([p, h[:, None]], 1)

    def boxes(self) -> np.ndarray:
        """(V, 5) boxes (x, y, heading, length, width)."""
        return np.concatenate([self.poses(), self.length[:, None], self.width[:, None]], 1)

    def step(
        self,
        t: float,
        obstacles: np.ndarray,
        obstacle_v: np.ndarray,
        always: np.ndarray,
        conflict: dict[int, bool],
        ego_inside: dict[int, bool] | None = None,
    ) -> None:
        """Advance every vehicle by DT.

        obstacles (O, 5) boxes of non-vehicle objects (ego first), obstacle_v (O, 2) their world velocity,
        always (O,) bool: a leader whatever its heading (the ego, pedestrians, statics);
        conflict: junction -> whether cross traffic is near (for the minor road at priority junctions).
        ego_inside: junction -> whether the ego is in it (the main road of a priority junction then holds
        at its stop line where it can stop at 3 m/s^2).
        """
        if len(self) == 0:
            return
        pose = self.poses()
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        vel = self.v[:, None] * np.stack([c, s], 1)
        boxes = np.concatenate(
            [np.concatenate([pose, self.length[:, None], self.width[:, None]], 1), obstacles]
        )
        vels = np.concatenate([vel, obstacle_v])
        lead_any = np.concatenate([np.zeros(len(self), bool), always])
        n = len(self)
        # forward corridor of each vehicle: everything in its frame with 0 < x < 40 and |y| small
        cv, sv = c[:, None], s[:, None]
        dx = boxes[:, 0] - pose[:, 0, None]  # (V, O')
        dy = boxes[:, 1] - pose[:, 1, None]
        lx = dx * cv + dy * sv
        ly = -dx * sv + dy * cv
        along = vels[:, 0] * cv + vels[:, 1] * sv  # leader speed along heading
        dh = boxes[:, 2] - pose[:, 2, None]
        cos_raw = np.cos(dh)
        cos_dh, sin_dh = np.abs(cos_raw), np.abs(np.sin(dh))
        aligned = cos_raw > 0.5
        # half extents of each box along and across the follower's heading: a box turned across the
        # lane (the ego swinging out, a car entering from a junction) reaches further sideways
        hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
        ext_x = hl * cos_dh + hw * sin_dh
        ext_y = hl * sin_dh + hw * cos_dh
        in_corr = (lx > 0) & (lx < 40) & (np.abs(ly) < CORRIDOR_HALF_M + ext_y - 0.6)
        in_corr &= aligned | lead_any[None]
        in_corr[np.arange(n), np.arange(n)] = False
        gap = lx - self.length[:, None] / 2 - ext_x
        gap = np.where(in_corr, gap, np.inf)
        k = np.argmin(gap, 1)
        lead_gap = gap[np.arange(n), k]
        lead_v = np.where(np.isfinite(lead_gap), np.maximum(along[np.arange(n), k], 0.0), 0.0)
        # stop lines: red / yellow lights, and yielding on the minor road of priority junctions
        g_all = self._stop_s[self.lane] - self.s[:, None] - self.length[:, None] / 2  # (V, S)
        g_all = np.where(g_all < -0.5, np.inf, g_all)
        first = np.argmin(g_all, 1)
        g_next = g_all[np.arange(n), first]
        for i in np.flatnonzero(g_next < 60):  # only vehicles near their next stop line
            g = g_next[i]
            ji = int(self._stop_j[self.lane[i], first[i]])
            st = light_state(self.route, ji, int(self._stop_axis[self.lane[i], first[i]]), t)
            stop = st == 2 or (st == 1 and g > self.v[i] ** 2 / 6.0)
            if self.route.junctions[ji].control == "priority":
                if not self._cross[self.lane[i]]:
                    stop = conflict.get(ji, False)
                elif ego_inside is not None and ego_inside.get(ji, False):
                    stop = g > self.v[i] ** 2 / 6.0
            if stop and g < lead_gap[i]:
                lead_gap[i], lead_v[i] = g, 0.0
        v0 = self.v0.copy()
        a = idm(self.v, v0, lead_gap, lead_v)
        braking = (t >= self.brake_t) & (t < self.brake_t + self.brake_hold)
        a = np.where(braking, np.minimum(a, -self.brake_a), a)
        self.a = np.clip(a, -8.0, IDM_A)
        self.v = np.maximum(self.v + self.a * DT, 0.0)
        self.s = self.s + self.v * DT
        # lane ends: move to the successor lane or leave the world
        over = self.s > self._len[self.lane]
        for i in np.flatnonzero(over):
            succ = self.route.lanes[self.lane[i]].successor
            if succ is not None:
                self.s[i] = succ[1] + self.s[i] - self._len[self.lane[i]]
                self.lane[i] = succ[0]
        self.keep(self.s <= self._len[self.lane])


def idm(
    v: np.ndarray,
    v0: np.ndarray,
    gap: np.ndarray,
    lead_v: np.ndarray,
    a_max: float = IDM_A,
    b: float = IDM_B,
    headway: float = IDM_T,
    s0: float = IDM_S0,
) -> np.ndarray:
    """Intelligent Driver Model acceleration (all arrays broadcast; gap = inf means a free road)."""
    free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
    s_star = s0 + v * headway + v * (v - lead_v) / (2 * np.sqrt(a_max * b))
    inter = np.where(np.isfinite(gap), (np.maximum(s_star, s0) / np.maximum(gap, 0.1)) ** 2, 0.0)
    return a_max * (free - inter)


@dataclass
class StaticObject:
    """A box that never moves: a parked car (VEHICLE), a broken-down car or cones (STATIC)."""

    id: int
    box: np.ndarray  # (5,)
    type: ObjectType
    height: float
    colour: np.ndarray
    closure: bool = False  # a lane closure: the ego merges away and stays in the new lane


def local_boxes(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Boxes (N, >=5) from the world into the frame of ``pose`` (3,)."""
    out = boxes.copy()
    out[:, :2] = to_local(boxes[:, :2], pose)
    out[:, 2] = (boxes[:, 2] - pose[2] + np.pi) % (2 * np.pi) - np.pi
    return out
