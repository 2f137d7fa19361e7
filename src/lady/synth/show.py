"""Render one synthetic scene to a PNG: camera, LiDAR, BEV semantics with agents and the expert future.

    python -m lady.synth.show out=docs/images/synth_scene.png family=emergency_brake seed=3 frame=8

Arguments are ``key=value``: out, family (a schema.SCENARIO_FAMILIES name), seed, frame (2 Hz frame
index), profile (tiny | navsim).
"""

from __future__ import annotations

import sys

import numpy as np

from lady.data.schema import BEV_CLASSES, SCENARIO_FAMILIES
from lady.synth.generate import LogJob, build_world, simulate
from lady.synth.render import Renderer
from lady.synth.targets import STEPS_PER_FRAME, token_builders

BEV_RGB = (
    np.array(
        [
            [30, 30, 30],
            [110, 110, 115],
            [190, 180, 160],
            [250, 250, 250],
            [255, 140, 0],
            [40, 120, 255],
            [230, 40, 200],
        ]
    )
    / 255.0
)


def render_scene(
    out: str, family: str = "emergency_brake", seed: int = 3, frame: int = 8, profile: str = "navsim"
) -> None:
    """Simulate a one-family log and save a figure of frame ``frame`` to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if family not in SCENARIO_FAMILIES:
        raise SystemExit(f"unknown family {family!r}; expected one of {SCENARIO_FAMILIES}")
    world = build_world(LogJob("show", seed, (family,), frame + 1))
    snaps = simulate(world, frame + 1)
    b = token_builders(snaps, frame * STEPS_PER_FRAME, Renderer.get(profile), world)
    feat, tgt, met = b["transfuser_feature"], b["transfuser_target"], b["lady_metric"]
    fig = plt.figure(figsize=(14, 8.2))
    gs = fig.add_gridspec(2, 3, height_ratios=[1, 2.2])
    ax = fig.add_subplot(gs[0, :])
    ax.imshow(feat["camera_feature"].permute(1, 2, 0).numpy())
    cmd = ["left", "straight", "right", "unknown"][int(feat["status_feature"][:4].argmax())]
    v = float(feat["status_feature"][4])
    ax.set_title(f"camera_feature [l0 | f0 | r0]   family={family}  command={cmd}  v={v:.1f} m/s")
    ax.axis("off")
    traj = tgt["trajectory"].numpy()
    # LiDAR histogram: index [0, i = x-bin, j = y-bin]; drawn with x up and y (left) to the left
    ax = fig.add_subplot(gs[1, 0])
    ax.imshow(
        feat["lidar_feature"][0].numpy(),
        origin="lower",
        extent=(-32, 32, -32, 32),
        cmap="gray_r",
        vmin=0,
        vmax=1,
    )
    ax.plot(traj[:, 1], traj[:, 0], "r.-", label="expert future")
    ax.invert_xaxis()
    ax.set_title("lidar_feature (BEV histogram)")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    ax.legend(loc="lower left", fontsize=8)
    ax = fig.add_subplot(gs[1, 1])
    bev = tgt["bev_semantic_map"].long().numpy()
    ax.imshow(BEV_RGB[bev], origin="lower", extent=(-32, 32, 0, 32))
    states, labels = tgt["agent_states"].numpy(), tgt["agent_labels"].numpy()
    for x, y, h, length, width in states[labels]:
        c = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]]) * [length / 2, width / 2]
        rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
        pts = c @ rot.T + [x, y]
        ax.plot(pts[:, 1], pts[:, 0], "y-", lw=1)
    ax.plot(traj[:, 1], traj[:, 0], "r.-")
    ax.invert_xaxis()
    ax.set_xlim(32, -32)
    ax.set_ylim(0, 32)
    ax.set_title("bev_semantic_map + agent_states (yellow)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=BEV_RGB[i]) for i in range(len(BEV_CLASSES))]
    ax.legend(handles, BEV_CLASSES, loc="lower left", fontsize=7, ncol=2)
    ax = fig.add_subplot(gs[1, 2])
    x0, y0, r = met["drivable_origin_res"].tolist()
    hd, wd = met["drivable_area"].shape
    ax.imshow(
        met["drivable_area"].numpy(),
        origin="lower",
        extent=(y0, y0 + wd * r, x0, x0 + hd * r),
        cmap="Greens",
        alpha=0.6,
    )
    cl = met["centerline"].numpy()
    ax.plot(cl[:, 1], cl[:, 0], "b-", lw=1, label="route centerline")
    obj, valid, types = met["objects"].numpy(), met["objects_valid"].numpy(), met["objects_type"].numpy()
    colours = {0: "tab:blue", 1: "magenta", 2: "cyan", 3: "tab:orange"}
    for i in range(len(obj)):
        if valid[i].any():
            ax.plot(obj[i, valid[i], 1], obj[i, valid[i], 0], "-", color=colours[int(types[i])], lw=1)
            ax.plot(obj[i, valid[i], 1][:1], obj[i, valid[i], 0][:1], "o", color=colours[int(types[i])], ms=3)
    ax.plot(traj[:, 1], traj[:, 0], "r.-", label="expert future")
    ax.invert_xaxis()
    ax.set_xlim(y0 + wd * r, y0)
    ax.set_ylim(x0, x0 + hd * r)
    ax.set_title("lady_metric: drivable, centerline, object futures (4 s)")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    args = {
        "out": "synth_scene.png",
        "family": "emergency_brake",
        "seed": "3",
        "frame": "8",
        "profile": "navsim",
    }
    for a in sys.argv[1:] if argv is None else argv:
        k, sep, v = a.partition("=")
        if not sep or k not in args:
            raise SystemExit(f"bad argument {a!r}: expected key=value with key in {sorted(args)}")
        args[k] = v
    render_scene(args["out"], args["family"], int(args["seed"]), int(args["frame"]), args["profile"])
    print(f"wrote {args['out']}")


if __name__ == "__main__":
    main()
