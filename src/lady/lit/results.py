"""The printed results table: LADY's PDMS and sub-scores next to the constant-velocity baseline."""

from __future__ import annotations

from collections.abc import Mapping

from lady.eval.writers import markdown_lines

# Display order; names as the metric classes report them (lower case).
SCORE_COLUMNS = ("pdms", "nc", "dac", "ttc", "ep", "c", "ade", "fde")


def format_results_table(metrics: Mapping[str, float]) -> str:
    """A markdown table with one row per (planner, split) found in ``metrics``.

    metrics: flat names ``val/pdms``, ``test/nc``, ``baseline/val/pdms`` ...; missing cells show ``-``.
    Returns "" when there is nothing to show.
    """
    rows = []
    for label, prefix in (
        ("LADY (val)", "val/"),
        ("constant velocity (val)", "baseline/val/"),
        ("LADY (test)", "test/"),
        ("constant velocity (test)", "baseline/test/"),
    ):
        cells = [metrics.get(prefix + c) for c in SCORE_COLUMNS]
        if all(v is None for v in cells):
            continue
        rows.append((label, cells))
    if not rows:
        return ""
    cols = [c for i, c in enumerate(SCORE_COLUMNS) if any(r[1][i] is not None for r in rows)]
    idx = [SCORE_COLUMNS.index(c) for c in cols]
    body = ([label, *("-" if cells[i] is None else f"{cells[i]:.4f}" for i in idx)] for label, cells in rows)
    head = ["planner", *(c.upper() for c in cols)]
    return "\n".join(markdown_lines(head, body, right=[False] + [True] * len(cols)))
