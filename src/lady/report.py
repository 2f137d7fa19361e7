"""Turn a multirun directory into a markdown table and a plot: ``python -m lady.report DIR``.

    python -m lady.train --multirun sweep=train_frames
    python -m lady.report outputs/sweep_train_frames/multiruns/<stamp> [--metric test/pdms]
    python -m lady.report outputs/sweep_reference_history/multiruns/<stamp> --evaluate --simulate

Each job folder of the sweep (``0/``, ``1/``, ...) holds ``.hydra/overrides.yaml`` and the run's
``metrics.json``. The swept keys are the overrides that differ between jobs; the table has one row
per job (swept values, then the metrics), and the plot shows ``--metric`` against the swept value
(``--x``, default: the first swept key). Every row also lists the run's seed, commit and wall time.
Writes ``report.md`` and ``report.png`` into DIR (atomically) and prints the table.

``--evaluate`` scores each job's checkpoint (``checkpoints/best*.ckpt``, else ``last.ckpt``) with
``python -m lady.evaluate`` into ``<job>/evaluate/`` (open loop by history length, Best-of-N, per
family, bootstrap-over-logs intervals), ``--simulate`` drives it with ``python -m lady.simulate`` into
``<job>/simulate/``; a job whose result file exists is not run again. Their numbers join the table
as ``eval/<N>/<key>`` and ``sim/<planner>/<key>``, with a per-family table and the intervals.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from lady.eval.writers import markdown_lines
from lady.utils.io import atomic_write_bytes, atomic_write_json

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
            {
                "job": job.name,
                "path": job,
                "overrides": _overrides(job),
                "metrics": payload.get("metrics", payload),
                "run": {k: payload.get(k) for k in ("seed", "commit")}
                | {"wall_s": payload.get("metrics", {}).get("time/total_s")},
            }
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


RUN_COLUMNS = ("seed", "commit", "wall_s")


def markdown_table(runs: Sequence[dict[str, Any]], metrics: Sequence[str], keys: Sequence[str]) -> str:
    """One row per job: swept values, ``metrics``, then the run's seed, commit and wall time."""
    cols = list(keys) + list(metrics) + list(RUN_COLUMNS)
    rows = []
    for r in runs:
        run = r.get("run", {})
        cells = [r["overrides"].get(k) for k in keys] + [r["metrics"].get(m) for m in metrics]
        cells += [run.get("seed"), (run.get("commit") or "-")[:10], run.get("wall_s")]
        rows.append([str(r["job"]), *(_fmt(c) for c in cells)])
    return "\n".join(markdown_lines(["job", *cols], rows))


# ----------------------------------------------------------------------------- evaluation and closed loop


def job_checkpoint(job: Path) -> Path | None:
    """The checkpoint a job's test used: ``checkpoints/best*.ckpt``, else ``checkpoints/last.ckpt``."""
    folder = job / "checkpoints"
    best = sorted(folder.glob("best*.ckpt"))
    if best:
        return best[-1]
    last = folder / "last.ckpt"
    return last if last.is_file() else None


def _run_entry_point(module: str, ckpt: Path, out: Path, extra: Sequence[str]) -> None:
    cmd = [sys.executable, "-m", module, f"ckpt_path={ckpt}", f"hydra.run.dir={out}", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} failed (exit {done.returncode}):\n{done.stderr[-2000:] or done.stdout[-2000:]}"
        )


ARGS_FILE = "report_args.json"  # the overrides a result directory was made with


def _run_or_reuse(module: str, ckpt: Path, out: Path, extra: Sequence[str], result: str) -> dict[str, Any]:
    """``out/result`` of ``module`` on ``ckpt`` with overrides ``extra``: reused when it exists and was made
    with the same overrides (``out/report_args.json``), else (re)computed, so a report with other
    ``--eval-arg`` / ``--sim-arg`` never reads a stale result."""
    marker = out / ARGS_FILE
    same = marker.is_file() and json.loads(marker.read_text()) == list(extra)
    if not ((out / result).is_file() and same):
        _run_entry_point(module, ckpt, out, extra)
        atomic_write_json(marker, list(extra))
    return json.loads((out / result).read_text())


def attach_evaluation(
    runs: Sequence[dict[str, Any]],
    evaluate: bool,
    simulate: bool,
    eval_args: Sequence[str] = (),
    sim_args: Sequence[str] = (),
) -> None:
    """Run (or reuse, when made with the same overrides) each job's open-loop evaluation and closed loop;
    merge their numbers into ``run["metrics"]`` as ``eval/<N>/<key>`` and ``sim/<planner>/<key>``."""
    for r in runs:
        job = Path(r["path"])
        ckpt = job_checkpoint(job)
        if ckpt is None:
            raise FileNotFoundError(f"job {job} has no checkpoints/best*.ckpt or last.ckpt to evaluate")
        if evaluate:
            payload = _run_or_reuse("lady.evaluate", ckpt, job / "evaluate", eval_args, "metrics.json")
            for label, values in payload["results"].items():
                r["metrics"].update({f"eval/{label}/{k}": v for k, v in values.items()})
        if simulate:
            payload = _run_or_reuse("lady.simulate", ckpt, job / "simulate", sim_args, "closed_loop.json")
            for planner, values in payload["results"].items():
                r["metrics"].update(
                    {f"sim/{planner}/{k}": v for k, v in values.items() if isinstance(v, (int, float))}
                )


