"""Score the constant-velocity baseline on the same held-out logs as the planner."""

from __future__ import annotations

from typing import Any

import lightning as L
import torch

from lady.lit.module import update_metrics
from lady.utils.progress import progress_bar
from lady.utils.tensors import flatten_metrics


@torch.no_grad()
def score_baseline(datamodule: L.LightningDataModule, split: str, metrics: Any) -> dict[str, float]:
    """Constant-velocity plans for every sample of ``split`` ("val" | "test"), scored by ``metrics``.

    Returns ``{"<split>/<name>": value}``. Runs in this process over the whole split (no DDP
    sharding), so the numbers are exact.
    """
    from lady.metrics import ConstantVelocityPlanner

    planner = ConstantVelocityPlanner()
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    for batch in progress_bar(loader, desc=f"constant velocity ({split})", unit="batch", leave=False):
        plan = planner(batch["status"][:, -1])  # (B, 8, 3) from the current frame's ego status
        update_metrics(metrics, {"trajectory": plan}, batch)
    values = flatten_metrics(metrics.compute())
    return {f"{split}/{k}": float(v) for k, v in values.items()}
