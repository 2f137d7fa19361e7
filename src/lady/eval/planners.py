"""Planners the evaluation can score: a trained LADY checkpoint, or a baseline with the same call.

A LADY checkpoint is read by :func:`lady.lit.checkpoint.load_planner` (weights-only, allow-listed
config), the one loader of every command that takes ``ckpt_path``.

Every planner is called as ``outputs, state = planner(batch, state, all_frames=..., generator=...)``
with ``batch`` camera (B, T, 3, H, W), lidar (B, T, 1, H, W), status (B, T, 8), and has
``history_frames`` (its training window T_train) and ``init_state(batch_size, device)``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lady.utils.pylogger import RankedLogger

log = RankedLogger(__name__)


def checkpoint_run_config(ckpt_path: str | os.PathLike) -> Path | None:
    """``<run>/.hydra/config.yaml`` of the training run that wrote ``<run>/checkpoints/<x>.ckpt``.

    Its contents are data: instantiate from it only through :mod:`lady.utils.allowlist`.
    """
    path = Path(ckpt_path).resolve().parent.parent / ".hydra" / "config.yaml"
    return path if path.is_file() else None


class OutputsPlanner(nn.Module):
    """A history-free baseline behind the planner call: ``baseline(status (B, 8)) -> (B, 8, 3)``, fed the
    current frame's ego status (``lady.metrics.ConstantVelocityPlanner`` / ``EgoStatusMLP``).

    ``uses_history`` is False, so the evaluator scores it once per frame for all history lengths.
    """

    uses_history = False
    history_frames = 1

    def __init__(self, baseline: Any):
        super().__init__()
        self.baseline = baseline
        if isinstance(baseline, nn.Module):
            self.add_module("net", baseline)

    def init_state(self, batch_size: int = 1, device: Any = None) -> None:
        return None

    def forward(
        self,
        batch: dict[str, torch.Tensor],
        state: Any = None,
        *,
        all_frames: bool = False,
        generator: Any = None,
    ) -> tuple[dict[str, Any], None]:
        if all_frames:
            # Every frame becomes its own one-frame row: (B, T, ...) -> (B*T, 1, ...).
            batch = {k: v.flatten(0, 1)[:, None] for k, v in batch.items()}
        trajectory = self.baseline(batch["status"][:, -1])  # (N, 8, 3)
        # One candidate: its Best-of-N is Best-of-1, the plan itself.
        return {"trajectory": trajectory, "candidates": trajectory[:, None]}, None


def train_split_status(datamodule: Any, split: str = "train") -> tuple[torch.Tensor, torch.Tensor]:
    """Current ego status (N, 8) and logged trajectory (N, 8, 3) of every token of ``split``."""
    from lady.utils.progress import progress_bar

    reader, index = datamodule.reader, datamodule.index
    pairs = [(lg, tok) for lg in datamodule.split_logs[split] for tok in index.logs[lg].tokens]
    if not pairs:
        raise ValueError(f"the {split} split is empty; the ego-status MLP has nothing to fit")
    status, trajectory = [], []
    for lg, tok in progress_bar(pairs, desc=f"ego status ({split})", unit="token", leave=False):
        status.append(reader.features(lg, tok)["status"])
        trajectory.append(reader.targets(lg, tok)["trajectory"])
    return torch.stack(status), torch.stack(trajectory)


def fit_ego_mlp(mlp: nn.Module, datamodule: Any, **fit_kwargs: Any) -> list[float]:
    """Fit NAVSIM's ego-status MLP on the train split (it has no checkpoint of its own)."""
    status, trajectory = train_split_status(datamodule, "train")
    log.info(f"fitting the ego-status MLP on {len(status)} train tokens")
    return mlp.fit(status, trajectory, **fit_kwargs)
