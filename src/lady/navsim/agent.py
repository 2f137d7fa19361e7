"""``LadyAgent``: LADY behind NAVSIM's ``AbstractAgent`` interface, so NAVSIM's own scripts run it.

    python navsim/planning/script/run_pdm_score.py agent=lady_agent \
        agent.checkpoint_path=/path/to/last.ckpt experiment_name=lady split=test ...

(the agent YAML ships in this package: ``lady/navsim/conf/agent/lady_agent.yaml``; docs/navsim.md says
how NAVSIM's Hydra finds it). Features are built from ``AgentInput`` exactly as NAVSIM's Transfuser
builder defines them (the stitched l0 / f0 / r0 camera strip, the LiDAR BEV histogram of the points
above the split height, the ego status), once per history frame. ``compute_trajectory`` streams:
each history frame is absorbed into the carried state from ``LADY.init_state``, then the current
frame is planned, exactly as ``LADY.plan`` is stepped in this project.
"""

from __future__ import annotations

import inspect
from dataclasses import replace
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lady.navsim import require_devkit

require_devkit()

from navsim.agents.abstract_agent import AbstractAgent  # noqa: E402
from navsim.agents.transfuser.transfuser_config import TransfuserConfig  # noqa: E402
from navsim.agents.transfuser.transfuser_features import (  # noqa: E402
    TransfuserFeatureBuilder,
    TransfuserTargetBuilder,
)
from navsim.common.dataclasses import AgentInput, SensorConfig, Trajectory  # noqa: E402
from navsim.planning.training.abstract_feature_target_builder import AbstractFeatureBuilder  # noqa: E402
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling  # noqa: E402

# The strip TransfuserFeatureBuilder writes before any resizing (cv2.resize to 1024 x 256).
TRANSFUSER_CAMERA_HW = (256, 1024)
CAMERAS = ("cam_f0", "cam_l0", "cam_r0")


def transfuser_config(lidar_hw: tuple[int, int], lidar_range_m: float = 32.0) -> TransfuserConfig:
    """NAVSIM's Transfuser config with the LiDAR grid of a LADY model (``lidar_hw`` over +-range)."""
    ppm = lidar_hw[0] / (2 * lidar_range_m)
    if lidar_hw[0] != lidar_hw[1] or ppm != int(ppm):
        raise ValueError(
            f"the LiDAR histogram {lidar_hw} over +-{lidar_range_m} m is not a square grid with a whole "
            "number of pixels per metre, which NAVSIM's Transfuser builder needs"
        )
    r = int(lidar_range_m)
    return TransfuserConfig(
        lidar_min_x=-r, lidar_max_x=r, lidar_min_y=-r, lidar_max_y=r, pixels_per_meter=float(ppm)
    )


class LadyFeatureBuilder(AbstractFeatureBuilder):
    """This project's multi-frame input from an ``AgentInput``: camera (T, 3, Hc, Wc), lidar (T, 1, Hl,
    Wl), status (T, 8), valid (T,), for the last ``history_frames`` frames (zero-filled and marked
    invalid in front when the input has fewer, as the training windows are)."""

    def __init__(self, camera_hw: tuple[int, int], lidar_hw: tuple[int, int], history_frames: int):
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        self.camera_hw, self.lidar_hw = tuple(camera_hw), tuple(lidar_hw)
        self.history_frames = history_frames
        self._transfuser = TransfuserFeatureBuilder(transfuser_config(self.lidar_hw))

    def get_unique_name(self) -> str:
        return "lady_feature"

    def frame_features(self, agent_input: AgentInput, i: int) -> dict[str, torch.Tensor]:
        """camera (3, Hc, Wc), lidar (1, Hl, Wl), status (8,) of frame ``i`` of ``agent_input``."""
        cams = agent_input.cameras[i]
        for name in CAMERAS:
            if getattr(cams, name).image is None:
                raise ValueError(
                    f"AgentInput frame {i} has no {name} image; LadyAgent.get_sensor_config asks NAVSIM to "
                    "load cam_f0, cam_l0, cam_r0 and lidar_pc for every history frame it uses"
                )
        if agent_input.lidars[i].lidar_pc is None:
            raise ValueError(f"AgentInput frame {i} has no lidar_pc point cloud")
        one = AgentInput([agent_input.ego_statuses[i]], [cams], [agent_input.lidars[i]])
        f = self._transfuser.compute_features(one)
        camera = f["camera_feature"]  # (3, 256, 1024)
        if tuple(camera.shape[-2:]) != self.camera_hw:
            # area averaging: an integer downscale of a block-constant image gives its blocks back
            camera = F.interpolate(camera[None], size=self.camera_hw, mode="area")[0]
        return {"camera": camera, "lidar": f["lidar_feature"], "status": f["status_feature"]}

    def compute_features(self, agent_input: AgentInput) -> dict[str, torch.Tensor]:
        n = len(agent_input.ego_statuses)
        used = list(range(max(0, n - self.history_frames), n))
        frames = [self.frame_features(agent_input, i) for i in used]
        pad = self.history_frames - len(frames)
        out = {}
        for key in ("camera", "lidar", "status"):
            x = torch.stack([f[key] for f in frames])  # (t, ...)
            out[key] = torch.cat([x.new_zeros(pad, *x.shape[1:]), x]) if pad else x  # (T, ...)
        out["valid"] = torch.arange(self.history_frames) >= pad  # (T,)
        return out


