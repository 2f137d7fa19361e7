"""The Trainer plugin that routes Lightning's checkpoint loads through ``lady.lit.checkpoint``."""

from __future__ import annotations

import os
from typing import Any

from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO

from lady.lit.checkpoint import CheckpointError, load_checkpoint


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO with loads through :func:`load_checkpoint` (saves unchanged)."""

    def load_checkpoint(
        self, path: str | os.PathLike, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        if weights_only is False:
            raise CheckpointError(
                "a load with weights_only=False was requested; LADY never does one", path=path
            )
        return load_checkpoint(path, map_location=map_location if map_location is not None else "cpu")
