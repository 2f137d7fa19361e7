"""History windows: the current token plus up to ``history_frames - 1`` earlier tokens of its log.

Frame t = T-1 of a window is the current token; t = T-1-k is the token k frame intervals earlier.
History that does not exist (log start) or is cut by a timestamp gap (a step longer than
``index.GAP_FACTOR`` intervals) is zero-filled at the FRONT and marked ``valid[t] = False`` (the
paper's rule); frames are never taken across a gap. Targets and metric belong to the current frame.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from typing import Any

import torch
from torch.utils.data import Dataset

from lady.data.datasets import SkipCounter, TokenReader
from lady.data.errors import CacheError
from lady.data.index import CacheIndex

__all__ = ["HistoryWindowDataset", "history_lengths"]


def history_lengths(follows_previous: Sequence[bool]) -> list[int]:
    """``out[i]``: how many tokens directly before token i are reachable without crossing a gap."""
    out, run = [], 0
    for i, f in enumerate(follows_previous):
        run = run + 1 if (i > 0 and f) else 0
        out.append(run)
    return out


def finish_window(sample: dict[str, Any], T: int, n_valid: int, log: str, token: str, scenario: Any) -> dict:
    """Add a window's ``valid`` mask (T,) (its last ``n_valid`` frames are real) and its identity keys."""
    valid = torch.zeros(T, dtype=torch.bool)
    valid[T - n_valid :] = True
    sample.update(valid=valid, token=token, log=log, scenario=scenario)
    return sample


class HistoryWindowDataset(Dataset):
    """Map-style dataset of history windows over ``logs`` of ``index``.

    A sample: camera (T, 3, H, W), lidar (T, 1, H, W), status (T, 8), valid (T,) bool, the current
    frame's trajectory (8, 3), agent_states (30, 5), agent_labels (30,), bev_semantic_map (Hb, Wb),
    metric (dict, when the reader has metric files), token, log, scenario (str).

    scenarios: keep only samples whose current token's tag is listed (None keeps all).
    tokens: keep only samples whose current token is listed (an official split); history frames still
    come from every token of the log.
    skip_bad_samples: a sample whose current token is unreadable is replaced by the next readable
    one (batch shapes stay fixed); an unreadable history frame ends the history there. Both are
    counted in ``skipped``. Without it the :class:`CacheError` propagates.
    """

    def __init__(
        self,
        reader: TokenReader,
        index: CacheIndex,
        logs: Sequence[str],
        history_frames: int,
        *,
        scenarios: Sequence[str] | None = None,
        skip_bad_samples: bool = False,
        tokens: Collection[str] | None = None,
    ):
        if history_frames < 1:
            raise ValueError(f"history_frames must be >= 1, got {history_frames}")
        unknown = [lg for lg in logs if lg not in index.logs]
        if unknown:
            raise ValueError(f"logs {unknown[:5]} are not in {index.cache_dir}/index.json")
        self.reader = reader
        self.index = index
        self.history_frames = history_frames
        self.skip_bad_samples = skip_bad_samples
        self.skipped = SkipCounter()
        keep = None if scenarios is None else set(scenarios)
        # (log, position in log, reachable history) per sample
        self.samples: list[tuple[str, int, int]] = []
        for lg in logs:
            entry = index.logs[lg]
            hist = history_lengths(entry.follows_previous(index.frame_interval_s))
            for i in range(len(entry)):
                if (keep is None or entry.scenario_of(i) in keep) and (
                    tokens is None or entry.tokens[i] in tokens
                ):
                    self.samples.append((lg, i, hist[i]))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, idx: int) -> dict[str, Any]:
        if not self.skip_bad_samples:
            return self._load(idx)
        for attempt in range(min(len(self), 100)):
            try:
                return self._load((idx + attempt) % len(self))
            except CacheError as e:
                self.skipped.add(e)
        raise RuntimeError(
            f"100 consecutive bad samples from index {idx}; the cache looks broken (see warnings)"
        )

    def _load(self, idx: int) -> dict[str, Any]:
        lg, i, hist = self.samples[idx]
        entry = self.index.logs[lg]
        T = self.history_frames
        n_hist = min(hist, T - 1)
        token = entry.tokens[i]
        sample: dict[str, Any] = dict(self.reader.targets(lg, token))
        if self.reader.has_metric:
            sample["metric"] = self.reader.metric(lg, token)
        frames = [self.reader.features(lg, token)]  # current first, then going back in time
        for k in range(1, n_hist + 1):
            try:
                frames.append(self.reader.features(lg, entry.tokens[i - k]))
            except CacheError as e:
                if not self.skip_bad_samples:
                    raise
                self.skipped.add(e)
                break  # a bad history frame ends the history: it is zero-filled like a gap
        zero = self.reader.zero_features()
        n_valid = len(frames)
        frames = [zero] * (T - n_valid) + frames[::-1]  # zero-filled at the front, oldest first
        for key in zero:
            sample[key] = torch.stack([f[key] for f in frames])  # (T, ...)
        return finish_window(sample, T, n_valid, lg, token, entry.scenario_of(i))
