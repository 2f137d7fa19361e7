"""The efficiency figures the docs quote, computed from the benchmark's own output files.

    python -m lady.benchmark figures RUN_DIR [RUN_DIR ...]

Reads whichever of ``benchmark.csv``, ``breakdown.csv`` and ``startup.csv`` each directory holds and
prints markdown: the breakdown with ``plan / cnn``, the streaming / window ratios at every history
length (and where LADY streaming is slower than another planner), and the start-up ratios. Nothing
is typed in by hand, so a figure in the docs is one of these lines.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def breakdown_lines(rows: Sequence[dict[str, str]]) -> list[str]:
    out = ["| model | part | median ms | p90 ms | / cnn |", "|---|---|---:|---:|---:|"]
    for r in rows:
        out.append(
            f"| {r['model']} | {r['part']} | {float(r['latency_ms_median']):.1f} | "
            f"{float(r['latency_ms_p90']):.1f} | {float(r['ratio_to_cnn']):.2f} |"
        )
    return out


def benchmark_lines(rows: Sequence[dict[str, str]]) -> list[str]:
    """Per N: LADY streaming latency, every other case's latency and its ratio to LADY streaming."""
    lat: dict[tuple[str, str], dict[int, float]] = {}
    for r in rows:
        lat.setdefault((r["model"], r["mode"]), {})[int(r["frames"])] = float(r["latency_ms_median"])
    ref = lat.get(("lady", "streaming"))
    if ref is None:
        return ["(no `lady` streaming rows: nothing to compare against)"]
    others = [k for k in lat if k != ("lady", "streaming")]
    head = "| N | lady streaming ms | " + " | ".join(f"{m} {mode} ms (x)" for m, mode in others) + " |"
    out = [head, "|" + "---:|" * (2 + len(others))]
    slower: list[str] = []
    for n in sorted(ref):
        cells = [str(n), f"{ref[n]:.1f}"]
        for key in others:
            v = lat[key].get(n)
            cells.append("" if v is None else f"{v:.1f} ({v / ref[n]:.1f}x)")
            if v is not None and v < ref[n]:
                slower.append(f"N = {n}: {key[0]} {key[1]} {v:.1f} ms < lady streaming {ref[n]:.1f} ms")
        out.append("| " + " | ".join(cells) + " |")
    out.append("")
    out.append("LADY streaming is slower than: " + ("; ".join(slower) if slower else "none of them") + ".")
    return out


def startup_lines(rows: Sequence[dict[str, str]]) -> list[str]:
    out = ["| command | median s | ratio to `import torch` |", "|---|---:|---:|"]
    for r in rows:
        out.append(
            f"| `{r['command']}` | {float(r['wall_s_median']):.2f} | {float(r['ratio_to_torch']):.2f} |"
        )
    return out


SECTIONS = {
    "breakdown.csv": ("Breakdown of one streaming frame", breakdown_lines),
    "benchmark.csv": ("Latency against history length", benchmark_lines),
    "startup.csv": ("Start-up", startup_lines),
}


def figures_markdown(dirs: Sequence[str | Path]) -> str:
    """The markdown of every known CSV in ``dirs``; a directory without any is an error."""
    parts: list[str] = []
    for d in dirs:
        d = Path(d)
        found = [name for name in SECTIONS if (d / name).is_file()]
        if not found:
            raise FileNotFoundError(
                f"{str(d)!r} holds none of {sorted(SECTIONS)}; pass the run dir a benchmark mode wrote"
            )
        for name in found:
            title, fn = SECTIONS[name]
            parts += [f"### {title} ({d / name})", "", *fn(read_rows(d / name)), ""]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> Any:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m lady.benchmark figures", description=__doc__.split("\n")[0]
    )
    parser.add_argument("dirs", nargs="+", help="run directories of the benchmark modes")
    print(figures_markdown(parser.parse_args(argv).dirs))
