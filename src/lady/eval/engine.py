"""Open-loop scoring of a planner at several inference history lengths (see ``lady.eval.history``).

For each frame sequence (a contiguous piece of a test log) and each history length ``N`` the
planner's outputs for every frame are produced by the rule of :mod:`lady.eval.history`:

* ``inf``: the sequence is streamed from ``init_state`` in chunks of ``stream_chunk`` frames
  (``all_frames=True`` returns the output of every frame; the fusion is causal, so that is the same
  as one frame per call);
* sliding ``N``: frames with ``t >= N`` get a parallel call over their ``N``-frame window from
  ``init_state`` (Contract 1: equal to streaming it); frames with ``t <= N - 1`` see the whole
  sequence so far, which is exactly the ``inf`` input, and take the ``inf`` outputs;
* padded ``N``: one parallel call over the zero-filled ``T_train`` window from the empty state.

The diffusion noise of a planner with a ``noise_shape`` (LADY) is drawn per (log, frame, candidate)
from the seed (:mod:`lady.eval.noise`), so a frame's plan never depends on which other frames or
history lengths were requested with it; other planners get a generator seeded per call.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch

from lady.eval.history import HistoryLength, padded_window
from lady.eval.noise import sample_noise
from lady.eval.sequences import FrameSequence
from lady.utils.progress import progress_bar
from lady.utils.tensors import flatten_metrics, to_device

# Per-frame outputs kept for scoring: everything with one row per frame except the big or nested ones.
_DROP_OUTPUTS = ("layers", "bev_semantic_map")


class SequencePlanner(Protocol):
    """What the evaluation needs from a planner (``lady.model.LADY`` satisfies it)."""

    history_frames: int

    def __call__(
        self,
        batch: dict[str, torch.Tensor],
        state: Any = None,
        *,
        all_frames: bool = False,
        generator: Any = None,
    ) -> tuple[dict[str, Any], Any]: ...

    def init_state(self, batch_size: int = 1, device: Any = None) -> Any: ...


@dataclass
class HistoryEvaluation:
    """Per history length: the metric results, and (if kept) the selected trajectory of every frame."""

    metrics: dict[str, dict[str, float]]
    trajectories: dict[str, list[torch.Tensor]] = field(
        default_factory=dict
    )  # label -> [(L, 8, 3)] per sequence


def _keep(outputs: dict[str, Any], n: int) -> dict[str, torch.Tensor]:
    return {
        k: v.detach()
        for k, v in outputs.items()
        if k not in _DROP_OUTPUTS and torch.is_tensor(v) and v.ndim >= 1 and v.shape[0] == n
    }


def _cat(parts: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _rows(outputs: dict[str, torch.Tensor], rows: Sequence[int] | slice) -> dict[str, torch.Tensor]:
    return {k: v[rows] for k, v in outputs.items()}


def _generator(device: torch.device, seed: int) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(seed)


class HistoryEvaluator:
    """Scores ``planner`` at ``lengths`` on frame sequences with one metric object per length.

    metric_factory: returns a fresh metric with ``compute() -> dict``; ``update_fn(metric, outputs,
    batch)`` feeds it (default: ``metric.update(outputs, batch)``).
    batch_size: windows per parallel call. stream_chunk: frames per streaming call.
    """

    def __init__(
        self,
        planner: SequencePlanner,
        lengths: Sequence[HistoryLength],
        metric_factory: Callable[[], Any],
        *,
        device: torch.device | str = "cpu",
        batch_size: int = 16,
        stream_chunk: int = 16,
        seed: int = 0,
        keep_trajectories: bool = False,
        update_fn: Callable[[Any, dict[str, torch.Tensor], dict[str, Any]], None] | None = None,
    ):
        if batch_size < 1 or stream_chunk < 1:
            raise ValueError(f"batch_size ({batch_size}) and stream_chunk ({stream_chunk}) must be >= 1")
        self.planner = planner
        self.lengths = list(lengths)
        self.train_frames = int(planner.history_frames)
        self.device = torch.device(device)
        self.batch_size = batch_size
        self.stream_chunk = stream_chunk
        self.seed = seed
        self.keep_trajectories = keep_trajectories
        self.update_fn = update_fn or (lambda metric, outputs, batch: metric.update(outputs, batch))
        self.metrics = {h.label: metric_factory() for h in self.lengths}
        for m in self.metrics.values():
            if hasattr(m, "to"):
                m.to(self.device)
        self.trajectories: dict[str, list[torch.Tensor]] = {h.label: [] for h in self.lengths}
        self._calls = 0

    # ------------------------------------------------------------------ planner calls

    def _call(
        self,
        frames: dict[str, torch.Tensor],
        state: Any,
        keys: Sequence[tuple[str, str]],
        all_frames: bool = False,
    ) -> dict[str, Any]:
        """One planner call; ``keys`` names the (log, token) of each output row, for the noise."""
        self._calls += 1
        g = _generator(self.device, self.seed * 1_000_003 + self._calls)
        batch = {k: v.to(self.device) for k, v in frames.items()}
        shape = getattr(self.planner, "noise_shape", None)
        if shape is None:
            return self.planner(batch, state, all_frames=all_frames, generator=g)
        noise = sample_noise(self.seed, keys, tuple(shape), self.device)
        return self.planner(batch, state, all_frames=all_frames, generator=g, noise=noise)

    def stream(self, seq: FrameSequence, upto: int) -> dict[str, torch.Tensor]:
        """Outputs for frames ``0 .. upto-1`` with the state carried from ``init_state`` (rows = frames)."""
        state = self.planner.init_state(1, self.device)
        parts = []
        for s in range(0, upto, self.stream_chunk):
            e = min(upto, s + self.stream_chunk)
            chunk = {k: v[None, s:e] for k, v in seq.frames.items()}  # (1, c, ...)
            keys = [(seq.log, tok) for tok in seq.tokens[s:e]]
            outputs, state = self._call(chunk, state, keys, all_frames=True)
            parts.append(_keep(outputs, e - s))
        return _cat(parts)

    def sliding(self, seq: FrameSequence, n: int, frames_t: Sequence[int]) -> dict[str, torch.Tensor]:
        """Outputs for frames ``frames_t`` (all >= n - 1), each from its n-frame window and ``init_state``."""
        parts = []
        for s in range(0, len(frames_t), self.batch_size):
            ts = frames_t[s : s + self.batch_size]
            windows = {
                k: torch.stack([v[t - n + 1 : t + 1] for t in ts]) for k, v in seq.frames.items()
            }  # (b, n, ...)
            state = self.planner.init_state(len(ts), self.device)
            outputs, _ = self._call(windows, state, [(seq.log, seq.tokens[t]) for t in ts])
            parts.append(_keep(outputs, len(ts)))
        return _cat(parts)

    def padded(self, seq: FrameSequence, n: int) -> dict[str, torch.Tensor]:
        """Outputs for every frame from its zero-filled ``T_train`` window that holds ``n`` real frames."""
        zero = seq.zero_frame()
        parts = []
        for s in range(0, len(seq), self.batch_size):
            ts = range(s, min(len(seq), s + self.batch_size))
            slots = [padded_window(t, n, self.train_frames)[0] for t in ts]
            windows = {
                k: torch.stack([torch.stack([zero[k] if i is None else v[i] for i in sl]) for sl in slots])
                for k, v in seq.frames.items()
            }  # (b, T_train, ...)
            outputs, _ = self._call(windows, None, [(seq.log, seq.tokens[t]) for t in ts])
            parts.append(_keep(outputs, len(ts)))
        return _cat(parts)

    # ------------------------------------------------------------------ scoring

    def outputs_for(self, seq: FrameSequence) -> dict[str, dict[str, torch.Tensor]]:
        """label -> outputs with one row per frame of ``seq``, for every history length."""
        length = len(seq)
        if not getattr(self.planner, "uses_history", True):
            # A history-free baseline gives the same plan at every history length.
            single = self.padded(seq, 1)
            return {h.label: single for h in self.lengths}
        modes = {h.label: h.mode(self.train_frames) for h in self.lengths}
        need_stream = 0
        for h in self.lengths:
            if modes[h.label] == "log":
                need_stream = length
            elif modes[h.label] == "sliding":
                need_stream = max(need_stream, min(length, h.frames))
        streamed = self.stream(seq, need_stream) if need_stream else None
        result = {}
        for h in self.lengths:
            mode = modes[h.label]
            if mode == "log":
                result[h.label] = streamed
            elif mode == "padded":
                result[h.label] = self.padded(seq, h.frames)
            else:
                head = min(length, h.frames)  # frames t <= N - 1: their window starts at the sequence start
                parts = [_rows(streamed, slice(0, head))] if head else []
                if head < length:
                    parts.append(self.sliding(seq, h.frames, list(range(head, length))))
                result[h.label] = _cat(parts)
        return result

    @torch.inference_mode()
    def update(self, seq: FrameSequence) -> None:
        """Score every frame of ``seq`` at every history length."""
        per_length = self.outputs_for(seq)
        for label, outputs in per_length.items():
            for s in range(0, len(seq), self.batch_size):
                rows = list(range(s, min(len(seq), s + self.batch_size)))
                target = to_device(seq.target_batch(rows), self.device)
                self.update_fn(self.metrics[label], _rows(outputs, slice(rows[0], rows[-1] + 1)), target)
            if self.keep_trajectories:
                self.trajectories[label].append(outputs["trajectory"].cpu())

    def run(self, sequences: Iterable[FrameSequence], total: int | None = None) -> HistoryEvaluation:
        for seq in progress_bar(sequences, desc="evaluate", total=total, unit="log"):
            self.update(seq)
        return HistoryEvaluation(
            metrics={
                label: {k: float(v) for k, v in flatten_metrics(m.compute()).items()}
                for label, m in self.metrics.items()
            },
            trajectories=self.trajectories if self.keep_trajectories else {},
        )
