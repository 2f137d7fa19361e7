"""Boxes of the world's objects and traffic lights, in the layout the renderers and scorers read.

Pure functions of the actors (``Traffic``, pedestrians, static objects) and of the road network; the
:class:`~lady.synth.world.World` caches their results per step.
"""

from __future__ import annotations

import numpy as np

from lady.data.schema import ObjectType
from lady.synth.actors import (
    CAR_COLOURS,
    DT,
    LIGHT_HEAD_Z,
    PED_COLOUR,
    PED_SIZE_M,
    VEHICLE_HEIGHT_M,
    Pedestrian,
    StaticObject,
    Traffic,
)
from lady.synth.roads import CROSSWALK_M, LANE_WIDTH_M, Route

LIGHT_COLOURS = np.array([[0, 230, 60], [255, 200, 0], [255, 20, 20]], dtype=np.uint8)
POLE_COLOUR = np.array([90, 90, 90], dtype=np.uint8)


def object_rows(
    traffic: Traffic, peds: list[Pedestrian], static: tuple[np.ndarray, ...] | None, t: float
) -> tuple[np.ndarray, ...]:
    """ids (N,), types (N,), boxes (N, 5), world velocities (N, 2), z ranges (N, 2), colours (N, 3).

    Moving traffic first, then the pedestrians at time ``t``, then ``static`` (from :func:`static_rows`).
    """
    tb = traffic.boxes()
    tv = traffic.v[:, None] * np.stack([np.cos(tb[:, 2]), np.sin(tb[:, 2])], 1)
    ids = [traffic.id]
    types = [np.full(len(tb), int(ObjectType.VEHICLE))]
    boxes, vels = [tb], [tv]
    z = [np.broadcast_to((0.0, VEHICLE_HEIGHT_M), (len(tb), 2))]
    colours = [CAR_COLOURS[traffic.colour]]
    if peds:
        pb, pv = [], []
        for p in peds:
            xy, h = p.position(t)
            xy2, _ = p.position(t + DT)
            pb.append([xy[0], xy[1], h, PED_SIZE_M[0], PED_SIZE_M[1]])
            pv.append((xy2 - xy) / DT)
        ids.append(np.array([p.id for p in peds]))
        types.append(np.full(len(pb), int(ObjectType.PEDESTRIAN)))
        boxes.append(np.array(pb))
        vels.append(np.array(pv))
        z.append(np.broadcast_to((0.0, PED_SIZE_M[2]), (len(pb), 2)))
        colours.append(np.broadcast_to(PED_COLOUR, (len(pb), 3)))
    if static is not None:
        for part, rows in zip((ids, types, boxes, vels, z, colours), static):
            part.append(rows)
    return (
        np.concatenate(ids).astype(np.int64),
        np.concatenate(types).astype(np.int64),
        np.concatenate(boxes).reshape(-1, 5),
        np.concatenate(vels).reshape(-1, 2),
        np.concatenate(z).reshape(-1, 2),
        np.concatenate(colours).reshape(-1, 3).astype(np.uint8),
    )


def static_rows(statics: list[StaticObject]) -> tuple[np.ndarray, ...]:
    """ids, types, boxes, (zero) velocities, z ranges and colours of the static objects."""
    return (
        np.array([o.id for o in statics]),
        np.array([int(o.type) for o in statics]),
        np.stack([o.box for o in statics]),
        np.zeros((len(statics), 2)),
        np.array([[0.0, o.height] for o in statics]),
        np.stack([o.colour for o in statics]),
    )


def light_geometry(route: Route) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[int, list[int]]]]:
    """Camera-only boxes of the traffic lights (heads and poles) of ``route``'s signal junctions.

    Returns (M, 5) boxes, (M, 2) z ranges, (M, 3) uint8 colours with every head green, and
    ``[(junction, [rows of its two heads])]`` for recolouring the heads as the lights change.
    """
    boxes, z, colours, heads = [], [], [], []
    hw = route.half_width
    for ji, j in enumerate(route.junctions):
        if j.control != "signal":
            continue
        u = np.array([np.cos(j.heading), np.sin(j.heading)])
        left = np.array([-u[1], u[0]])
        d_lanes = -(route.n_lanes * LANE_WIDTH_M) / 2
        far = j.center + (j.half + 1.0) * u
        near = j.center - (j.half + CROSSWALK_M + 1.5) * u - (hw + 0.6) * left
        heads.append((ji, [len(boxes), len(boxes) + 1]))
        for c, head_d in ((far, d_lanes), (near, 0.0)):
            boxes.append([*(c + head_d * left), j.heading, 0.5, 0.9])
            z.append(LIGHT_HEAD_Z)
            colours.append(LIGHT_COLOURS[0])
        pole = far - (hw + 0.6) * left
        boxes += [
            [*pole, j.heading, 0.3, 0.3],
            [
                *(far + (d_lanes - 0.45) * left / 2 - (hw + 0.6) * left / 2),
                j.heading,
                0.2,
                hw + 0.6 + abs(d_lanes) - 0.5,
            ],
        ]
        z += [(0.0, LIGHT_HEAD_Z[1]), (LIGHT_HEAD_Z[1] - 0.2, LIGHT_HEAD_Z[1])]
        colours += [POLE_COLOUR, POLE_COLOUR]
        boxes.append([*near, j.heading, 0.3, 0.3])
        z.append((0.0, LIGHT_HEAD_Z[0]))
        colours.append(POLE_COLOUR)
    return (
        np.array(boxes).reshape(-1, 5),
        np.array(z).reshape(-1, 2),
        np.array(colours, np.uint8).reshape(-1, 3),
        heads,
    )
