"""Road networks: a route of straights, curves and junctions, its lanes, and the ground raster.

The ego's route is a chain of pieces laid end to end from the origin. Every road has the same cross
section: ``n_lanes`` lanes per direction of ``LANE_WIDTH_M`` (right-hand traffic: the ego's lanes are
to the right of the road's reference line), a parking shoulder on each side and a sidewalk beyond.
Junctions are 4-way or T; a cross road runs through each. The ground is painted once into a raster
(``GroundMap``) that the camera, the BEV map and the drivable-area record all sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, ImageDraw

from lady.synth.geometry import Polyline

LANE_WIDTH_M = 3.5
SHOULDER_M = 2.5
SIDEWALK_M = 3.0
JUNCTION_FLARE_M = 4.0  # junction half size = road half width + flare, so turns have a usable radius
ARM_LENGTH_M = 45.0
CROSSWALK_M = 3.0
RASTER_RES_M = 0.25

# Ground codes of GroundMap.surface.
GRASS, ROAD, SIDEWALK, MARK_WHITE, MARK_YELLOW, STRIPE = 0, 1, 2, 3, 4, 5
DRIVABLE_CODES = (ROAD, MARK_WHITE, MARK_YELLOW, STRIPE)


@dataclass(frozen=True)
class Piece:
    """One stretch of the route: ``straight`` (length), ``arc`` (radius, angle) or ``junction``."""

    kind: str
    length: float = 0.0
    radius: float = 0.0
    angle: float = 0.0  # arc: signed turn (left positive); junction: the turn taken, 0 or +-pi/2
    junction_kind: str = "4way"  # "4way" | "T"
    control: str = "priority"  # "priority" (the route yields) | "signal" (timed traffic light)


@dataclass
class Junction:
    center: np.ndarray  # (2,)
    heading: float  # the route's heading when it enters
    half: float  # half size of the junction square
    arms: list[float]  # world headings of the arms pointing away from the centre
    route_arms: tuple[float, float]  # (entry arm, exit arm) headings
    control: str
    s_entry: float  # route arc length where the route enters the square
    s_exit: float
    turn: float
    light_period: tuple[float, float, float] = (10.0, 3.0, 13.0)  # green, yellow, red of the route axis
    light_offset: float = 0.0


@dataclass
class Lane:
    path: Polyline
    kind: str  # "route" (ego direction) | "opposite" | "cross"
    offset: float  # lateral offset from the reference line (route lanes) or the cross road's axis
    junction: int = -1  # cross lanes: their junction
    axis: int = 0  # cross lanes: 0 = the route's entry axis, 1 = the lateral axis
    # stops: light axis 2 is axis 0 behind a protected left-turn phase (``actors.light_state``)
    successor: tuple[int, float] | None = None  # (lane id, arc length) a vehicle moves to at the end
    stops: list[tuple[float, int, int]] = field(default_factory=list)  # (s of stop line, junction, axis)


def _arc_points(pose: np.ndarray, radius: float, angle: float, step: float = 0.5) -> np.ndarray:
    n = max(int(abs(angle) * radius / step), 2)
    side = np.sign(angle)
    cx = pose[0] - side * radius * np.sin(pose[2])
    cy = pose[1] + side * radius * np.cos(pose[2])
    a0 = pose[2] - side * np.pi / 2
    a = a0 + np.linspace(0, angle, n + 1)
    return np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a)], -1)


class Route:
    """The route's reference line, its pieces and junctions, and every lane near it."""

    def __init__(self, pieces: list[Piece], n_lanes: int = 1, start_pose=(0.0, 0.0, 0.0)):
        self.n_lanes = n_lanes
        self.half_width = n_lanes * LANE_WIDTH_M + SHOULDER_M
        self.junction_half = self.half_width + JUNCTION_FLARE_M
        self.pieces = pieces
        self.junctions: list[Junction] = []
        self.piece_s: list[tuple[float, float]] = []
        pose = np.array(start_pose, dtype=np.float64)
        pts = [pose[:2][None]]
        s = 0.0
        for p in pieces:
            if p.kind == "straight":
                seg = pose[:2] + np.linspace(0, p.length, max(int(p.length / 0.5), 2) + 1)[
                    :, None
                ] * np.array([np.cos(pose[2]), np.sin(pose[2])])
                length, new_heading = p.length, pose[2]
            elif p.kind == "arc":
                seg = _arc_points(pose, p.radius, p.angle)
                length, new_heading = abs(p.angle) * p.radius, pose[2] + p.angle
            elif p.kind == "junction":
                jh = self.junction_half
                fwd = np.array([np.cos(pose[2]), np.sin(pose[2])])
                center = pose[:2] + jh * fwd
                if p.angle == 0:
                    seg = pose[:2] + np.linspace(0, 2 * jh, int(4 * jh) + 1)[:, None] * fwd
                    length = 2 * jh
                else:
                    seg = _arc_points(pose, jh, p.angle)
                    length = abs(p.angle) * jh
                new_heading = pose[2] + p.angle
                arms = [pose[2] + np.pi, pose[2], pose[2] + np.pi / 2, pose[2] - np.pi / 2]
                if p.junction_kind == "T":
                    # drop an arm the route does not use: the front one on a turn, else a side
                    drop = pose[2] if p.angle != 0 else pose[2] - np.pi / 2
                    arms = [a for a in arms if not np.isclose(a, drop)]
                self.junctions.append(
                    Junction(
                        center,
                        float(pose[2]),
                        jh,
                        arms,
                        (pose[2] + np.pi, new_heading),
                        p.control,
                        s,
                        s + length,
                        p.angle,
                    )
                )
            else:
                raise ValueError(f"unknown piece kind {p.kind!r}; expected straight, arc or junction")
            pts.append(seg[1:])
            self.piece_s.append((s, s + length))
            s += length
            pose = np.array([seg[-1, 0], seg[-1, 1], new_heading])
        self.reference = Polyline(np.concatenate(pts), ds=0.5)
        self.length = self.reference.length
        self.lane_offsets = -(np.arange(n_lanes) + 0.5) * LANE_WIDTH_M  # ego-direction lanes, right of ref
        self.lanes: list[Lane] = []
        self._build_lanes()

    # ------------------------------------------------------------------ lanes
    def offset_points(self, offset: float, s0: float = 0.0, s1: float | None = None) -> np.ndarray:
        ref = self.reference
        s1 = ref.length if s1 is None else s1
        m = (ref.s >= s0) & (ref.s <= s1)
        p, h = ref.points[m], ref.heading[m]
        return p + offset * np.stack([-np.sin(h), np.cos(h)], -1)

    def _build_lanes(self) -> None:
        for o in self.lane_offsets:
            self.lanes.append(Lane(Polyline(self.offset_points(o)), "route", float(o)))
        for o in self.lane_offsets:
            self.lanes.append(Lane(Polyline(self.offset_points(-o)[::-1]), "opposite", float(-o)))
        n_route = len(self.lanes)
        for ji, j in enumerate(self.junctions):
            route_arms = [float(np.mod(a, 2 * np.pi)) for a in j.route_arms]
            for arm in j.arms:
                if any(np.isclose(np.mod(arm, 2 * np.pi), a) for a in route_arms):
                    continue  # traffic from the route's own arms is on the route lanes
                u = -np.array([np.cos(arm), np.sin(arm)])  # travel direction: towards and through the centre
                left = np.array([-u[1], u[0]])
                far = arm + np.pi
                far_is_route = any(np.isclose(np.mod(far, 2 * np.pi), a) for a in route_arms)
                far_exists = any(np.isclose(np.mod(far - a, 2 * np.pi), 0) for a in j.arms)
                end = j.half + (8.0 if far_is_route else ARM_LENGTH_M) if far_exists else 0.0
                axis = 0 if np.isclose(np.cos(arm - j.heading) ** 2, 1.0) else 1
                # oncoming traffic of a left turn at a light waits out the route's protected phase
                stop_axis = 2 if axis == 0 and j.control == "signal" and j.turn > 0 else axis
                for o in self.lane_offsets:
                    a = j.center + o * left - (j.half + ARM_LENGTH_M) * u
                    b = j.center + o * left + end * u
                    lane = Lane(Polyline(np.stack([a, b])), "cross", float(o), junction=ji, axis=axis)
                    if far_is_route:
                        lane.successor = self._find_successor(b, np.arctan2(u[1], u[0]), n_route)
                    lane.stops.append((ARM_LENGTH_M - CROSSWALK_M - 1.0, ji, stop_axis))
                    self.lanes.append(lane)
        # stop lines of the route and opposite lanes, one per junction they enter
        for lane in self.lanes[:n_route]:
            for ji, j in enumerate(self.junctions):
                if lane.kind == "route":
                    p = self.reference.interp(j.s_entry - CROSSWALK_M - 1.0)
                    axis = 0
                else:
                    p = self.reference.interp(j.s_exit + CROSSWALK_M + 1.0)
                    axis = 0 if np.isclose(np.cos(j.turn) ** 2, 1.0) else 1
                s, lat = lane.path.project(p[:2])
                if 0 < s < lane.path.length:
                    lane.stops.append((s, ji, axis))
            lane.stops.sort()

    def _find_successor(self, xy: np.ndarray, heading: float, n_route: int) -> tuple[int, float] | None:
        for li in range(n_route):
            s, lat = self.lanes[li].path.project(xy)
            h = self.lanes[li].path.interp(s)[2]
            if abs(lat) < 0.6 and np.cos(h - heading) > 0.9 and 0 < s < self.lanes[li].path.length:
                return li, s
        return None

    def in_junction(self, s: float) -> int:
        """Index of the junction whose square the route is in at arc length ``s``, else -1."""
        for ji, j in enumerate(self.junctions):
            if j.s_entry <= s <= j.s_exit:
                return ji
        return -1


