"""When the world's actors appear and leave: the plan's scripted vehicles, statics and pedestrians,
and the traffic flows that stream in while the ego drives along the route.

:class:`Spawning` is a part of :class:`~lady.synth.world.World` (its base class): it reads the world's
plan, route, traffic, expert and random generator, and owns the spawning state set up by
:meth:`Spawning._init_spawning`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lady.synth.actors import CAR_COLOURS, DT, STATIC_COLOUR, Pedestrian, StaticObject

if TYPE_CHECKING:
    from lady.synth.actors import Traffic
    from lady.synth.expert import Expert
    from lady.synth.roads import Route
    from lady.synth.scenarios import RoutePlan


class Spawning:
    """Spawning and despawning of the world's actors (a base class of ``World``)."""

    plan: RoutePlan
    route: Route
    traffic: Traffic
    expert: Expert
    rng: np.random.Generator
    statics: list[StaticObject]
    peds: list[Pedestrian]
    lane_junction: np.ndarray
    t: float

    def _init_spawning(self) -> None:
        self._next_id = 1
        self._pending_vehicles = list(self.plan.vehicles)
        self._pending_statics = list(self.plan.statics)
        self._pending_peds = list(self.plan.pedestrians)
        self._flow_next: dict[tuple[int, int], float] = {}
        self._release_s: dict[int, float] = {}  # vehicle -> ego route position after which it leaves
        self._waves: dict[int, tuple[float, float, float]] = {}
        self._target_ids: set[int] = set()
        self._ego_wait = 0.0  # how long the ego has been standing still, s

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def _lane_s(self, lane: int, s_ref: float) -> float:
        p = self.route.reference.interp(s_ref)
        path = self.route.lanes[lane].path
        hint = s_ref if self.route.lanes[lane].kind == "route" else path.length - s_ref
        return path.project(p[:2], hint, window=40.0)[0]

    def _spawn(self) -> None:
        ego_s = self.expert.s
        for spec in [v for v in self._pending_vehicles if ego_s >= v.trigger_s]:
            self._pending_vehicles.remove(spec)
            lane = self.route.lanes[spec.lane]
            s_ref = ego_s + spec.gap if lane.kind == "route" else ego_s - spec.gap
            oid = self._new_id()
            brake_t = self.t + spec.brake[0] if spec.brake else np.inf
            self.traffic.add(
                oid,
                spec.lane,
                self._lane_s(spec.lane, s_ref),
                spec.v,
                spec.v0,
                colour=int(self.rng.integers(len(CAR_COLOURS))),
                brake_t=brake_t,
                brake_a=spec.brake[1] if spec.brake else 0.0,
                brake_hold=spec.brake[2] if spec.brake else 0.0,
            )
            if spec.wave:
                self._waves[oid] = (spec.v0, *spec.wave)
            if np.isfinite(spec.release_s):
                self._release_s[oid] = spec.release_s
        for spec in [s for s in self._pending_statics if ego_s >= s.s - 120]:
            self._pending_statics.remove(spec)
            p = self.route.reference.interp(spec.s)
            xy = p[:2] + spec.d * np.array([-np.sin(p[2]), np.cos(p[2])])
            colour = CAR_COLOURS[spec.colour] if spec.colour >= 0 else STATIC_COLOUR
            box = np.array([xy[0], xy[1], p[2], spec.length, spec.width])
            self.statics.append(
                StaticObject(self._new_id(), box, spec.type, spec.height, colour, spec.closure)
            )
        for spec in [p for p in self._pending_peds if ego_s >= p.trigger_s - 80]:
            self._pending_peds.remove(spec)
            pts = []
            for s, d in spec.points:
                q = self.route.reference.interp(s)
                pts.append(q[:2] + d * np.array([-np.sin(q[2]), np.cos(q[2])]))
            ped = Pedestrian(
                self._new_id(),
                np.array(pts),
                np.array(spec.waits),
                spec.speed,
                spec.trigger_s,
                spec.trigger_tta,
            )
            self.peds.append(ped)
            if spec.family_target:
                self._target_ids.add(ped.id)
        for ped in self.peds:
            if ped.t_start is None:
                if ped.trigger_tta is None:
                    go = ego_s >= ped.trigger_s
                else:
                    go = (ped.trigger_s - ego_s) / max(self.expert.v, 2.0) <= ped.trigger_tta
                if go:
                    ped.t_start = self.t
        self._spawn_flows(ego_s)

    def _flow_lanes(self, lanes: list[int]) -> list[int]:
        out = []
        for li in lanes:
            if li < 0:
                out += [
                    k
                    for k, lane in enumerate(self.route.lanes)
                    if lane.kind == "cross" and lane.junction == -li - 1
                ]
            else:
                out.append(li)
        return out

    def _spawn_flows(self, ego_s: float) -> None:
        # a waiting ego gets its gap: streams pause after it has stood still for a while (as drivers
        # eventually let someone in), so no scenario can block the route for ever
        self._ego_wait = self._ego_wait + DT if self.expert.v < 0.3 else 0.0
        pause = self._ego_wait > 6.0
        for fi, flow in enumerate(self.plan.flows):
            if not (flow.start_s <= ego_s <= flow.end_s):
                continue
            for li in self._flow_lanes(flow.lanes):
                lane = self.route.lanes[li]
                key = (fi, li)
                if key in self._flow_next and self.t < self._flow_next[key]:
                    continue
                if lane.kind == "cross":
                    s_new = 0.0
                else:  # opposite lanes: enter 150 m ahead of the ego, beyond every sensor
                    s_new = self._lane_s(li, min(ego_s + 150.0, self.route.length))
                if key not in self._flow_next:
                    self._flow_next[key] = self.t
                    if flow.prefill:  # a stream already under way when it starts
                        pos = s_new + float(self.rng.uniform(10, 30))
                        while pos < lane.path.length - 5 and (lane.kind == "cross" or pos < s_new + 200):
                            self._add_flow_vehicle(li, pos, flow)
                            pos += float(self.rng.uniform(*flow.headway)) * float(np.mean(flow.speed))
                if self.t >= self._flow_next[key] and pause:
                    self._flow_next[key] = self.t + 8.0
                if self.t >= self._flow_next[key]:
                    on = self.traffic.lane == li
                    if not np.any(on & (np.abs(self.traffic.s - s_new) < 12.0)):
                        self._add_flow_vehicle(li, s_new, flow)
                    self._flow_next[key] = self.t + float(self.rng.uniform(*flow.headway))

    def _add_flow_vehicle(self, lane: int, s: float, flow) -> None:
        v = float(self.rng.uniform(*flow.speed))
        self.traffic.add(self._new_id(), lane, s, v, v, colour=int(self.rng.integers(len(CAR_COLOURS))))

    def _update_speeds(self) -> None:
        """Scripted speed changes: released vehicles drive away, wave vehicles oscillate."""
        rel = self._release_s
        for k, oid in enumerate(self.traffic.id):
            oid = int(oid)
            if oid in rel and self.expert.s > rel[oid]:
                self.traffic.v0[k] = 16.0  # the scenario is over: drive away
            elif oid in self._waves and self._waves[oid][1] > 0:
                base, amp, period = self._waves[oid]
                self.traffic.v0[k] = max(base + amp * np.sin(2 * np.pi * self.t / period), 1.0)

    def _despawn(self) -> None:
        if len(self.traffic) == 0:
            return
        d = np.linalg.norm(self.traffic.poses()[:, :2] - self.expert.pose[:2], axis=1)
        # vehicles far behind the ego (or oncoming ones that passed it) leave the world
        self.traffic.keep((d < 220.0) | (self.lane_junction[self.traffic.lane] >= 0))
