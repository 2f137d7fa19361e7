"""Rank-aware logging: under DDP every process runs the same code, so most messages go to rank 0 only."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping


def process_rank() -> int:
    """The global rank of this process from the launcher's environment (0 when not distributed).

    Read before Lightning has set ``rank_zero_only.rank``, e.g. while Hydra composes the config of a
    process started by ``torchrun`` or ``srun``.
    """
    for key in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if key in os.environ:
            try:
                return int(os.environ[key])
            except ValueError:
                continue
    return 0


class RankedLogger(logging.LoggerAdapter):
    """A logger that prefixes the process rank and, with ``rank_zero_only=True``, speaks on rank 0 only."""

    def __init__(self, name: str = __name__, rank_zero_only: bool = True, extra: Mapping | None = None):
        super().__init__(logging.getLogger(name), extra or {})
        self.rank_zero_only = rank_zero_only

    def log(self, level: int, msg: object, *args, rank: int | None = None, **kwargs) -> None:
        if not self.isEnabledFor(level):
            return
        # Lightning's rank once it has set one; reading it from sys.modules keeps a command that never
        # imports Lightning from paying for that import.
        rank_zero = sys.modules.get("lightning_utilities.core.rank_zero")
        current = getattr(getattr(rank_zero, "rank_zero_only", None), "rank", None)
        if current is None:
            current = process_rank()
        msg, kwargs = self.process(msg, kwargs)
        msg = f"[rank: {current}] {msg}"
        if self.rank_zero_only and current != 0:
            return
        if rank is not None and current != rank:
            return
        self.logger.log(level, msg, *args, **kwargs)
