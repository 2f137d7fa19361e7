"""Inference history lengths: parsing ``eval.frames`` and the rule that turns a length into model input.

A planner trained on windows of ``T_train`` frames is scored with history length ``N`` as follows
(``t`` is the scored frame, frames of one log are numbered from 0):

* ``N <= T_train`` -- **padded**: the frames ``max(0, t-N+1) .. t`` are placed at the end of a
  ``T_train``-frame window whose front is zero-filled (``valid`` False), exactly like a training
  sample with missing history, and the window is fused in one parallel call from the empty state.
* ``T_train < N < inf`` -- **sliding**: the frames ``max(0, t-N+1) .. t`` are fused from the warm
  ``init_state`` (the state that absorbed ``T_train - 1`` zero frames, Contract 1), i.e. streamed
  from the window start; the window is not padded, so near the start of a log it is shorter.
* ``N = inf`` -- **log**: the state is carried from ``init_state`` at the first frame of the log
  through every frame up to ``t``.

Hence, on a log of ``L`` frames, any finite ``N >= L`` with ``N > T_train`` gives exactly the
``inf`` result at every frame: the sliding window always reaches back to the log start.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

HistoryMode = Literal["padded", "sliding", "log"]
_INF_NAMES = {"inf", "infinite", "infinity", "all", "log"}


@dataclass(frozen=True, order=True)
class HistoryLength:
    """One inference history length; ``frames=None`` means the whole log (``inf``)."""

    frames: int | None

    @property
    def is_infinite(self) -> bool:
        return self.frames is None

    @property
    def label(self) -> str:
        """``"inf"`` or the frame count, as written in tables and CSV files."""
        return "inf" if self.frames is None else str(self.frames)

    @property
    def sort_key(self) -> float:
        return math.inf if self.frames is None else float(self.frames)

    def mode(self, train_frames: int) -> HistoryMode:
        """How a planner trained on ``train_frames``-frame windows receives this much history."""
        if self.frames is None:
            return "log"
        return "padded" if self.frames <= train_frames else "sliding"

    def window_start(self, t: int) -> int:
        """Index of the first frame of the log that frame ``t`` sees."""
        if t < 0:
            raise ValueError(f"frame index t={t} must be >= 0")
        return 0 if self.frames is None else max(0, t - self.frames + 1)


def parse_history_length(value: object) -> HistoryLength:
    """``4``, ``"4"``, ``inf``, ``"inf"`` (also ``float("inf")`` from Hydra's override grammar)."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text in _INF_NAMES:
            return HistoryLength(None)
        try:
            value = float(text)
        except ValueError:
            raise ValueError(
                f"eval.frames entry {value!r} is not a history length; expected a positive integer or 'inf'"
            ) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"eval.frames entry {value!r} is not a history length; expected an integer or 'inf'")
    if isinstance(value, float):
        if math.isinf(value) and value > 0:
            return HistoryLength(None)
        if not value.is_integer():
            raise ValueError(f"eval.frames entry {value!r} is not a whole number of frames")
        value = int(value)
    if value < 1:
        raise ValueError(f"eval.frames entry {value!r} must be >= 1 (a planner needs the current frame)")
    return HistoryLength(int(value))


def parse_history_lengths(values: Iterable[object] | object) -> list[HistoryLength]:
    """Parse ``eval.frames`` into distinct lengths sorted ascending with ``inf`` last."""
    if isinstance(values, (str, int, float)):
        values = [values]
    lengths = {parse_history_length(v) for v in values}  # type: ignore[union-attr]
    if not lengths:
        raise ValueError(
            "eval.frames is empty; give at least one history length, e.g. eval.frames=[1,10,inf]"
        )
    return sorted(lengths, key=lambda h: h.sort_key)


def padded_window(t: int, n: int, train_frames: int) -> tuple[list[int | None], int]:
    """Frame indices of the padded ``train_frames`` window for frame ``t`` seeing ``n`` frames.

    Returns ``(slots, n_pad)``: ``slots[i]`` is a frame index or ``None`` for a zero-filled slot.
    """
    if n > train_frames:
        raise ValueError(
            f"history length {n} exceeds the training window {train_frames}; use the sliding mode"
        )
    start = max(0, t - n + 1)
    frames: list[int | None] = list(range(start, t + 1))
    n_pad = train_frames - len(frames)
    return [None] * n_pad + frames, n_pad


def scored_frames(log_length: int, min_history: int = 1) -> Sequence[int]:
    """Frames of a log that are scored: every frame from ``min_history - 1`` on (all by default)."""
    return range(max(0, min_history - 1), log_length)
