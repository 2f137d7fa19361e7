"""The evaluation's result files: metrics.json, metrics.csv, metrics.md and pdms_vs_history.png.

``metrics.csv`` has one row per history length (``frames`` = ``1 ... inf``, ``mode`` = padded /
sliding / log) and one column per metric name of the metric's ``compute()`` (nested names joined by
``/``: ``pdms/merging`` is the PDMS of the merging family).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from lady.eval.history import HistoryLength
from lady.eval.writers import markdown_table, save_figure, write_csv, write_json
from lady.utils.io import atomic_write_text

# Columns of the main markdown table, in this order, where the metric provides them.
HEADLINE = ("pdms", "epdms", "nc", "dac", "ddc", "tlc", "ttc", "ep", "lk", "hc", "c", "bon_pdms", "bon_epdms",
            "collision", "ade", "fde", "l2_2s")  # fmt: skip
PDMS_KEY = "pdms"
EPDMS_KEY = "epdms"  # lady.evaluate metric=epdms


def _main_key(names: Sequence[str]) -> str:
    """The aggregate score of the results: epdms where the metric computed it, else pdms."""
    return EPDMS_KEY if EPDMS_KEY in names else PDMS_KEY


def _best_of_n_key(names: Sequence[str]) -> str | None:
    main = _main_key(names)
    for key in (f"bon_{main}", f"best_of_n/{main}"):
        if key in names:
            return key
    return None


def result_rows(
    metrics: Mapping[str, Mapping[str, float]],
    lengths: Sequence[HistoryLength],
    train_frames: int,
    uses_history: bool = True,
) -> tuple[list[dict[str, Any]], list[str]]:
    """CSV rows (one per history length, in ``lengths`` order) and their columns.

    ``mode`` is the history rule applied (padded / sliding / log), ``none`` for a history-free planner.
    """
    names = sorted({k for m in metrics.values() for k in m})
    head = [k for k in HEADLINE if k in names]
    columns = ["frames", "mode", *head, *[k for k in names if k not in head]]
    rows = [
        {"frames": h.label, "mode": h.mode(train_frames) if uses_history else "none", **metrics[h.label]}
        for h in lengths
    ]  # fmt: skip
    return rows, columns


def plot_pdms(rows: Sequence[Mapping[str, Any]], title: str):
    """PDMS (and the Best-of-N oracle when present; else ADE) against history length, ``inf`` at the right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = [int(r["frames"]) for r in rows if r["frames"] != "inf"]
    inf_x = (max(finite) if finite else 1) * 1.5
    xs = [inf_x if r["frames"] == "inf" else int(r["frames"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 4))
    bon = _best_of_n_key(list(rows[0])) if rows else None
    main = _main_key(list(rows[0])) if rows else PDMS_KEY
    # Without metric records there is no PDMS; ADE is the curve then.
    series = (
        ((main, main.upper()), (bon, f"Best-of-N {main.upper()}"))
        if rows and main in rows[0]
        else (("ade", "ADE (m)"),)
    )
    for key, label in series:
        if key is None or any(key not in r for r in rows):
            continue
        ax.plot(xs, [float(r[key]) for r in rows], marker="o", label=label)
    ax.set_xscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels([str(r["frames"]) for r in rows])
    ax.minorticks_off()
    ax.set(xlabel="inference history (frames)", ylabel="score", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def write_results(
    out_dir: str | os.PathLike,
    metrics: Mapping[str, Mapping[str, float]],
    lengths: Sequence[HistoryLength],
    train_frames: int,
    info: Mapping[str, Any],
    uses_history: bool = True,
) -> dict[str, Path]:
    """Write the four result files atomically into ``out_dir``; returns their paths."""
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    rows, columns = result_rows(metrics, lengths, train_frames, uses_history)
    head = [c for c in columns if c in ("frames", "mode") or c in HEADLINE]
    # DrivingMetrics names per-family means "<key>/<family>".
    main = _main_key(columns)
    scen = [c for c in columns if c.startswith(f"{main}/")]
    md = [f"# Open-loop evaluation: {info.get('planner', 'planner')}", ""]
    md += [f"- {k}: {v}" for k, v in info.items() if not isinstance(v, (dict, list))]
    md += ["", markdown_table(rows, head)]
    if scen:
        md += [f"## {main.upper()} per scenario family", "", markdown_table(rows, ["frames", *scen])]
    diff = [f"diff/{main}", f"diff_lo/{main}", f"diff_hi/{main}"]
    if all(c in columns for c in diff):
        title = f"## {main.upper()} minus N = {rows[0]['frames']} (paired bootstrap over logs, same frames)"
        md += [title, "", markdown_table(rows, ["frames", *diff])]
    paths = {
        "json": write_json(
            out / "metrics.json",
            {**info, "train_frames": train_frames, "frames": [h.label for h in lengths], "results": metrics},
        ),
        "csv": write_csv(out / "metrics.csv", rows, columns),
        "md": atomic_write_text(out / "metrics.md", "\n".join(md)),
    }
    trained = f"trained on {train_frames} frames" if uses_history else "no history"
    fig = plot_pdms(rows, f"{info.get('planner', '')} ({trained})")
    paths["png"] = save_figure(fig, out / "pdms_vs_history.png")
    plt.close(fig)
    return paths
