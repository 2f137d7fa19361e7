"""Atomic writers for result files: JSON, CSV, markdown tables and matplotlib figures.

Every file is written through :func:`lady.utils.io.atomic_write_bytes` (temporary file + rename),
so a reader never sees half a table and an interrupted run leaves the previous file intact.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from lady.utils.io import atomic_write_bytes, atomic_write_json, atomic_write_text


def _jsonable(x: Any) -> Any:
    """Plain JSON values; non-finite floats become strings so the file stays strict JSON."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and callable(x.item) and getattr(x, "ndim", 1) == 0:
        x = x.item()  # 0-d torch / numpy values
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def write_json(path: str | os.PathLike, data: Any) -> Path:
    return atomic_write_json(path, _jsonable(data), indent=2, sort_keys=False)


def write_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> Path:
    """One row per mapping, exactly ``columns`` in that order (missing values are empty)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: _format_cell(row.get(c, ""), csv_cell=True) for c in columns})
    return atomic_write_text(path, buf.getvalue())


def _format_cell(value: Any, digits: int = 4, csv_cell: bool = False) -> str:
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return repr(value) if csv_cell else f"{value:.{digits}f}"
    return str(value)


def markdown_lines(
    head: Sequence[str], rows: Iterable[Sequence[str]], right: Sequence[bool] | None = None
) -> list[str]:
    """The lines of a GitHub-flavoured markdown table of ready-formatted cells.

    ``right``: per column, whether it is right-aligned (``---:``); default all left.
    """
    right = [False] * len(head) if right is None else list(right)
    rule = "|" + "|".join("---:" if r else "---" for r in right) + "|"
    return ["| " + " | ".join(head) + " |", rule, *("| " + " | ".join(cells) + " |" for cells in rows)]


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], digits: int = 4) -> str:
    """A GitHub-flavoured markdown table of ``rows`` (mappings) with ``digits`` decimals for floats."""
    body = ([_format_cell(r.get(c, ""), digits) for c in columns] for r in rows)
    return "\n".join(markdown_lines(columns, body)) + "\n"


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Render a matplotlib figure to PNG bytes and write them atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())
