"""Bench2Drive closed-loop metrics computed from per-route logs.

Definitions follow Bench2Drive's leaderboard and tools (``statistics_manager.py``,
``merge_route_json.py``, ``efficiency_smoothness_benchmark.py``, ``ability_benchmark.py``):

* Route score = route completion (%) x penalty, where the penalty is the product over infractions of
  :data:`PENALTIES` times ``(1 - outside_lane_pct / 100)``. Driving Score = mean route score.
* Success = the route ended ``Completed`` and recorded no infraction at all.
* Efficiency = per route, the mean over route sections of ``100 x ego mean speed / mean speed of the
  surrounding traffic`` (sections without traffic are skipped, values > 1000 dropped); mean over routes
  that have a value.
* Comfortness = per route, the share of 20-frame (2 s at 10 Hz) chunks whose Savitzky-Golay (window 7,
  order 2, dt 0.1 s) accelerations, jerks and yaw rates all stay within nuPlan's bounds; mean over routes.
* Abilities = per skill, the success rate over the routes whose scenario tags map to that skill.

Deviations from Bench2Drive (documented in docs/simulation.md): the Traffic_Signs ability has no
"passed the first junction" rescue rule (it needs a CARLA map), and accelerations come from the
ego's logged speed and heading instead of CARLA's IMU.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from lady.data.schema import ObjectType

# ----------------------------------------------------------------------------- infractions

PENALTIES: dict[str, float] = {
    "collision_pedestrian": 0.5,
    "collision_vehicle": 0.6,
    "collision_static": 0.65,
    "red_light": 0.7,
    "stop_sign": 0.8,
    "scenario_timeout": 0.7,
    "yield_emergency": 0.7,
}

# CARLA counts bicycles as vehicles, so their collisions carry the vehicle penalty.
COLLISION_KIND: dict[int, str] = {
    int(ObjectType.VEHICLE): "collision_vehicle",
    int(ObjectType.PEDESTRIAN): "collision_pedestrian",
    int(ObjectType.BICYCLE): "collision_vehicle",
    int(ObjectType.STATIC): "collision_static",
}

COMPLETED = "Completed"
BLOCKED = "Failed - Agent got blocked"
TIMED_OUT = "Failed - Agent timed out"
DEVIATED = "Failed - Agent deviated from the route"
STATUSES = (COMPLETED, BLOCKED, TIMED_OUT, DEVIATED)

# Bench2Drive's five skills; scenario families of the synthetic world map onto them.
ABILITIES = ("merging", "overtaking", "emergency_brake", "give_way", "traffic_signs")
FAMILY_ABILITIES: dict[str, tuple[str, ...]] = {
    "merging": ("merging",),
    "overtaking": ("overtaking",),
    "emergency_brake": ("emergency_brake",),
    "lead_braking": ("emergency_brake",),
    "give_way": ("give_way",),
    "traffic_light": ("traffic_signs",),
    "car_following": (),
}


@dataclass(frozen=True)
class Infraction:
    """One infraction: ``kind`` is a key of :data:`PENALTIES`; ``step`` the 10 Hz frame it happened at."""

    kind: str
    step: int
    detail: str = ""

    def __post_init__(self) -> None:
        if self.kind not in PENALTIES:
            raise ValueError(f"unknown infraction kind {self.kind!r}; expected one of {sorted(PENALTIES)}")


def collision_kind(object_type: int) -> str:
    """The infraction kind of a collision with an object of ``ObjectType`` ``object_type``."""
    try:
        return COLLISION_KIND[int(object_type)]
    except KeyError:
        raise ValueError(
            f"unknown object type {object_type!r}; expected one of {sorted(COLLISION_KIND)}"
        ) from None


# ----------------------------------------------------------------------------- comfort

# nuPlan / Bench2Drive comfort bounds.
LON_ACCEL_BOUNDS = (-4.05, 2.40)  # m/s^2, open interval
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_ABS_JERK = 8.37  # m/s^3, magnitude of the (lon, lat) jerk vector
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_YAW_RATE = 0.95  # rad/s
COMFORT_CHUNK = 20  # frames at 10 Hz
SG_WINDOW, SG_ORDER = 7, 2


def ego_kinematics(speed: np.ndarray, heading: np.ndarray, dt: float = 0.1) -> dict[str, np.ndarray]:
    """Longitudinal / lateral acceleration and yaw rate of a 10 Hz ego log.

    Args:
        speed: (N,) forward speed, m/s.
        heading: (N,) heading, rad (unwrapped here).
    Returns:
        dict of (N,) arrays ``lon_accel``, ``lat_accel`` (= v * yaw rate, exact for a kinematic
        bicycle), ``yaw_rate``.
    """
    speed = np.asarray(speed, dtype=np.float64)
    heading = np.unwrap(np.asarray(heading, dtype=np.float64))
    if len(speed) < 2:
        zeros = np.zeros_like(speed)
        return {"lon_accel": zeros, "lat_accel": zeros, "yaw_rate": zeros}
    lon = np.gradient(speed, dt)
    yaw_rate = np.gradient(heading, dt)
    return {"lon_accel": lon, "lat_accel": speed * yaw_rate, "yaw_rate": yaw_rate}


def comfortable_chunks(
    lon_accel: np.ndarray, lat_accel: np.ndarray, yaw_rate: np.ndarray, dt: float = 0.1
) -> np.ndarray:
    """Per 20-frame chunk, whether every smoothed signal stays within the comfort bounds.

    Args:
        lon_accel, lat_accel, yaw_rate: (N,) per-frame signals at ``dt``.
    Returns:
        (N // 20,) bool; a trailing partial chunk is dropped (as Bench2Drive does).
    """
    from scipy.signal import savgol_filter  # scipy.signal costs seconds to import; only this needs it

    n = len(lon_accel) // COMFORT_CHUNK
    out = np.zeros(n, dtype=bool)
    for c in range(n):
        sl = slice(c * COMFORT_CHUNK, (c + 1) * COMFORT_CHUNK)

        def sg(x: np.ndarray, deriv: int = 0, sl: slice = sl) -> np.ndarray:
            return savgol_filter(np.asarray(x[sl], np.float64), SG_WINDOW, SG_ORDER, deriv=deriv, delta=dt)

        lon, lat, yaw = sg(lon_accel), sg(lat_accel), sg(yaw_rate)
        lon_jerk, lat_jerk, yaw_accel = sg(lon_accel, 1), sg(lat_accel, 1), sg(yaw_rate, 1)
        out[c] = bool(
            np.all((lon > LON_ACCEL_BOUNDS[0]) & (lon < LON_ACCEL_BOUNDS[1]))
            and np.all(np.abs(lat) < MAX_ABS_LAT_ACCEL)
            and np.all(np.hypot(lon_jerk, lat_jerk) < MAX_ABS_JERK)
            and np.all(np.abs(lon_jerk) < MAX_ABS_LON_JERK)
            and np.all(np.abs(yaw_accel) < MAX_ABS_YAW_ACCEL)
            and np.all(np.abs(yaw) < MAX_ABS_YAW_RATE)
        )
    return out


def route_comfort(speed: np.ndarray, heading: np.ndarray, dt: float = 0.1) -> float | None:
    """Share (0-100 %) of comfortable 20-frame chunks of a route; None if it has no full chunk."""
    kin = ego_kinematics(speed, heading, dt)
    chunks = comfortable_chunks(kin["lon_accel"], kin["lat_accel"], kin["yaw_rate"], dt)
    return None if len(chunks) == 0 else 100.0 * float(chunks.mean())


# ----------------------------------------------------------------------------- efficiency

EFFICIENCY_SECTIONS = 4  # MinimumSpeedRouteTest checkpoints per route
EFFICIENCY_MAX = 1000.0  # Bench2Drive drops larger percentages


def route_efficiency(
    progress_fraction: np.ndarray,
    ego_speed: np.ndarray,
    traffic_speed: np.ndarray,
    sections: int = EFFICIENCY_SECTIONS,
) -> float | None:
    """Ego speed relative to surrounding traffic, in %, averaged over route sections.

    Args:
        progress_fraction: (N,) route progress in [0, 1] at each frame; assigns frames to sections.
        ego_speed: (N,) ego speed, m/s.
        traffic_speed: (N,) mean speed of the surrounding vehicles, NaN where there are none.
    Returns:
        The mean over sections that saw traffic moving, or None if none did.
    """
    progress_fraction = np.clip(np.asarray(progress_fraction, np.float64), 0.0, 1.0)
    section = np.minimum((progress_fraction * sections).astype(int), sections - 1)
    values = []
    for s in range(sections):
        mask = (section == s) & np.isfinite(traffic_speed)
        if not mask.any():
            continue
        traffic = float(np.mean(np.asarray(traffic_speed)[mask]))
        if traffic < 1e-3:  # everyone stands still: the ratio is undefined
            continue
        pct = 100.0 * float(np.mean(np.asarray(ego_speed)[mask])) / traffic
        if pct <= EFFICIENCY_MAX:
            values.append(pct)
    return float(np.mean(values)) if values else None


# ----------------------------------------------------------------------------- routes


@dataclass
class RouteOutcome:
    """Everything Bench2Drive's statistics need about one driven route."""

    route_id: int
    tags: tuple[str, ...]  # scenario families met along the route
    completion: float  # route completion, % in [0, 100]
    status: str  # one of STATUSES
    infractions: list[Infraction] = field(default_factory=list)
    outside_lane_pct: float = 0.0  # % of driven distance outside the drivable area
    efficiency: float | None = None  # %
    comfort: float | None = None  # %
    frames: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"unknown route status {self.status!r}; expected one of {STATUSES}")
        unknown = [t for t in self.tags if t not in FAMILY_ABILITIES]
        if unknown:
            raise ValueError(f"unknown scenario tags {unknown}; expected some of {sorted(FAMILY_ABILITIES)}")

    @property
    def penalty(self) -> float:
        p = 1.0
        for inf in self.infractions:
            p *= PENALTIES[inf.kind]
        return p * (1.0 - min(max(self.outside_lane_pct, 0.0), 100.0) / 100.0)

    @property
    def driving_score(self) -> float:
        return max(self.completion * self.penalty, 0.0)

    @property
    def success(self) -> bool:
        return self.status == COMPLETED and not self.infractions

    @property
    def abilities(self) -> tuple[str, ...]:
        skills = {a for t in self.tags for a in FAMILY_ABILITIES[t]}
        return tuple(a for a in ABILITIES if a in skills)

    def infraction_counts(self) -> dict[str, int]:
        counts = dict.fromkeys(PENALTIES, 0)
        for inf in self.infractions:
            counts[inf.kind] += 1
        return counts

    def to_row(self) -> dict:
        """A flat per-route CSV row."""
        row = {
            "route": self.route_id,
            "seed": self.seed,
            "tags": "+".join(self.tags),
            "status": self.status,
            "completion": round(self.completion, 3),
            "penalty": round(self.penalty, 4),
            "driving_score": round(self.driving_score, 3),
            "success": int(self.success),
            "efficiency": "" if self.efficiency is None else round(self.efficiency, 3),
            "comfort": "" if self.comfort is None else round(self.comfort, 3),
            "outside_lane_pct": round(self.outside_lane_pct, 3),
            "frames": self.frames,
        }
        row.update(self.infraction_counts())
        return row


