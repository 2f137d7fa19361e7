"""Diffusion noise drawn per sample: a function of (seed, log, frame, candidate) only.

The planner's candidates start from anchors noised with a standard normal draw. Drawn per call, a
frame's noise depended on which other frames (and which other history lengths) shared its calls, so
one history length scored differently depending on what else was requested. Here candidate ``k`` of
frame ``token`` of ``log`` always gets the same (8, 2) draw for a given seed, whatever the batch.

    noise = sample_noise(seed=0, keys=[("log-a", "tok-3"), ("log-a", "tok-4")], shape=(20, 8, 2))
    outputs, state = model(batch, state, noise=noise)            # (2, 20, 8, 2)
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import torch


def sample_seed(seed: int, log: str, frame: str, candidate: int) -> int:
    """A 63-bit generator seed for one candidate of one frame (a stable hash, not Python's ``hash``)."""
    key = f"{int(seed)}\x1f{log}\x1f{frame}\x1f{int(candidate)}".encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") >> 1


def sample_noise(
    seed: int, keys: Sequence[tuple[str, str]], shape: tuple[int, ...], device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Standard-normal noise (len(keys), *shape) whose row i, candidate k depends on (seed, keys[i], k) only.

    keys: one (log, frame token) per output row; shape: one row's noise (M candidates, ...)."""
    if not shape:
        raise ValueError("shape must give at least the number of candidates, e.g. (20, 8, 2)")
    rows = []
    for log, frame in keys:
        cands = [
            torch.randn(shape[1:], generator=torch.Generator().manual_seed(sample_seed(seed, log, frame, k)))
            for k in range(shape[0])
        ]
        rows.append(torch.stack(cands))
    if not rows:
        return torch.zeros(0, *shape, device=device)
    return torch.stack(rows).to(device)  # (R, M, ...)
