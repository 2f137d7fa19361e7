"""A callback that SIGKILLs its own process right after the epoch-0 ``last.ckpt`` is on disk: the hard
kill of the resume probe (no ``finally``, no ``atexit``, nothing flushed)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import lightning as L


class KillAfterEpochCheckpoint(L.Callback):
    def __init__(self, ckpt: str, epoch: int = 0):
        self.ckpt, self.epoch = Path(ckpt), epoch

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # ModelCheckpoint writes last.ckpt in the previous epoch's on_train_epoch_end (it runs after
        # every other callback's hook there): this is the first hook after the file is on disk.
        if trainer.current_epoch == self.epoch + 1 and self.ckpt.is_file():
            os.kill(os.getpid(), signal.SIGKILL)


class RecordBatches(L.Callback):
    """Writes one line per training batch: epoch, step, its tokens and a hash of the torch RNG state."""

    def __init__(self, out: str):
        self.out = Path(out)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        import hashlib

        import torch

        rng = hashlib.md5(torch.get_rng_state().numpy().tobytes()).hexdigest()[:8]
        w = hashlib.md5(next(pl_module.parameters()).detach().numpy().tobytes()).hexdigest()[:8]
        with open(self.out, "a") as f:
            f.write(f"{trainer.current_epoch} {trainer.global_step} {list(batch['token'])} rng={rng} w={w}\n")