def summarize(outcomes: Sequence[RouteOutcome]) -> dict:
    """Bench2Drive's aggregate numbers over a route set (percentages, abilities as success %), with the
    driving score's 95 % percentile interval over 1000 resamplings of the routes (``ci_lo/driving_score``,
    ``ci_hi/driving_score``)."""
    if not outcomes:
        raise ValueError("summarize() needs at least one RouteOutcome; the route set was empty")
    eff = [o.efficiency for o in outcomes if o.efficiency is not None]
    comf = [o.comfort for o in outcomes if o.comfort is not None]
    abilities: dict[str, float | None] = {}
    for skill in ABILITIES:
        routes = [o for o in outcomes if skill in o.abilities]
        abilities[skill] = 100.0 * float(np.mean([o.success for o in routes])) if routes else None
    scored = [v for v in abilities.values() if v is not None]
    counts = dict.fromkeys(PENALTIES, 0)
    for o in outcomes:
        for k, v in o.infraction_counts().items():
            counts[k] += v
    from lady.eval.bootstrap import bootstrap_interval

    ds = np.array([o.driving_score for o in outcomes], dtype=float)[:, None]
    lo, hi = bootstrap_interval(ds, np.ones_like(ds))  # 95 %, 1000 resamplings of the routes
    return {
        "routes": len(outcomes),
        "driving_score": float(ds.mean()),
        "ci_lo/driving_score": float(lo[0]),
        "ci_hi/driving_score": float(hi[0]),
        "success_rate": 100.0 * float(np.mean([o.success for o in outcomes])),
        "route_completion": float(np.mean([o.completion for o in outcomes])),
        "infraction_penalty": float(np.mean([o.penalty for o in outcomes])),
        "efficiency": float(np.mean(eff)) if eff else None,
        "comfort": float(np.mean(comf)) if comf else None,
        "abilities": abilities,
        "ability_mean": float(np.mean(scored)) if scored else None,
        "infractions": counts,
    }