def _interval(m: dict[str, Any], name: str) -> str:
    """``0.8123 [0.79, 0.83]``: a metric with its bootstrap interval, ``-`` when missing."""
    label, _, key = name.partition("/")[2].partition("/")
    v = m.get(name)
    if v is None:
        return "-"
    lo, hi = m.get(f"eval/{label}/ci_lo/{key}"), m.get(f"eval/{label}/ci_hi/{key}")
    return f"{v:.4f} [{lo:.3f}, {hi:.3f}]" if lo is not None and hi is not None else f"{v:.4f}"


def evaluation_tables(runs: Sequence[dict[str, Any]], keys: Sequence[str]) -> str:
    """Markdown: open-loop PDMS and Best-of-N by history length, PDMS per family at each job's
    ``inf``, each with its 95 % bootstrap-over-logs interval; closed-loop driving scores."""
    names = sorted({k for r in runs for k in r["metrics"]})
    labels = sorted(
        {k.split("/")[1] for k in names if k.startswith("eval/")},
        key=lambda x: math.inf if x == "inf" else float(x),
    )
    out = []
    if labels:
        head = ["job", *keys, *(f"PDMS N={x}" for x in labels), "Best-of-N (inf)"]
        out += ["## Open loop (test logs): PDMS by inference history [95 % CI over logs]", ""]
        rows = []
        for r in runs:
            m = r["metrics"]
            cells = [r["job"], *(str(r["overrides"].get(k, "-")) for k in keys)]
            cells += [_interval(m, f"eval/{x}/pdms") for x in labels] + [_interval(m, "eval/inf/bon_pdms")]
            rows.append(cells)
        out += markdown_lines(head, rows)
        fams = sorted({k.split("/")[3] for k in names if k.startswith("eval/inf/pdms/")})
        if fams:
            head = ["job", *keys, *fams]
            out += ["", "## Open loop per scenario family (N = inf) [95 % CI over logs]", ""]
            rows = []
            for r in runs:
                cells = [r["job"], *(str(r["overrides"].get(k, "-")) for k in keys)]
                cells += [_interval(r["metrics"], f"eval/inf/pdms/{f}") for f in fams]
                rows.append(cells)
            out += markdown_lines(head, rows)
    # sim/<planner>/driving_score, the planner label itself holding "/" (lady/frames=inf); not its ci_ keys.
    ds_keys = [k for k in names if k.startswith("sim/") and k.endswith("/driving_score")]
    planners = sorted(
        {
            k[len("sim/") : -len("/driving_score")]
            for k in ds_keys
            if not k.rsplit("/", 2)[-2].startswith("ci_")
        }
    )
    if planners:
        head = ["job", *keys, *(f"DS {p}" for p in planners)]
        out += ["", "## Closed loop: driving score [95 % CI over routes]", ""]
        rows = []
        for r in runs:
            cells = [r["job"], *(str(r["overrides"].get(k, "-")) for k in keys)]
            for p in planners:
                m = r["metrics"]
                lo, hi = m.get(f"sim/{p}/ci_lo/driving_score"), m.get(f"sim/{p}/ci_hi/driving_score")
                ds = _fmt(m.get(f"sim/{p}/driving_score"))
                cells.append(f"{ds} [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else ds)
            rows.append(cells)
        out += markdown_lines(head, rows)
    return "\n".join(out)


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
    evaluate: bool = False,
    simulate: bool = False,
    eval_args: Sequence[str] = (),
    sim_args: Sequence[str] = (),
) -> tuple[str, Path]:
    """Write ``report.md`` and ``report.png`` into ``sweep_dir``; returns the table and the PNG path."""
    root = Path(sweep_dir)
    runs = load_runs(root)
    if evaluate or simulate:
        attach_evaluation(runs, evaluate, simulate, eval_args, sim_args)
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
    extra = evaluation_tables(runs, keys or [x_key]) if evaluate or simulate else ""
    if extra:
        table = f"{table}\n\n{extra}"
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
    ap.add_argument("--evaluate", action="store_true", help="score each checkpoint open loop (lady.evaluate)")
    ap.add_argument(
        "--simulate", action="store_true", help="drive each checkpoint closed loop (lady.simulate)"
    )
    ap.add_argument(
        "--eval-arg", action="append", default=[], help="an override for lady.evaluate (repeatable)"
    )
    ap.add_argument(
        "--sim-arg", action="append", default=[], help="an override for lady.simulate (repeatable)"
    )
    args = ap.parse_args(argv)
    try:
        table, png = report(
            args.dir, args.metric, args.x_key, args.metrics, args.evaluate, args.simulate,
            args.eval_arg, args.sim_arg,
        )  # fmt: skip
    except (FileNotFoundError, KeyError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table)
    print(f"\nwrote {args.dir / 'report.md'} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
