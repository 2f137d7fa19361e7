"""Lightning side of LADY: the LightningModule, callbacks, schedules, the one checkpoint loader.

Names are imported on first use (PEP 562): ``lady.lit.checkpoint`` (used by evaluate and simulate)
must not pull Lightning in with the module and callbacks.
"""

from __future__ import annotations

from lady.utils.lazy import lazy_exports

_EXPORTS = {
    "BEVImageLogger": "lady.lit.callbacks",
    "RNGStateCheckpoint": "lady.lit.callbacks",
    "render_bev": "lady.lit.callbacks",
    "CheckpointError": "lady.lit.checkpoint",
    "load_checkpoint": "lady.lit.checkpoint",
    "load_planner": "lady.lit.checkpoint",
    "LadyModule": "lady.lit.module",
    "WarmupCosineLR": "lady.lit.schedules",
}

__all__ = sorted(_EXPORTS)

__getattr__ = lazy_exports(__name__, _EXPORTS)
