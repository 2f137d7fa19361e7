"""Learning-rate schedules and parameter groups (DiffusionDrive's recipe, `reference/navsim.md` §6.4).

DiffusionDrive trains with AdamW, a linear warm-up over 3 epochs and a cosine decay to 1e-6 over 100
epochs, and gives every parameter whose name contains ``image_encoder`` half the learning rate.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import nn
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


def parameter_groups(
    model: nn.Module, lr: float, image_encoder_lr_mult: float = 1.0, image_encoder_key: str = "image_encoder"
) -> list[dict]:
    """Split trainable parameters into the image-encoder group (lr x mult) and the rest.

    Returns optimizer parameter groups; an empty group is left out.
    """
    encoder, rest = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        (encoder if image_encoder_key and image_encoder_key in name else rest).append(param)
    groups = []
    if rest:
        groups.append({"params": rest, "lr": lr, "name": "main"})
    if encoder:
        groups.append({"params": encoder, "lr": lr * image_encoder_lr_mult, "name": image_encoder_key})
    return groups


def count_parameters(params: Iterable[torch.nn.Parameter]) -> int:
    return sum(p.numel() for p in params)