class GroundMap:
    """Ground raster of the whole route: surface codes and lane centerlines at ``RASTER_RES_M``.

    ``surface[i, j]`` covers world x = x0 + (i + .5) r, y = y0 + (j + .5) r.
    """

    def __init__(self, route: Route, res: float = RASTER_RES_M):
        self.res = res
        margin = route.half_width + SIDEWALK_M + ARM_LENGTH_M + route.junction_half + 5.0
        pts = route.reference.points
        self.x0 = float(np.floor(pts[:, 0].min() - margin))
        self.y0 = float(np.floor(pts[:, 1].min() - margin))
        nx = int(np.ceil((pts[:, 0].max() + margin - self.x0) / res))
        ny = int(np.ceil((pts[:, 1].max() + margin - self.y0) / res))
        surf = Image.new("L", (ny, nx), GRASS)  # PIL (width, height) = (y cells, x cells)
        cent = Image.new("L", (ny, nx), 0)
        self._paint(route, ImageDraw.Draw(surf), ImageDraw.Draw(cent))
        self.surface = np.asarray(surf)  # (nx, ny) uint8
        self.centerline = np.asarray(cent).astype(bool)
        self.drivable = np.isin(self.surface, DRIVABLE_CODES)
        self._padded: dict[str, np.ndarray] = {}  # layer -> raveled copy with a zero border (sample)

    def _px(self, xy: np.ndarray) -> list[tuple[float, float]]:
        xy = np.atleast_2d(xy)
        return [(float(p[1]), float(p[0])) for p in (xy - [self.x0, self.y0]) / self.res]

    def _band(self, d: ImageDraw.ImageDraw, pts: np.ndarray, half: float, code: int) -> None:
        # filled polygons between the two offset lines (PIL's wide polylines leave holes at joints)
        t = np.gradient(pts, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        n = np.stack([-t[:, 1], t[:, 0]], 1)
        left, right = pts + half * n, pts - half * n
        for k in range(0, len(pts) - 1, 40):
            sl = slice(k, min(k + 41, len(pts)))
            d.polygon(self._px(np.concatenate([left[sl], right[sl][::-1]])), fill=code)

    def _lines(
        self, d: ImageDraw.ImageDraw, pts: np.ndarray, code: int, width_m: float = 0.15, dash: bool = False
    ) -> None:
        w = max(int(round(width_m / self.res)), 1)
        if not dash:
            d.line(self._px(pts), fill=code, width=w)
            return
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        on = (s % 9.0) < 3.0  # 3 m dashes, 6 m gaps
        for k in range(len(pts) - 1):
            if on[k]:
                d.line(self._px(pts[k : k + 2]), fill=code, width=w)

    def _paint(self, route: Route, ds: ImageDraw.ImageDraw, dc: ImageDraw.ImageDraw) -> None:
        hw, jh = route.half_width, route.junction_half
        arms = []
        for j in route.junctions:
            for a in j.arms:
                u = np.array([np.cos(a), np.sin(a)])
                arms.append((j, u, np.stack([j.center, j.center + (jh + ARM_LENGTH_M) * u])))
        # sidewalks first, then road over them: what no road covers stays sidewalk (junction corners)
        self._band(ds, route.reference.points, hw + SIDEWALK_M, SIDEWALK)
        for _, _, seg in arms:
            self._band(ds, seg, hw + SIDEWALK_M, SIDEWALK)
        for j in route.junctions:
            self._square(ds, j, jh + SIDEWALK_M, SIDEWALK)
        self._band(ds, route.reference.points, hw, ROAD)
        for _, _, seg in arms:
            self._band(ds, seg, hw, ROAD)
        for j in route.junctions:
            self._square(ds, j, jh, ROAD)
        # markings along the route outside junctions, and along the junction arms
        spans, s_prev = [], 0.0
        for j in route.junctions:
            spans.append((s_prev, j.s_entry - CROSSWALK_M - 1.5))
            s_prev = j.s_exit + CROSSWALK_M + 1.5
        spans.append((s_prev, route.length))
        n = route.n_lanes
        for s0, s1 in spans:
            if s1 - s0 < 1.0:
                continue
            self._lines(ds, route.offset_points(0.0, s0, s1), MARK_YELLOW)
            for k in range(1, n + 1):
                for side in (-1, 1):
                    self._lines(
                        ds, route.offset_points(side * k * LANE_WIDTH_M, s0, s1), MARK_WHITE, dash=k < n
                    )
        for j, u, _ in arms:
            left = np.array([-u[1], u[0]])
            a0, a1 = j.center + (jh + CROSSWALK_M + 1.5) * u, j.center + (jh + ARM_LENGTH_M) * u
            self._lines(ds, np.stack([a0, a1]), MARK_YELLOW)
            for k in range(1, n + 1):
                for side in (-1, 1):
                    o = side * k * LANE_WIDTH_M * left
                    self._lines(ds, np.stack([a0 + o, a1 + o]), MARK_WHITE, dash=k < n)
            # zebra crossing at the arm's mouth: stripes along the arm, 0.5 m wide every metre
            for t in np.arange(-hw + 0.75, hw - 0.5, 1.0):
                p0 = j.center + jh * u + t * left
                self._lines(ds, np.stack([p0 + 0.3 * u, p0 + (CROSSWALK_M - 0.3) * u]), STRIPE, width_m=0.5)
            # stop line across the lanes arriving at the junction (their right is our left of u)
            c = j.center + (jh + CROSSWALK_M + 0.6) * u
            self._lines(ds, np.stack([c, c + n * LANE_WIDTH_M * left]), STRIPE, width_m=0.5)
        for lane in route.lanes:
            dc.line(self._px(lane.path.points), fill=1, width=max(int(round(0.5 / self.res)), 1))

    def _square(self, d: ImageDraw.ImageDraw, j: Junction, half: float, code: int) -> None:
        u = np.array([np.cos(j.heading), np.sin(j.heading)])
        v = np.array([-u[1], u[0]])
        corners = [j.center + half * (a * u + b * v) for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        d.polygon(self._px(np.stack(corners)), fill=code)

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raster indices (i, j) of world points (..., 2) and whether they fall inside the raster."""
        i = np.floor((xy[..., 0] - self.x0) / self.res).astype(np.int64)
        j = np.floor((xy[..., 1] - self.y0) / self.res).astype(np.int64)
        inside = (i >= 0) & (i < self.surface.shape[0]) & (j >= 0) & (j < self.surface.shape[1])
        return np.where(inside, i, 0), np.where(inside, j, 0), inside

    def sample(self, xy: np.ndarray, layer: str = "surface") -> np.ndarray:
        """Values of ``layer`` (surface | centerline | drivable) at world points (..., 2); 0 outside.

        Looked up in a copy of the layer with a border of zeros: indices are clipped onto the border.
        """
        dx = np.asarray(xy[..., 0] - self.x0)
        dy = np.asarray(xy[..., 1] - self.y0)
        return self._lookup(dx, dy, layer)

    def sample_local(
        self, x: np.ndarray, y: np.ndarray, pose: np.ndarray, layer: str = "surface"
    ) -> np.ndarray:
        """``sample`` at points given in the frame of ``pose`` (3,) by their coordinates x, y, which
        broadcast (a grid: x (H, 1), y (1, W)).

        The same values as ``sample(geometry.to_world(stack(broadcast_arrays(x, y), -1), pose), layer)``
        (the same arithmetic, without the stacked copies, and each product only once on a grid).
        """
        c, s = np.cos(pose[2]), np.sin(pose[2])
        wx = np.multiply(c, x)
        wx += pose[0]
        wx = wx - s * y
        wx -= self.x0
        wy = np.multiply(s, x)
        wy += pose[1]
        wy = wy + c * y
        wy -= self.y0
        return self._lookup(np.asarray(wx), np.asarray(wy), layer)

    def _lookup(self, dx: np.ndarray, dy: np.ndarray, layer: str) -> np.ndarray:
        # dx, dy: world offsets from the raster origin (x0, y0), fresh arrays (overwritten)
        flat = self._padded.get(layer)
        if flat is None:
            flat = self._padded[layer] = np.pad(getattr(self, layer), 1).ravel()
        nx, ny = self.surface.shape
        if math.frexp(self.res)[0] == 0.5:  # a power of two: dividing by it is multiplying by its inverse
            i = np.multiply(dx, 1.0 / self.res, out=dx)
            j = np.multiply(dy, 1.0 / self.res, out=dy)
        else:
            i = np.divide(dx, self.res, out=dx)
            j = np.divide(dy, self.res, out=dy)
        np.floor(i, out=i)
        np.floor(j, out=j)
        np.clip(i, -1, nx, out=i)
        np.clip(j, -1, ny, out=j)
        i *= ny + 2  # flat index (i + 1) * (ny + 2) + j + 1 in the padded layer
        i += j
        i += ny + 3
        return flat.take(i.astype(np.intp))
