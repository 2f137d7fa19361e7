"""Progress bars that draw only on a terminal.

Written to a file or a pipe (a job log), tqdm's redraws (carriage returns, and the cursor-up escapes
``\\x1b[A`` of nested bars) fill the log with fragments of bars; there these bars write nothing.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tqdm import tqdm


def progress_bar(iterable: Iterable | None = None, *, enabled: bool = True, **kwargs: Any) -> tqdm:
    """``tqdm(iterable, **kwargs)``, drawn when ``enabled`` and stderr is a terminal (tqdm's
    ``disable=None``)."""
    return tqdm(iterable, disable=None if enabled else True, **kwargs)


def on_terminal(yes: Any, no: Any) -> Any:
    """``yes`` when stderr is a terminal, else ``no`` (the ``lady.on_terminal`` config resolver)."""
    import sys

    return yes if sys.stderr.isatty() else no


__all__ = ["progress_bar", "on_terminal"]
