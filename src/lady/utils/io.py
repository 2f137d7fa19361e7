"""Atomic file writes: a temporary file in the target's directory, then ``os.replace``.

A reader never sees half a file, and an interrupted writer leaves the previous file (or none) in place.
Every file LADY writes goes through :func:`atomic_write_bytes`.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json"]


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` through a temporary file and a rename; returns ``path``.

    ``fsync=False`` skips flushing the file to disk before the rename: the rename stays atomic, but after
    a power loss the file may be empty. Writers of many files use it and flush once before writing the
    manifest that declares them complete (``os.sync()``; the synthetic world does).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) atomically; returns ``path``."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int = 1, sort_keys: bool = True) -> Path:
    """Write ``obj`` as JSON (with a final newline) atomically; returns ``path``.

    Tensors and numpy values become numbers or lists (``.item()`` / ``.tolist()``), anything else that
    JSON lacks its ``str``.
    """
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, default=_json_value) + "\n"
    return atomic_write_text(path, text)


def _json_value(obj: Any) -> Any:
    if hasattr(obj, "item") and getattr(obj, "ndim", 0) == 0:
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)
