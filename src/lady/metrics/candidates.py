"""Candidate trajectories of the scorer agreement report (``lady.metrics.agreement``).

    cands, names = candidates(expert, speed, default_anchors())   # (M, 8, 3) in the ego frame
    model = ModelCandidates("outputs/train/runs/<stamp>/checkpoints/last.ckpt", profile="tiny")
    poses = model(snaps, world, frame)                             # (K, 8, 3): the model's candidates

The perturbations are those a planner's candidate set holds in practice: the expert, lateral offsets,
speed scalings, hard brakes along the expert's path and a fan of constant-curvature arcs. With a
checkpoint, the model's own candidates at the token join them: the token's history frames are rendered
from the recorded drive and streamed through ``LADY.plan`` (as ``lady.simulate`` and the NAVSIM agent
do), and the last frame's candidate set (before the judge picks one) is kept.
"""

from __future__ import annotations

import numpy as np
import torch


def _arc(v: float, kappa: float, times: np.ndarray) -> np.ndarray:
    """(len(times), 3) poses of a constant-speed, constant-curvature drive from the origin."""
    s = v * times
    if abs(kappa) < 1e-9:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1)
    h = kappa * s
    return np.stack([np.sin(h) / kappa, (1 - np.cos(h)) / kappa, h], -1)


def default_anchors() -> np.ndarray:
    """(9, 8, 3) a fan of arcs: 3, 8 and 14 m/s at curvature -0.04, 0, 0.04 1/m."""
    t = 0.5 * np.arange(1, 9)
    return np.stack([_arc(v, k, t) for v in (3.0, 8.0, 14.0) for k in (-0.04, 0.0, 0.04)])


def candidates(expert: np.ndarray, speed: float, anchors: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The candidates of a token: (M, 8, 3) poses and their names.

    expert (8, 3) in the ego frame; speed the ego's (m/s); anchors (K, 8, 3).
    """
    t = 0.5 * np.arange(1, 9)
    out, names = [expert], ["expert"]
    ramp = np.minimum(t / 2.0, 1.0)  # lateral offsets reached after 2 s
    for d in (-2.0, -1.0, -0.5, 0.5, 1.0, 2.0):
        c = expert.copy()
        normal = np.stack([-np.sin(expert[:, 2]), np.cos(expert[:, 2])], -1)
        c[:, :2] += (d * ramp)[:, None] * normal
        out.append(c)
        names.append(f"lateral{d:+.1f}")
    for f in (0.0, 0.5, 0.8, 1.2, 1.5):
        c = expert.copy()
        c[:, :2] *= f  # scales the travelled distance (a straight-ish path: speed scaling)
        out.append(c)
        names.append(f"speed_x{f:.1f}")
    for decel in (3.0, 6.0, 9.0):
        dist = np.where(t < speed / decel, speed * t - decel * t**2 / 2, speed**2 / (2 * decel))
        # the expert's path, walked only ``dist`` far: interpolate along its polyline
        path = np.concatenate([np.zeros((1, 3)), expert])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
        if arc[-1] < 1e-3:
            c = np.zeros_like(expert)
        else:
            c = np.stack([np.interp(np.minimum(dist, arc[-1]), arc, path[:, i]) for i in range(3)], -1)
        out.append(c)
        names.append(f"brake{decel:.0f}")
    for i, a in enumerate(anchors):
        out.append(a)
        names.append(f"anchor{i}")
    return np.stack(out).astype(np.float64), names


class ModelCandidates:
    """A LADY checkpoint's candidate set at a token of a recorded synthetic drive.

    ``ckpt_path``: a ``lady.train`` checkpoint, read only by :func:`lady.lit.checkpoint.load_planner`
    (weights-only, allow-listed config). ``profile``: the resolution profile the frames are rendered at;
    it must give the model's camera and LiDAR sizes. ``seed`` seeds the diffusion noise of each plan.
    """

    def __init__(self, ckpt_path: str, profile: str = "tiny", seed: int = 0, device: str = "cpu") -> None:
        from lady.data.schema import get_profile
        from lady.lit.checkpoint import load_planner
        from lady.synth.render import Renderer

        self.net = load_planner(ckpt_path, device)
        self.device = torch.device(device)
        self.seed = seed
        p = get_profile(profile)
        want = (
            tuple(getattr(self.net, "camera_hw", p.camera_hw)),
            tuple(getattr(self.net, "lidar_hw", p.lidar_hw)),
        )
        if want != (tuple(p.camera_hw), tuple(p.lidar_hw)):
            raise ValueError(
                f"agreement: ckpt_path={ckpt_path} takes camera {want[0]} and LiDAR {want[1]}, but profile="
                f"{profile!r} renders {tuple(p.camera_hw)} and {tuple(p.lidar_hw)}; pass the profile the "
                "model was trained at"
            )
        self.renderer = Renderer.get(profile)
        self.history_frames = max(int(getattr(self.net, "history_frames", 1)), 1)

    @torch.no_grad()
    def __call__(self, snaps: list, world, frame: int, steps_per_frame: int = 5) -> np.ndarray:
        """(K, 8, 3) float64 candidate poses of the model at ``frame`` of a recorded drive (its 10 Hz
        ``snaps`` and ``world``), in the ego frame: the frames ``frame - history_frames + 1 ... frame``
        streamed from the warm state."""
        from lady.data.datasets import FEATURE_KEYS

        state = self.net.init_state(1, self.device)
        outputs = None
        for f in range(max(0, frame - self.history_frames + 1), frame + 1):
            feats = self.renderer.features(snaps[f * steps_per_frame], world)
            batch = {new: feats[old][None].to(self.device) for old, new in FEATURE_KEYS.items()}
            generator = torch.Generator(self.device).manual_seed(self.seed) if f == frame else None
            _, outputs, state = self.net.plan(batch, state, generator=generator)
        return outputs["candidates"][0].double().cpu().numpy()


__all__ = ["ModelCandidates", "candidates", "default_anchors"]
