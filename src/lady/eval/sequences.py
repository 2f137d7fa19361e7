"""Test logs as frame sequences: every token of a contiguous piece of a log, in time order.

A log is cut wherever its timestamps jump by more than one frame interval (``index.GAP_FACTOR``):
history is never carried across a gap, exactly as the training windows never reach across one, so
each piece is streamed from a fresh warm state.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from lady.data.datasets import TokenReader
from lady.data.index import CacheIndex

FRAME_KEYS = ("camera", "lidar", "status")


@dataclass
class FrameSequence:
    """``L`` consecutive frames of one log.

    frames: camera (L, 3, H, W), lidar (L, 1, H, W), status (L, 8).
    targets: the per-frame targets, trajectory (L, 8, 3) ... and ``metric`` {key: (L, ...)} if read.
    """

    log: str
    tokens: list[str]
    scenario: list[str]
    frames: dict[str, torch.Tensor]
    targets: dict[str, Any]

    def __len__(self) -> int:
        return len(self.tokens)

    def zero_frame(self) -> dict[str, torch.Tensor]:
        """One zero-filled frame (the padding of a short history): camera (3, H, W) ..."""
        return {k: torch.zeros_like(v[0]) for k, v in self.frames.items()}

    def target_batch(self, rows: Sequence[int]) -> dict[str, Any]:
        """The targets of frames ``rows`` as a collated window batch (what the metrics read)."""
        idx = torch.as_tensor(list(rows), dtype=torch.long)
        batch: dict[str, Any] = {
            k: v[idx] if torch.is_tensor(v) else {mk: mv[idx] for mk, mv in v.items()}
            for k, v in self.targets.items()
        }
        batch["token"] = [self.tokens[i] for i in rows]
        batch["log"] = [self.log] * len(idx)
        batch["scenario"] = [self.scenario[i] for i in rows]
        return batch


def contiguous_pieces(index: CacheIndex, log: str) -> list[range]:
    """Positions of ``log``'s tokens split at timestamp gaps."""
    follows = index.logs[log].follows_previous(index.frame_interval_s)
    pieces, start = [], 0
    for i in range(1, len(follows)):
        if not follows[i]:
            pieces.append(range(start, i))
            start = i
    pieces.append(range(start, len(follows)))
    return pieces


def iter_sequences(reader: TokenReader, index: CacheIndex, logs: Sequence[str]) -> Iterator[FrameSequence]:
    """One :class:`FrameSequence` per contiguous piece of each log, read lazily (one piece in memory)."""
    missing = [lg for lg in logs if lg not in index.logs]
    if missing:
        raise ValueError(f"logs {missing[:5]} are not in {index.cache_dir}/index.json")
    for log in logs:
        entry = index.logs[log]
        for piece in contiguous_pieces(index, log):
            tokens = [entry.tokens[i] for i in piece]
            feats = [reader.features(log, tok) for tok in tokens]
            targs = [reader.targets(log, tok) for tok in tokens]
            targets: dict[str, Any] = {k: torch.stack([t[k] for t in targs]) for k in targs[0]}
            if reader.has_metric:
                mets = [reader.metric(log, tok) for tok in tokens]
                targets["metric"] = {k: torch.stack([m[k] for m in mets]) for k in mets[0]}
            yield FrameSequence(
                log=log,
                tokens=tokens,
                scenario=[entry.scenario_of(i) for i in piece],
                frames={k: torch.stack([f[k] for f in feats]) for k in FRAME_KEYS},
                targets=targets,
            )