class LadyAgent(AbstractAgent):
    """LADY as a NAVSIM agent.

    Args:
        checkpoint_path: a ``lady.train`` checkpoint (``initialize`` loads it); or pass ``net``.
        net: an already built planner (tests, notebooks); ``checkpoint_path`` is then ignored.
        history_frames: frames the agent feeds per scene (default: the model's training history),
            capped by ``num_history_frames``.
        num_history_frames: history frames the scene filter provides (4 in every official split).
        seed: seeds the diffusion noise of each plan, so a scene always gets the same trajectory.
        lr, lr_patience, lr_factor: NAVSIM-side training (``get_optimizers``): the paper's Adam and
            ReduceLROnPlateau on ``val/loss`` (the metric NAVSIM's lightning module logs).
        device: where the model runs in ``compute_trajectory``.
    """

    requires_scene = False

    def __init__(
        self,
        checkpoint_path: str | None = None,
        net: nn.Module | None = None,
        history_frames: int | None = None,
        num_history_frames: int = 4,
        seed: int = 0,
        lr: float = 1e-4,
        lr_patience: int = 10,
        lr_factor: float = 0.5,
        device: str = "cpu",
        trajectory_sampling: TrajectorySampling | None = None,
    ):
        sampling = trajectory_sampling or TrajectorySampling(time_horizon=4, interval_length=0.5)
        if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters:
            super().__init__(trajectory_sampling=sampling)  # the v2 devkit keeps it on the agent
        else:
            super().__init__()
        self._trajectory_sampling = sampling
        if checkpoint_path is None and net is None:
            raise ValueError("LadyAgent needs checkpoint_path (a lady.train checkpoint) or net")
        self.checkpoint_path = checkpoint_path
        self._history_frames = history_frames
        self.num_history_frames = num_history_frames
        self.seed, self.lr, self.lr_patience, self.lr_factor = seed, lr, lr_patience, lr_factor
        self.device_name = device
        self.net = net

    # ------------------------------------------------------------------ AbstractAgent

    def name(self) -> str:
        return "lady_agent"

    def initialize(self) -> None:
        if self.net is None:
            from lady.lit.checkpoint import load_planner

            self.net = load_planner(self.checkpoint_path, self.device_name)
        self.net.to(self.device_name).eval()

    @property
    def history_frames(self) -> int:
        want = self._history_frames or getattr(self._model(), "history_frames", 1)
        return max(1, min(int(want), self.num_history_frames))

    def _model(self) -> nn.Module:
        # NAVSIM's training script never calls initialize(); the checkpoint is loaded on first use then.
        if self.net is None:
            self.initialize()
        return self.net

    def get_sensor_config(self) -> SensorConfig:
        n = self.num_history_frames
        frames = list(range(n - self.history_frames, n))
        names = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")
        cams = {c: (frames if c in CAMERAS else False) for c in names}
        return SensorConfig(**cams, lidar_pc=frames)

    def feature_builder(self) -> LadyFeatureBuilder:
        m = self._model()
        return LadyFeatureBuilder(m.camera_hw, m.lidar_hw, self.history_frames)

    def get_feature_builders(self) -> list[AbstractFeatureBuilder]:
        return [self.feature_builder()]

    def get_target_builders(self) -> list:
        m = self._model()
        # Transfuser's BEV map covers 32 m ahead x 64 m across; keep that extent at the model's size.
        h, w = m.bev_hw
        cfg = replace(
            transfuser_config(m.lidar_hw), bev_pixel_height=h, bev_pixel_width=w, bev_pixel_size=32.0 / h
        )
        return [TransfuserTargetBuilder(cfg)]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, Any]:
        """features: camera (B, T, 3, Hc, Wc), lidar (B, T, 1, Hl, Wl), status (B, T, 8) -> the model's
        outputs (``trajectory`` (B, 8, 3) among them), one parallel call over the T frames."""
        outputs, _ = self._model()(features)
        return outputs

    def compute_loss(self, features: dict, targets: dict, predictions: dict) -> torch.Tensor:
        return self._model().loss(predictions, {**features, **targets})["loss"]

    def get_optimizers(self) -> dict:
        optimizer = torch.optim.Adam(self._model().parameters(), lr=self.lr)
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", factor=self.lr_factor, patience=self.lr_patience
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "monitor": "val/loss"}}

    @torch.no_grad()
    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        """Stream the scene's history frames through ``LADY.plan`` from the warm state; the plan of
        the last (current) frame is the trajectory (8 poses, ego frame)."""
        model = self._model()
        model.eval()
        builder = self.feature_builder()
        n = len(agent_input.ego_statuses)
        device = next(model.parameters()).device
        state = model.init_state(1, device)
        trajectory = None
        for i in range(max(0, n - self.history_frames), n):
            frame = {key: v[None].to(device) for key, v in builder.frame_features(agent_input, i).items()}
            # only the current frame's plan is kept; its diffusion noise is seeded
            generator = torch.Generator(device).manual_seed(self.seed) if i == n - 1 else None
            trajectory, _, state = model.plan(frame, state, generator=generator)
        poses = trajectory[0].double().cpu().numpy()  # (8, 3)
        return Trajectory(poses, self._trajectory_sampling)
