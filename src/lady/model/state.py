"""The planner's streaming state: one mixer state per encoder stage, carried from frame to frame
(Contract 1: the features of the current frame are the same streamed or recomputed)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lady.mixers.state import map_state, register_state, state_nbytes, state_tensors, zip_state

__all__ = ["LADYState", "map_state", "state_tensors", "zip_state"]


@register_state
@dataclass
class LADYState:
    """One mixer state per encoder stage plus the number of frames absorbed.

    Its size does not depend on ``frames`` for the linear backbones (the ``transformer`` baseline's
    KV cache grows by design).
    """

    fusion: list[Any] = field(default_factory=lambda: [None] * 4)
    frames: int = 0

    def detach(self) -> LADYState:
        """The same state cut from the autograd graph (truncated BPTT across route chunks)."""
        return map_state(lambda t: t.detach(), self)

    @property
    def nbytes(self) -> int:
        return state_nbytes(self.fusion)
