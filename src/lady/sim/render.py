"""A bird's-eye GIF of one closed-loop route: road, actors, the ego and the plan it follows.

Drawn with PIL straight into a pixel grid (north up, the view centred ahead of the ego): a few
milliseconds a frame, so a whole route renders in seconds on a laptop CPU.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from lady.data.schema import ObjectType
from lady.sim.runner import RouteTrace
from lady.utils.io import atomic_write_bytes

COLORS = {
    -1: (214, 39, 40),  # ego
    int(ObjectType.VEHICLE): (31, 119, 180),
    int(ObjectType.PEDESTRIAN): (255, 127, 14),
    int(ObjectType.BICYCLE): (148, 103, 189),
    int(ObjectType.STATIC): (90, 90, 90),
}
PLAN_COLOR = (44, 160, 44)
EMPTY = (232, 232, 224)


def _corners(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    """(4, 2) world corners of an oriented box."""
    c, s = math.cos(h), math.sin(h)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _sample_background(
    image: np.ndarray,
    extent: tuple[float, float, float, float],
    x0: float,
    y1: float,
    scale: float,
    size: int,
) -> np.ndarray:
    """(size, size, 3) pixels of the view whose top-left corner is world (x0, y1), ``scale`` px per metre.

    ``image`` rows are y (origin lower), columns x, covering ``extent`` = (x0, x1, y0, y1).
    """
    h, w = image.shape[:2]
    rx, ry = (extent[1] - extent[0]) / w, (extent[3] - extent[2]) / h
    centres = (np.arange(size) + 0.5) / scale
    cols = np.floor((x0 + centres - extent[0]) / rx).astype(int)  # (size,) per pixel column
    rows = np.floor((y1 - centres - extent[2]) / ry).astype(int)  # (size,) per pixel row
    out = np.empty((size, size, 3), np.uint8)
    out[:] = EMPTY
    ok_r, ok_c = (rows >= 0) & (rows < h), (cols >= 0) & (cols < w)
    out[np.ix_(ok_r, ok_c)] = image[np.ix_(rows[ok_r], cols[ok_c])][..., :3]
    return out


def render_frames(
    trace: RouteTrace,
    every: int = 2,
    view_m: float = 30.0,
    size_px: int = 320,
    background: tuple[np.ndarray, tuple[float, float, float, float]] | None = None,
    title: str = "",
) -> list[Image.Image]:
    """Top-down frames of a recorded route (``RunConfig(record=True)``), one per ``every`` ticks.

    Args:
        trace: the recorded route.
        view_m: half width of the view, which is centred 0.4 * view_m ahead of the ego.
        background: optional (RGB image (H, W, 3) with rows = y from the bottom, extent (x0, x1, y0,
            y1) in metres), e.g. the world's ground raster.
    """
    if not trace.boxes:
        raise ValueError("the trace has no recorded frames; drive the route with RunConfig(record=True)")
    scale = size_px / (2 * view_m)
    frames = []
    for tick in range(0, len(trace.boxes), every):
        boxes = trace.boxes[tick]
        ego = next((b for b in boxes if b.kind == -1), boxes[0])
        cx = ego.x + 0.4 * view_m * math.cos(ego.heading)
        cy = ego.y + 0.4 * view_m * math.sin(ego.heading)
        x0, y1 = cx - view_m, cy + view_m

        def px(points: np.ndarray, x0: float = x0, y1: float = y1) -> list[tuple[float, float]]:
            return [(float((p[0] - x0) * scale), float((y1 - p[1]) * scale)) for p in points]

        if background is not None:
            canvas = Image.fromarray(_sample_background(*background, x0, y1, scale, size_px))
        else:
            canvas = Image.new("RGB", (size_px, size_px), EMPTY)
        draw = ImageDraw.Draw(canvas)
        if trace.centerline is not None:
            draw.line(px(trace.centerline), fill=(200, 200, 200), width=1)
        for box in sorted(boxes, key=lambda b: b.kind == -1):  # the ego on top
            draw.polygon(px(_corners(box.x, box.y, box.heading, box.length, box.width)),
                         fill=box.color or COLORS.get(box.kind, (0, 0, 0)))  # fmt: skip
        plan = px(trace.plans[tick][:, :2])
        draw.line(plan, fill=PLAN_COLOR, width=2)
        for u, v in plan[1:]:
            draw.ellipse((u - 2, v - 2, u + 2, v + 2), fill=PLAN_COLOR)
        draw.rectangle((0, 0, size_px, 12), fill=(255, 255, 255))
        draw.text((3, 1), f"{title}  t={tick / 10:.1f}s  v={trace.speed[tick]:.1f}m/s", fill=(0, 0, 0))
        frames.append(canvas.convert("P", palette=Image.ADAPTIVE, colors=32))
    return frames


def save_gif(frames: list[Image.Image], path: str | os.PathLike, fps: float = 5.0) -> Path:
    """Write an animated GIF atomically."""
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    buf = io.BytesIO()
    frames[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        duration=int(1000 / fps),
        loop=0,
        optimize=True,
    )
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path
