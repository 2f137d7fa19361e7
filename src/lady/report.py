"""Turn a multirun directory into a markdown table and a plot: ``python -m lady.report DIR``.

    python -m lady.train --multirun sweep=train_frames
    python -m lady.report outputs/sweep_train_frames/multiruns/<stamp> [--metric test/pdms]

Each job folder of the sweep (``0/``, ``1/``, ...) holds ``.hydra/overrides.yaml`` and the run's
``metrics.json``. The swept keys are the overrides that differ between jobs; the table has one row
per job (swept values, then the metrics), and the plot shows ``--metric`` against the swept value
(``--x``, default: the first swept key). Writes ``report.md`` and ``report.png`` into DIR (atomically)
and prints the table.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from lady.data.cache import atomic_write_bytes

DEFAULT_METRICS = ("val/pdms", "test/pdms", "test/nc", "test/dac", "test/ttc", "test/ep", "test/c")


def _overrides(job: Path) -> dict[str, str]:
    path = job / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    items = yaml.safe_load(path.read_text()) or []
    out = {}
    for item in items:
        key, _, value = str(item).partition("=")
        out[key.lstrip("+~")] = value
    return out


def load_runs(sweep_dir: str | Path) -> list[dict[str, Any]]:
    """Every job of a multirun dir that has a ``metrics.json``: ``{"job", "overrides", "metrics"}``.

    Raises ``FileNotFoundError`` naming the folder when no finished job is found.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(
            f"{root} is not a directory; pass a multirun dir (outputs/<task>/multiruns/<stamp>)"
        )
    runs = []
    for job in sorted(
        (p for p in root.iterdir() if p.is_dir()), key=lambda p: (not p.name.isdigit(), _num(p.name))
    ):
        mfile = job / "metrics.json"
        if not mfile.is_file():
            continue
        payload = json.loads(mfile.read_text())
        runs.append(
            {"job": job.name, "overrides": _overrides(job), "metrics": payload.get("metrics", payload)}
        )
    if not runs:
        raise FileNotFoundError(
            f"no job folder with metrics.json under {root}; is it a finished multirun dir "
            "(python -m lady.train --multirun ...)?"
        )
    return runs


def _num(name: str) -> float:
    return int(name) if name.isdigit() else math.inf


def swept_keys(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Override keys whose value differs between jobs (in first-seen order)."""
    keys: list[str] = []
    for r in runs:
        for k in r["overrides"]:
            if k not in keys:
                keys.append(k)
    return [k for k in keys if len({r["overrides"].get(k) for r in runs}) > 1]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def markdown_table(runs: Sequence[dict[str, Any]], metrics: Sequence[str], keys: Sequence[str]) -> str:
    cols = list(keys) + list(metrics)
    lines = ["| job | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for r in runs:
        cells = [r["overrides"].get(k) for k in keys] + [r["metrics"].get(m) for m in metrics]
        lines.append(f"| {r['job']} | " + " | ".join(_fmt(c) for c in cells) + " |")
    return "\n".join(lines)


def _as_number(v: str | None) -> float | None:
    try:
        return float(v) if v is not None else None
    except ValueError:
        return None


def plot(runs: Sequence[dict[str, Any]], metric: str, x_key: str) -> bytes:
    """PNG bytes: ``metric`` against the swept value (a line over numbers, bars over names)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    xs = [r["overrides"].get(x_key) for r in runs]
    ys = [r["metrics"].get(metric, float("nan")) for r in runs]
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    numeric = [_as_number(x) for x in xs]
    if all(n is not None for n in numeric):
        order = sorted(range(len(xs)), key=lambda i: numeric[i])
        ax.plot([numeric[i] for i in order], [ys[i] for i in order], "o-")
        ax.set_xticks(sorted(set(numeric)))
    else:
        ax.bar([str(x) for x in xs], ys)
    ax.set_xlabel(x_key)
    ax.set_ylabel(metric)
    ax.set_title(f"{metric} vs {x_key}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def report(
    sweep_dir: str | Path,
    metric: str = "test/pdms",
    x_key: str | None = None,
    metrics: Sequence[str] | None = None,
) -> tuple[str, Path]:
    """Write ``report.md`` and ``report.png`` into ``sweep_dir``; returns the table and the PNG path."""
    root = Path(sweep_dir)
    runs = load_runs(root)
    keys = swept_keys(runs)
    if x_key is None:
        if not keys:
            raise ValueError(
                f"the jobs under {root} share all their overrides; pass --x KEY to choose the x axis"
            )
        x_key = keys[0]
    available = sorted({k for r in runs for k in r["metrics"]})
    if metric not in available:
        raise KeyError(f"metric {metric!r} is in no job's metrics.json under {root}; available: {available}")
    shown = list(metrics) if metrics else [m for m in DEFAULT_METRICS if m in available]
    if metric not in shown:
        shown.insert(0, metric)
    table = markdown_table(runs, shown, keys or [x_key])
    text = f"# Sweep report: {root.name}\n\n{table}\n\n![{metric} vs {x_key}](report.png)\n"
    atomic_write_bytes(root / "report.md", text.encode())
    png = root / "report.png"
    atomic_write_bytes(png, plot(runs, metric, x_key))
    return table, png


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lady.report", description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=Path, help="a multirun dir (outputs/<task>/multiruns/<stamp>)")
    ap.add_argument("--metric", default="test/pdms", help="metric on the plot's y axis (default test/pdms)")
    ap.add_argument(
        "--x", dest="x_key", default=None, help="override key on the x axis (default: first swept)"
    )
    ap.add_argument("--metrics", nargs="*", default=None, help="metric columns of the table")
    args = ap.parse_args(argv)
    try:
        table, png = report(args.dir, args.metric, args.x_key, args.metrics)
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table)
    print(f"\nwrote {args.dir / 'report.md'} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
