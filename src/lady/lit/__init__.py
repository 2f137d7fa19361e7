"""Lightning side of LADY: the LightningModule, callbacks, schedules."""

from lady.lit.callbacks import BEVImageLogger, RNGStateCheckpoint, render_bev
from lady.lit.checkpoint import CheckpointError, load_checkpoint, load_planner
from lady.lit.module import LadyModule
from lady.lit.schedules import WarmupCosineLR

__all__ = [
    "BEVImageLogger",
    "CheckpointError",
    "LadyModule",
    "RNGStateCheckpoint",
    "WarmupCosineLR",
    "load_checkpoint",
    "load_planner",
    "render_bev",
]
