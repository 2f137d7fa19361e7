"""The official NAVSIM devkit, seen from LADY: scenes of the synthetic world in the devkit's own types.

The devkit (``navsim`` v1.1 or v2, plus ``nuplan-devkit``) is imported only when a feature of this
package is used; without it :func:`require_devkit` raises an ``ImportError`` that says how to install
it (the ``[navsim]`` extra and docs/navsim.md).

    from lady.navsim import devkit_version
    devkit_version()                      # "v1.1", "v2" or None
    from lady.navsim.scene import record_log, build_scene   # imports the devkit
    from lady.navsim import LadyAgent                        # NAVSIM's AbstractAgent around LADY
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

INSTALL_HINT = (
    "the official NAVSIM devkit is not importable: pip install -e '.[navsim]' and put a navsim checkout "
    "(v1.1 or v2) and the nuplan-devkit on PYTHONPATH (docs/navsim.md)"
)


def devkit_version() -> str | None:
    """Which NAVSIM devkit is importable: "v1.1", "v2" (EPDMS, with ``navsim.traffic_agents_policies``)
    or None (either ``navsim`` or ``nuplan`` is missing)."""
    try:
        if importlib.util.find_spec("navsim") is None or importlib.util.find_spec("nuplan") is None:
            return None
        return "v2" if importlib.util.find_spec("navsim.traffic_agents_policies") is not None else "v1.1"
    except (ImportError, ValueError):
        return None


def require_devkit(version: str | None = None) -> str:
    """The importable devkit's version; ImportError naming the ``[navsim]`` extra when there is none, or
    when ``version`` ("v1.1" | "v2") is asked for and the other one is on the path."""
    found = devkit_version()
    if found is None:
        raise ImportError(INSTALL_HINT)
    if version is not None and version != found:
        raise ImportError(
            f"NAVSIM {version} is needed but the {found} devkit is the one on the path; put the navsim "
            f"{version} checkout on PYTHONPATH instead (one per process, docs/navsim.md)"
        )
    return found


# Names that import the devkit on first use (``lady.navsim.LadyAgent`` is what NAVSIM's YAML targets).
_LAZY = {"LadyAgent": "lady.navsim.agent", "LadyFeatureBuilder": "lady.navsim.agent"}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'lady.navsim' has no attribute {name!r}")
    require_devkit()
    return getattr(importlib.import_module(_LAZY[name]), name)


__all__ = ["INSTALL_HINT", "devkit_version", "require_devkit", *_LAZY]
