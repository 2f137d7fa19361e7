"""LADY in the loop, with the three history modes of the closed-loop study.

``frames`` follows the evaluation rule of :mod:`lady.eval.history` (``T`` = the model's training
window ``history_frames``):

* ``1`` and any ``N <= T`` -- *padded*: the last ``N`` frames at the end of a ``T``-frame window with
  a zero-filled front, fused in one parallel call from the empty state (a training sample's shape).
* ``T < N < inf`` -- *sliding*: the last ``N`` frames streamed from the warm ``init_state``,
  recomputed at every plan.
* ``inf`` -- *carried*: the state is carried over the whole route through ``model.plan``.

On a route's first frame all three see the same input (one frame after ``T - 1`` zero frames), so
they plan the same trajectory. The diffusion noise of each plan is seeded by (seed, frame index) so
that modes and planners differ only in what they remember.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch

from lady.eval.history import HistoryLength, parse_history_length
from lady.model.state import state_tensors
from lady.sim.interface import SimWorld


def frame_to_batch(frame: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """``transfuser_feature`` tensors -> one-frame model input: camera (1, 3, H, W), lidar (1, 1, H, W),
    status (1, 8)."""
    try:
        return {
            "camera": frame["camera_feature"].float()[None].to(device),
            "lidar": frame["lidar_feature"].float()[None].to(device),
            "status": frame["status_feature"].float()[None].to(device),
        }
    except KeyError as err:
        raise KeyError(
            f"the world's frame lacks {err}; expected camera_feature, lidar_feature and status_feature"
        ) from None


class LadyPlanner:
    """A LADY model as a closed-loop :class:`~lady.sim.interface.Planner`.

    Args:
        model: a ``lady.model.LADY`` (eval mode is set here).
        frames: history length: ``1``, any positive integer, or ``"inf"``.
        seed: seeds the diffusion noise of every plan together with the frame index.
    """

    uses_sensors = True
    drives_itself = False

    def __init__(self, model: torch.nn.Module, frames: int | str | float = "inf", seed: int = 0) -> None:
        self.model = model.eval()
        self.history: HistoryLength = parse_history_length(frames)
        self.train_frames = int(model.history_frames)
        self.mode = self.history.mode(self.train_frames)
        self.seed = seed
        self.device = next(model.parameters()).device
        self.name = f"lady/frames={self.history.label}"
        self.reset()

    def reset(self) -> None:
        keep = self.train_frames if self.history.frames is None else self.history.frames
        self._window: deque[dict[str, torch.Tensor]] = deque(maxlen=max(keep, 1))
        self._state: Any = None
        self._t = 0
        # Diagnostics for long-run stability: per plan, the largest |x| over the carried state's
        # tensors and whether every output was finite.
        self.state_max_abs: list[float] = []
        self.outputs_finite: list[bool] = []

    def _generator(self) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(self.seed * 1_000_003 + self._t)

    @torch.no_grad()
    def plan(self, frame: dict[str, torch.Tensor], world: SimWorld | None = None) -> np.ndarray:
        current = frame_to_batch(frame, self.device)
        gen = self._generator()
        if self.mode == "log":
            state = self._state if self._state is not None else self.model.init_state(1, self.device)
            trajectory, outputs, self._state = self.model.plan(current, state, generator=gen)
            state = self._state
        else:
            self._window.append(current)
            frames = list(self._window)
            batch = {k: torch.stack([f[k] for f in frames], dim=1) for k in current}  # (1, n, ...)
            if self.mode == "padded":
                pad = self.train_frames - len(frames)
                if pad > 0:  # zero-filled front, exactly like a training window with missing history
                    batch = {k: torch.cat([v.new_zeros(v[:, :1].shape).expand(-1, pad, *v.shape[2:]), v], 1)
                             for k, v in batch.items()}  # fmt: skip
                outputs, state = self.model(batch, None, generator=gen)
            else:  # sliding
                outputs, state = self.model(batch, self.model.init_state(1, self.device), generator=gen)
            trajectory = outputs["trajectory"]
        self._t += 1
        tensors = state_tensors(state.fusion) if state is not None else []
        self.state_max_abs.append(max((float(t.abs().max()) for t in tensors), default=0.0))
        self.outputs_finite.append(
            bool(torch.isfinite(trajectory).all()) and bool(torch.isfinite(outputs["predicted_pdms"]).all())
        )
        return trajectory[0].double().cpu().numpy()  # (8, 3)
