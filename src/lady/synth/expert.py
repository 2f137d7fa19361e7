"""The privileged expert ego driver and the ego's kinematic state.

The expert drives in route coordinates (arc length ``s`` along the reference line, lateral offset
``d``): IDM behind the nearest constraint ahead (vehicles and obstacles in its corridor, pedestrians
it knows will step in, red lights, cross traffic at junctions where it must yield, curve speed),
jerk-limited so it stays inside NAVSIM's comfort bounds; lane changes (bypass, merge) are a smooth
second-order lateral motion started only when the target lane is free.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lady.data.schema import ObjectType
from lady.synth.actors import DT, IDM_A, idm, light_state, light_wait
from lady.synth.geometry import clip_scalar
from lady.synth.roads import ARM_LENGTH_M, CROSSWALK_M, LANE_WIDTH_M

if TYPE_CHECKING:
    from lady.synth.world import World

EGO_LENGTH_M, EGO_WIDTH_M = 5.176, 2.297  # Pacifica, as NAVSIM
EGO_FRONT_M = 4.049  # rear axle to front bumper
EGO_REAR_TO_CENTER_M = (4.049 - 1.127) / 2
JERK_MAX = 3.5  # m/s^3, under NAVSIM's 4.13 longitudinal bound
LAT_ACC_MAX = 2.0  # m/s^2 in curves
LAT_OMEGA = 0.9  # rad/s, lateral (lane change) natural frequency: ~4-5 s per lane


class Expert:
    """The ego: its state, and the rule-based policy that drives it when no controller does."""

    def __init__(self, world: World):
        self.world = world
        plan = world.plan
        self.s = float(plan.ego_start_s)
        self.home_lane = plan.home_lanes[0][1] if plan.home_lanes else 0
        self.d = float(world.route.lane_offsets[self.home_lane])
        self.d_rate = 0.0
        self.d_target = self.d
        self.v = float(plan.ego_start_v)
        self.a = 0.0
        self.yaw_rate = 0.0
        self.bypass: tuple[int, float, bool] | None = None  # (object id, s to pass, is a lane closure)
        self.speed_limit = plan.speed_limit
        self._segment = -1
        self.pose = self._frenet_pose()

    # ------------------------------------------------------------------ kinematics
    def _frenet_pose(self) -> np.ndarray:
        p = self.world.route.reference.interp(self.s)
        n = np.array([-np.sin(p[2]), np.cos(p[2])])
        heading = p[2] + np.arctan2(self.d_rate, max(self.v, 0.5))
        return np.array([*(p[:2] + self.d * n), heading])

    def dynamics(self) -> np.ndarray:
        """(4,) [vx, vy, ax, ay] in the ego frame (rear axle: no side slip)."""
        return np.array([self.v, 0.0, self.a, self.v * self.yaw_rate])

    def _set(self, pose: np.ndarray, v: float, a: float) -> None:
        self.yaw_rate = float((pose[2] - self.pose[2] + np.pi) % (2 * np.pi) - np.pi) / DT
        self.pose, self.v, self.a = pose, max(float(v), 0.0), float(a)

    def set_pose(self, pose: np.ndarray, v: float, a: float = 0.0) -> None:
        """Take an externally computed state; re-derive the route coordinates."""
        self._set(np.asarray(pose, dtype=np.float64), v, a)
        self.s, self.d = self.world.route.reference.project(self.pose[:2], self.s)
        self.d_target, self.d_rate = self.d, 0.0

    def apply_bicycle(self, accel: float, steer: float, wheelbase: float) -> None:
        """One kinematic-bicycle step at the rear axle (steer clipped to +-pi/3, as NAVSIM)."""
        steer = float(clip_scalar(steer, -np.pi / 3, np.pi / 3))
        x, y, h = self.pose
        v = self.v
        pose = np.array(
            [x + v * np.cos(h) * DT, y + v * np.sin(h) * DT, h + v / wheelbase * np.tan(steer) * DT]
        )
        self.set_pose(pose, v + accel * DT, accel)

    # ------------------------------------------------------------------ perception (privileged)
    def frenet(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Route (s, d, reference heading) of points (N, 2) near the ego."""
        ref = self.world.route.reference
        lo = max(int((self.s - 40) / ref.ds), 0)
        hi = min(int((self.s + 110) / ref.ds) + 1, len(ref.s))
        pts, hd = ref.points[lo:hi], ref.heading[lo:hi]
        if len(xy) == 0:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        dx = xy[:, 0, None] - pts[None, :, 0]
        dy = xy[:, 1, None] - pts[None, :, 1]
        d2 = dx * dx + dy * dy  # (N, M)
        k = np.argmin(d2, 1)
        rel = xy - pts[k]
        c, s = np.cos(hd[k]), np.sin(hd[k])
        along = rel[:, 0] * c + rel[:, 1] * s
        lat = -rel[:, 0] * s + rel[:, 1] * c
        far = (k == 0) | (k == len(pts) - 1)
        return np.where(far, np.inf, ref.s[lo + k] + along), lat, hd[k]

    def junction_conflict(self, ji: int, axis: int | None = None, horizon_s: float = 5.0) -> bool:
        """Whether cross traffic of junction ``ji`` is in it or will be within ``horizon_s``."""
        w = self.world
        j = w.route.junctions[ji]
        tr = w.traffic
        if len(tr) == 0:
            return False
        lane_junction, lane_axis = w.lane_junction, w.lane_axis  # -1 for lanes that are not cross lanes
        mine = lane_junction[tr.lane] == ji
        if axis is not None:
            mine &= lane_axis[tr.lane] == axis
        if not mine.any():
            return False
        to_centre = ARM_LENGTH_M + j.half - tr.s[mine]
        v = tr.v[mine]
        inside = (-j.half - 3 < to_centre) & (to_centre < j.half + 3)
        arriving = (to_centre > j.half) & ((to_centre - j.half) / np.maximum(v, 0.1) < horizon_s) & (v > 1.0)
        if j.control == "signal":
            # privileged: a car its light holds at the stop line arrives no earlier than its green plus the
            # run-up from a standstill
            lanes = tr.lane[mine]
            stop_gap = ARM_LENGTH_M - CROSSWALK_M - 1.0 - tr.s[mine] - tr.length[mine] / 2
            run_up = np.sqrt(2 * np.maximum(to_centre - j.half, 0.0) / IDM_A)
            for ax in np.unique(w.lane_stop_axis[lanes]):
                sel = w.lane_stop_axis[lanes] == ax
                st = light_state(w.route, ji, int(ax), w.t)
                held = sel & (stop_gap > -0.5) & ((st == 2) | ((st == 1) & (stop_gap > v**2 / 6.0)))
                wait = light_wait(w.route, ji, int(ax), w.t)
                arriving = np.where(held, wait + run_up < horizon_s, arriving)
        return bool((inside | arriving).any())

    # ------------------------------------------------------------------ the policy
    def drive(self, ids: np.ndarray, types: np.ndarray, boxes: np.ndarray, vels: np.ndarray) -> None:
        w = self.world
        route = w.route
        seg = sum(1 for s0, _ in w.plan.home_lanes if self.s >= s0) - 1
        if seg != self._segment and seg >= 0 and self.bypass is None:  # a new segment: its home lane
            self._segment = seg
            self.home_lane = w.plan.home_lanes[seg][1]
        home_d = float(route.lane_offsets[self.home_lane])
        s_o, d_o, h_ref = self.frenet(boxes[:, :2])
        v_along = vels[:, 0] * np.cos(h_ref) + vels[:, 1] * np.sin(h_ref) if len(boxes) else np.zeros(0)
        half = boxes[:, 4] / 2 + EGO_WIDTH_M / 2 + 0.25
        ahead = (s_o > self.s) & (s_o - self.s < 100)
        # world.objects() lists traffic, then pedestrians, then the static objects
        static = np.arange(len(ids)) >= len(ids) - len(w.statics)
        gaps: list[float] = []
        speeds: list[float] = []

        # bypass a blocking static object when the lane to the left is free
        block = ahead & static & (np.abs(d_o - self.d_target) < half) & (s_o - self.s < 45)
        if self.bypass is None and block.any():
            k = int(np.flatnonzero(block)[np.argmin(s_o[block])])
            d_c = self.d_target + LANE_WIDTH_M
            s_end = s_o[k] + boxes[k, 3] / 2 + 8.0
            if d_c < LANE_WIDTH_M / 2 + 0.1 and self._lane_free(d_c, s_end, s_o, d_o, v_along, static, boxes):
                closure = next(o.closure for o in w.statics if o.id == ids[k])
                self.bypass = (int(ids[k]), s_end, closure)
                self.d_target = d_c
        elif (
            self.bypass is not None
            and abs(self.d - self.d_target) > LANE_WIDTH_M - 1.0
            and not self._lane_free(self.d_target, self.bypass[1], s_o, d_o, v_along, static, boxes)
        ):
            self.d_target = home_d  # the gap closed before we moved over: wait again
            self.bypass = None
        elif (
            self.bypass is not None
            and not self.bypass[2]
            and not self._lane_free(self.d_target, self.bypass[1], s_o, d_o, v_along, static, boxes)
            and self._give_up_bypass(ids, s_o, boxes, home_d, d_o, v_along, static)
        ):
            # oncoming traffic closed the gap while overtaking: cut back in as soon as the object is
            # behind, or go back behind it while the ego can still stop there
            self.d_target = home_d
            self.bypass = None
        elif self.bypass is not None and self.s - 1.2 > self.bypass[1]:
            if self.bypass[2]:
                self.home_lane = int(np.argmin(np.abs(route.lane_offsets - self.d_target)))
                self.bypass = None
            elif self._lane_free(home_d, self.s + 10, s_o, d_o, v_along, static, boxes):
                self.d_target = home_d
                self.bypass = None
        elif (
            self.bypass is None
            and abs(self.d_target - home_d) > 0.1
            and self._lane_free(home_d, self.s + 10, s_o, d_o, v_along, static, boxes)
        ):
            self.d_target = home_d

        # objects in the corridor of where the ego is and where it is going
        bypassed = self.bypass[0] if self.bypass is not None else -1
        # the object being bypassed only needs to be cleared, not given the usual side margin
        half_now = np.where(ids == bypassed, half - 0.35, half)
        corr = ahead & ((np.abs(d_o - self.d) < half_now) | (np.abs(d_o - self.d_target) < half))
        corr &= types != int(ObjectType.PEDESTRIAN)
        for k in np.flatnonzero(corr):
            # wait well behind a blocking static object, leaving room to swing out round it later
            room = 5.0 if static[k] and ids[k] != bypassed else 0.0
            gaps.append(s_o[k] - self.s - EGO_FRONT_M - boxes[k, 3] / 2 - room)
            speeds.append(max(v_along[k], 0.0))
        # pedestrians: privileged knowledge of where they will walk over the next 5 s
        if w.peds:
            taus = np.arange(0.0, 5.01, 0.5)
            xy = np.array([p.position(w.t + tau)[0] for p in w.peds for tau in taus])  # (P * 7, 2)
            ps, pd, _ = self.frenet(xy)
            near = EGO_WIDTH_M / 2 + 0.8
            hit = (ps > self.s) & ((np.abs(pd - self.d) < near) | (np.abs(pd - self.d_target) < near))
            for k in np.flatnonzero(hit.reshape(len(w.peds), len(taus)).any(1)):
                first = np.flatnonzero(hit.reshape(len(w.peds), len(taus))[k])[0]
                gaps.append(ps[k * len(taus) + first] - self.s - EGO_FRONT_M - 1.0)
                speeds.append(0.0)
        # junctions: red lights and yielding to cross traffic
        for ji, j in enumerate(route.junctions):
            gap = j.s_entry - CROSSWALK_M - 1.0 - (self.s + EGO_FRONT_M)
            if gap > 70:
                continue
            # past the stop line (it crept over while yielding) it still yields while it can stop short of
            # the square; once it cannot, it is committed
            if gap < -0.5 and not (gap > -CROSSWALK_M - 1.0 and self.v**2 / 6.0 < gap + CROSSWALK_M + 1.0):
                continue
            st = light_state(route, ji, 0, w.t)
            # cross traffic must stay clear until the ego is out of the square, and from a standstill
            # that takes longer than the usual 5 s look-ahead
            clear_m = gap + (j.s_exit - j.s_entry) + 2 * CROSSWALK_M + 6.0
            horizon = max(5.0, self._time_to_cover(clear_m) + 1.5)
            stop = False
            if j.control == "signal":
                stop = st == 2 or (st == 1 and gap > self.v**2 / 6.0)
                if not stop and j.turn > 0:
                    # turning left across the oncoming lanes (about 3/4 of the way round the turn, at the
                    # turn's curve speed): none of that traffic its light lets go may reach the square first
                    across_m = gap + 0.75 * (j.s_exit - j.s_entry) + CROSSWALK_M + EGO_LENGTH_M
                    v_turn = float(np.sqrt(LAT_ACC_MAX * j.half))
                    horizon_l = self._time_to_cover(across_m, v_top=min(v_turn, 10.0)) + 1.5
                    stop = self.junction_conflict(ji, axis=0, horizon_s=horizon_l)
            else:
                stop = self.junction_conflict(ji, horizon_s=horizon)
            # never stop inside the square: enter only when there is room beyond its exit
            if not stop and gap > 0.5:
                exit_s = j.s_exit + CROSSWALK_M
                queued = corr & (s_o > j.s_entry) & (s_o < exit_s + EGO_LENGTH_M + 6.0) & (v_along < 3.0)
                stop = bool(queued.any())
            if stop:
                gaps.append(gap + 1.0)
                speeds.append(0.0)

        # speed: the limit, and slow enough for the curvature ahead
        ref = route.reference
        i0 = int(self.s / ref.ds)
        kap = np.abs(ref.curvature()[i0 : i0 + int(60 / ref.ds)])
        dist = np.arange(len(kap)) * ref.ds
        v_curve = np.sqrt(LAT_ACC_MAX / np.maximum(kap, 1e-4))
        v_target = float(
            min(
                self.speed_limit,
                np.min(np.sqrt(v_curve**2 + 2 * 1.5 * dist)) if len(kap) else self.speed_limit,
            )
        )
        if abs(self.d_target - self.d) > 0.5:
            v_target = min(v_target, 9.0)
        acc = idm(np.array(self.v), np.array(v_target), np.array(np.inf), np.array(0.0), a_max=1.5, s0=3.0)
        if gaps:
            g, sp = np.array(gaps), np.array(speeds)
            acc = min(
                float(acc), float(idm(self.v, v_target, g, sp, a_max=1.5, b=2.0, headway=1.5, s0=3.0).min())
            )
        acc = float(clip_scalar(acc, -6.0, 1.5))
        # jerk limit (NAVSIM comfort): change the acceleration by at most JERK_MAX * DT per step
        acc = float(
            clip_scalar(acc, self.a - JERK_MAX * DT * (2.0 if acc < -3.0 else 1.0), self.a + JERK_MAX * DT)
        )
        v = max(self.v + acc * DT, 0.0)
        if v == 0.0:
            acc = min(acc, 0.0) if self.v > 0 else 0.0
        # lateral: critically damped motion to the target offset, slower at low speed
        dd = LAT_OMEGA**2 * (self.d_target - self.d) - 2 * LAT_OMEGA * self.d_rate
        # sideways at most half the forward speed (~27 degrees), or creeping out of a standstill
        self.d_rate = float(clip_scalar(self.d_rate + dd * DT, -0.5 * max(v, 0.6), 0.5 * max(v, 0.6)))
        self.d_rate = float(clip_scalar(self.d_rate, -1.2, 1.2))
        self.d += self.d_rate * DT
        kappa = float(np.interp(self.s, ref.s, ref.curvature()))
        self.s += 0.5 * (self.v + v) * DT / max(1.0 - kappa * self.d, 0.2)
        self.v = v
        self._set(self._frenet_pose(), v, acc)

    def _give_up_bypass(self, ids, s_o, boxes, home_d, d_o, v_along, static) -> bool:
        """Whether the ego can leave the overtaking lane now: its rear is past the bypassed object and the
        home lane ahead is free, or its front can still stop well short of the object."""
        k = np.flatnonzero(ids == self.bypass[0])
        if len(k) == 0:
            return False
        k = int(k[0])
        obj_end = s_o[k] + boxes[k, 3] / 2
        obj_start = s_o[k] - boxes[k, 3] / 2
        if self.s - (EGO_LENGTH_M - EGO_FRONT_M) > obj_end + 1.0:
            return self._lane_free(home_d, self.s + 10, s_o, d_o, v_along, static, boxes)
        return self.s + EGO_FRONT_M + self.v**2 / 4.0 + 0.5 * self.v + 1.0 < obj_start

    def _time_to_cover(self, dist: float, v_top: float = 10.0) -> float:
        """Seconds to drive ``dist`` metres from the current speed at 1.5 m/s^2 up to ``v_top``."""
        v, a = self.v, 1.5
        d_acc = max(v_top**2 - v**2, 0.0) / (2 * a)
        if dist <= d_acc:
            return (np.sqrt(v**2 + 2 * a * max(dist, 0.0)) - v) / a
        return (v_top - v) / a + (dist - d_acc) / v_top if v < v_top else dist / max(v, 0.1)

    def _lane_free(self, d_c: float, s_end: float, s_o, d_o, v_along, static, boxes) -> bool:
        """No vehicle or obstacle near lane offset ``d_c`` between the ego and ``s_end`` (with margins)."""
        in_lane = np.abs(d_o - d_c) < boxes[:, 4] / 2 + EGO_WIDTH_M / 2 + 0.6
        if not in_lane.any():
            return True
        rel = s_o - self.s
        t_pass = (s_end - self.s) / max(self.v, 6.0) + 2.0  # it speeds up to pass
        for k in np.flatnonzero(in_lane):
            if static[k]:
                if -8 < rel[k] < s_end - self.s + 15:
                    return False
            elif v_along[k] < -0.5:  # oncoming: must be beyond where it meets us while we pass
                if rel[k] > -5 and rel[k] < (s_end - self.s) + 15 + (-v_along[k]) * t_pass:
                    return False
            elif rel[k] < 0 and v_along[k] < 1.0:
                continue  # it has stopped behind us: it is letting us in
            else:
                behind_need = 6.0 + max(v_along[k] - self.v, 0.0) * 1.5  # they brake a little for us
                ahead_need = 6.0 + max(self.v - v_along[k], 0.0) * 2.0
                if -behind_need - EGO_LENGTH_M < rel[k] < ahead_need + EGO_FRONT_M:
                    return False
        return True
