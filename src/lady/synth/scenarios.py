"""Scenario families laid out along a route: the road pieces each needs and what to spawn, when.

``make_route(seed, families)`` returns a :class:`RoutePlan`: one segment per family in order, each a
lead-in stretch plus the family's own geometry and actors. Positions are route arc lengths ``s`` and
lateral offsets ``d`` (left positive) from the road's reference line; actors appear when the ego's
route position passes their trigger, so the same plan works for a 15 s log or a minutes-long route.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lady.data.schema import SCENARIO_FAMILIES, ObjectType
from lady.synth.roads import JUNCTION_FLARE_M, LANE_WIDTH_M, SHOULDER_M, SIDEWALK_M, Piece

START_STRAIGHT_M = 40.0
END_STRAIGHT_M = 160.0
# Route sizing: a route of F frames gets one family per FAMILY_BUDGET_S of driving, fewer seconds than
# the expert needs on average (30-60 s: lights, yielding, merges), so the road always outlasts the log;
# its goal is then put where the expert is at GOAL_AT of the log (``world.size_route``).
FAMILY_BUDGET_S = 20.0
GOAL_AT = 0.95


@dataclass
class VehicleSpec:
    lane: int  # index into Route.lanes (0..n-1 the ego's direction, n..2n-1 opposite)
    trigger_s: float  # spawned when the ego's route position passes this
    gap: float  # metres ahead of the ego along the lane (negative: behind)
    v: float
    v0: float
    brake: tuple[float, float, float] | None = None  # (delay after spawn, deceleration, duration)
    wave: tuple[float, float] | None = None  # desired-speed wave (amplitude, period)
    release_s: float = np.inf  # once the ego passes this, the vehicle speeds up and leaves


@dataclass
class FlowSpec:
    """A stream of vehicles on ``lanes``: at their start (cross lanes) or far ahead (opposite lanes)."""

    lanes: list[int]
    start_s: float
    end_s: float
    headway: tuple[float, float]
    speed: tuple[float, float]
    prefill: bool = True  # place vehicles along the lane when the flow starts


@dataclass
class StaticSpec:
    s: float
    d: float
    length: float
    width: float
    height: float
    type: ObjectType
    colour: int = -1  # index into CAR_COLOURS; -1 the static colour
    closure: bool = False


@dataclass
class PedSpec:
    points: list[tuple[float, float]]  # (s, d) waypoints
    waits: list[float]
    speed: float
    trigger_s: float
    family_target: bool = False  # the pedestrian a family is about (the emergency-brake walker)
    trigger_tta: float | None = None  # start instead when the ego is this many seconds from trigger_s


@dataclass
class RoutePlan:
    pieces: list[Piece]
    n_lanes: int
    speed_limit: float
    ego_start_s: float
    ego_start_v: float
    segments: list[tuple[str, float, float]]  # (family, s_start, s_end)
    home_lanes: list[tuple[float, int]]  # (s from which, route lane index the expert keeps to)
    vehicles: list[VehicleSpec] = field(default_factory=list)
    flows: list[FlowSpec] = field(default_factory=list)
    statics: list[StaticSpec] = field(default_factory=list)
    pedestrians: list[PedSpec] = field(default_factory=list)
    focus_s: list[float] = field(default_factory=list)  # where each family's event happens
    goal_s: float | None = None  # where the route is complete (None: 140 m before the road ends)


class _Builder:
    def __init__(self, rng: np.random.Generator, n_lanes: int):
        self.rng = rng
        self.n = n_lanes
        self.hw = n_lanes * LANE_WIDTH_M + SHOULDER_M
        self.jh = self.hw + JUNCTION_FLARE_M
        self.pieces: list[Piece] = []
        self.s = 0.0
        self.heading = 0.0
        self.junction_count = 0

    def add(self, p: Piece) -> tuple[float, float]:
        s0 = self.s
        if p.kind == "straight":
            self.s += p.length
        elif p.kind == "arc":
            self.s += abs(p.angle) * p.radius
            self.heading += p.angle
        else:
            self.s += 2 * self.jh if p.angle == 0 else abs(p.angle) * self.jh
            self.heading += p.angle
            self.junction_count += 1
        self.pieces.append(p)
        return s0, self.s

    def lead_in(self, length: float) -> None:
        """A straight, or a gentle curve that keeps the route heading within +-90 degrees."""
        if self.rng.random() < 0.4:
            angle = float(self.rng.uniform(0.25, 0.6)) * self.rng.choice([-1, 1])
            if abs(self.heading + angle) <= np.pi / 2:
                radius = float(self.rng.uniform(40, 90))
                self.add(Piece("arc", radius=radius, angle=angle))
                length = max(length - abs(angle) * radius, 10.0)
        self.add(Piece("straight", length=length))

    def turn(self) -> float:
        options = [t for t in (0.0, np.pi / 2, -np.pi / 2) if abs(self.heading + t) <= np.pi / 2 + 1e-6]
        return float(self.rng.choice(options))


def make_route(seed: int, families: list[str], n_lanes: int | None = None) -> RoutePlan:
    """A route that runs through one segment per family, in order (deterministic by ``seed``)."""
    bad = [f for f in families if f not in SCENARIO_FAMILIES]
    if bad:
        raise ValueError(f"unknown scenario families {bad}; expected names from {SCENARIO_FAMILIES}")
    rng = np.random.default_rng(seed)
    if n_lanes is None:
        n_lanes = 2 if "merging" in families or rng.random() < 0.4 else 1
    b = _Builder(rng, n_lanes)
    n = n_lanes
    home = n - 1  # the rightmost lane, beside the parking shoulder
    d_home = -(home + 0.5) * LANE_WIDTH_M
    d_park = -(n * LANE_WIDTH_M + SHOULDER_M / 2)
    plan = RoutePlan([], n, float(rng.uniform(9.0, 13.0)), 0.0, float(rng.uniform(5.0, 10.0)), [], [])
    b.add(Piece("straight", length=START_STRAIGHT_M))
    opposite = list(range(n, 2 * n))
    for fam in families:
        seg0 = b.s
        plan.home_lanes.append((seg0, home))
        b.lead_in(float(rng.uniform(25, 45)))
        if fam in ("car_following", "lead_braking"):
            focus = b.s
            b.add(Piece("straight", length=float(rng.uniform(110, 150))))
            brake = None
            if fam == "lead_braking":
                decel = float(rng.uniform(4.0, 7.0))
                brake = (float(rng.uniform(2.5, 5.0)), decel, 8.0 / decel + float(rng.uniform(1.0, 3.0)))
            wave = (
                (float(rng.uniform(1.5, 3.0)), float(rng.uniform(6.0, 12.0)))
                if fam == "car_following"
                else None
            )
            v = float(rng.uniform(6.0, 9.0))
            plan.vehicles.append(
                VehicleSpec(home, focus - 10, float(rng.uniform(18, 30)), v, v, brake, wave, b.s)
            )
        elif fam == "overtaking":
            focus = b.s + 45
            b.add(Piece("straight", length=float(rng.uniform(120, 150))))
            if rng.random() < 0.5:
                plan.statics.append(
                    StaticSpec(focus, d_home + 0.3, 4.6, 1.9, 1.6, ObjectType.VEHICLE, int(rng.integers(7)))
                )
            else:
                plan.statics.append(
                    StaticSpec(focus, d_home, float(rng.uniform(1.5, 4.0)), 2.2, 1.0, ObjectType.STATIC)
                )
            if n == 2:
                for g in rng.uniform(-50, 60, size=2):
                    plan.vehicles.append(VehicleSpec(0, focus - 60, float(g), 8.0, 9.0, release_s=b.s))
        elif fam == "merging":
            focus = b.s + 50
            b.add(Piece("straight", length=float(rng.uniform(130, 160))))
            plan.statics.append(
                StaticSpec(focus + 15, d_home, 30.0, 2.4, 1.0, ObjectType.STATIC, closure=True)
            )
            # dense traffic in the lane the ego has to merge into
            g = -70.0
            while g < 90:
                plan.vehicles.append(
                    VehicleSpec(home - 1, focus - 60, g, 7.0, float(rng.uniform(6.5, 8.5)), release_s=b.s)
                )
                g += float(rng.uniform(14, 38))
        elif fam == "emergency_brake":
            focus = b.s + 50
            b.add(Piece("straight", length=float(rng.uniform(110, 140))))
            for ds in (-24.0, 16.0):
                plan.statics.append(
                    StaticSpec(focus + ds, d_park, 4.6, 1.9, 1.6, ObjectType.VEHICLE, int(rng.integers(7)))
                )
            # the occluder: a van, taller than the walker so neither camera nor LiDAR sees over it
            plan.statics.append(
                StaticSpec(focus, d_park, 5.6, 2.1, 2.5, ObjectType.VEHICLE, int(rng.integers(7)))
            )
            # the walker waits on the sidewalk beyond the van (in view), walks behind the van's front
            # (out of view), waits there, then steps into the ego's lane
            hide, sw = focus + 3.4, -(b.hw + SIDEWALK_M / 2)
            walk = [(focus + 8.0, sw), (hide, sw + 0.5), (hide, d_park), (hide, 1.0), (hide, b.hw + 1.5)]
            waits = [0.0, 0.0, float(rng.uniform(1.5, 2.5)), 0.0, 0.0]
            speed = float(rng.uniform(1.3, 1.7))
            # start so that, at its speed, the ego would be ~2 s from the walker when it steps out
            legs = np.linalg.norm(np.diff(np.array(walk[:3]), axis=0), axis=1).sum()
            tta = legs / speed + waits[2] + 2.0
            plan.pedestrians.append(PedSpec(walk, waits, speed, hide, True, trigger_tta=tta))
        elif fam in ("give_way", "traffic_light"):
            kind = "T" if rng.random() < 0.35 else "4way"
            turn = b.turn()
            if kind == "T" and turn == 0.0 and fam == "traffic_light":
                kind = "4way"
            s_j, s_j1 = b.add(
                Piece(
                    "junction",
                    angle=turn,
                    junction_kind=kind,
                    control="priority" if fam == "give_way" else "signal",
                )
            )
            focus = s_j
            b.add(Piece("straight", length=float(rng.uniform(50, 80))))
            plan.flows.append(FlowSpec([-(b.junction_count)], s_j - 120, s_j1 + 20, (2.5, 6.0), (7.0, 10.0)))
        else:  # pragma: no cover - guarded above
            raise AssertionError(fam)
        plan.focus_s.append(focus)
        plan.segments.append((fam, seg0, b.s))
    b.add(Piece("straight", length=END_STRAIGHT_M))
    plan.flows.append(FlowSpec(opposite, 0.0, np.inf, (4.0, 10.0), (7.0, 11.0)))
    plan.pieces = b.pieces
    plan.ego_start_s = 20.0
    return plan


def route_families(seed: int, frames: int, frame_interval_s: float = 0.5) -> tuple[str, ...]:
    """The families of a long route of ``frames`` frames: every family in turn, shuffled, enough of them
    that the expert cannot drive past the last one within the log (see ``FAMILY_BUDGET_S``)."""
    n = max(2, int(np.ceil(frames * frame_interval_s / FAMILY_BUDGET_S)))
    r = np.random.default_rng(seed)
    order = r.permutation(np.resize(np.arange(len(SCENARIO_FAMILIES)), n))
    return tuple(SCENARIO_FAMILIES[k] for k in order)


def short_log_plan(seed: int, family: str) -> RoutePlan:
    """A one-family route with the ego placed shortly before the family's event (for 15-20 s logs)."""
    plan = make_route(seed, [family])
    rng = np.random.default_rng(seed + 7919)
    before = {
        "car_following": 15.0,
        "lead_braking": 10.0,
        "emergency_brake": 60.0,
        "overtaking": 60.0,
        "merging": 65.0,
        "give_way": 55.0,
        "traffic_light": 65.0,
    }[family]
    plan.ego_start_s = max(20.0, plan.focus_s[0] - before - float(rng.uniform(0, 10)))
    return plan
