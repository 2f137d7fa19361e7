"""LADY on the official NAVSIM devkit: the NAVSIM agent, metric caches in and out (docs/navsim.md).

Nothing here imports the devkit at package import time; the names below load it on first use and
raise :class:`NavsimDevkitMissing` with what to install when it is not importable.
"""

from __future__ import annotations

import importlib
from typing import Any

DEVKIT_HELP = (
    "the official NAVSIM devkit is not importable: pip install -e '.[navsim]' and put a navsim checkout "
    "(v1.1 or v2) and the nuplan-devkit on PYTHONPATH, as docs/navsim.md describes"
)


class NavsimDevkitMissing(ImportError):
    """The NAVSIM / nuPlan devkit needed by a ``lady.navsim`` feature is not importable."""


def require_devkit() -> None:
    """Raise :class:`NavsimDevkitMissing` unless ``navsim`` and ``nuplan`` import."""
    for name in ("navsim", "nuplan"):
        try:
            importlib.import_module(name)
        except ImportError as e:
            raise NavsimDevkitMissing(f"{DEVKIT_HELP} (import {name!r} failed: {e})") from e


_LAZY = {
    "LadyAgent": "lady.navsim.agent",
    "LadyFeatureBuilder": "lady.navsim.agent",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'lady.navsim' has no attribute {name!r}")
    require_devkit()
    return getattr(importlib.import_module(_LAZY[name]), name)


__all__ = ["DEVKIT_HELP", "NavsimDevkitMissing", "require_devkit", *_LAZY]
