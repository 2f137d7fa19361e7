"""Learning-rate schedules (DiffusionDrive's recipe).

DiffusionDrive trains with AdamW, a linear warm-up over 3 epochs and a cosine decay to 1e-6 over 100
epochs; the half learning rate of its image encoder is set by ``LadyModule.configure_optimizers``
(``model.image_encoder_lr_mult``).
"""

from __future__ import annotations

import math

import torch
from torch.optim.lr_scheduler import LambdaLR


class _WarmupCosineFactor:
    """lr multiplier at step ``s``: linear 0 -> 1 over ``warmup``, then cosine 1 -> ``floor`` at ``total``."""

    def __init__(self, warmup: int, total: int, floor: float):
        self.warmup, self.total, self.floor = warmup, total, floor

    def __call__(self, step: int) -> float:
        if self.warmup > 0 and step < self.warmup:
            # (step + 1): the first step already trains, with a small but non-zero lr.
            return (step + 1) / self.warmup
        span = max(1, self.total - self.warmup)
        progress = min(1.0, (step - self.warmup) / span)
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


class WarmupCosineLR(LambdaLR):
    """Linear warm-up then cosine decay to ``min_lr``, in units of the scheduler's interval.

    Args:
        optimizer: its groups' ``lr`` are the peak rates (each group decays to ``min_lr``
            scaled by its own peak, so the image-encoder group keeps its ratio).
        warmup: warm-up length (steps or epochs, as the scheduler is stepped).
        total: schedule length in the same unit; after it the lr stays at the floor.
        min_lr: floor for the group with the largest peak lr.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        warmup: int,
        total: int,
        min_lr: float = 0.0,
        last_epoch: int = -1,
    ):
        if warmup < 0 or total < 1 or min_lr < 0:
            raise ValueError(
                f"WarmupCosineLR needs warmup >= 0, total >= 1 and min_lr >= 0; got warmup={warmup}, "
                f"total={total}, min_lr={min_lr}"
            )
        peak = max(g["lr"] for g in optimizer.param_groups)
        floor = min(1.0, min_lr / peak) if peak > 0 else 0.0
        self.warmup, self.total, self.min_lr = warmup, total, min_lr
        super().__init__(optimizer, _WarmupCosineFactor(warmup, total, floor), last_epoch=last_epoch)
