"""Start-up time of the commands against ``python -c "import torch"``, as ratios measured in one run.

    python -m lady.benchmark startup [--rounds 5] [--out DIR]

Each round starts every command once as a fresh interpreter (the same Python, this process's
environment), in turn, so a change of machine load shifts every command alike; the ratio of each
command's median wall time to the ``import torch`` median is what the start-up target is stated in.
Writes ``startup.csv`` (``command,wall_s_median,wall_s_min,ratio_to_torch``) and ``startup.json``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CSV_COLUMNS = ("command", "wall_s_median", "wall_s_min", "ratio_to_torch")

# name -> interpreter arguments; "import torch" is the reference every ratio divides by.
COMMANDS: dict[str, list[str]] = {
    "import torch": ["-c", "import torch"],
    "lady.simulate --help": ["-m", "lady.simulate", "--help"],
    "lady.evaluate --help": ["-m", "lady.evaluate", "--help"],
    "from lady.model import build_lady": ["-c", "from lady.model import build_lady"],
    "build_lady('tiny')": ["-c", "from lady.model import build_lady; build_lady('tiny')"],
}


def time_command(args: list[str]) -> float:
    """Wall seconds of one fresh interpreter running ``args``; a failing command is an error."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(
            f"start-up benchmark: `python {' '.join(args)}` exited {done.returncode}: {done.stderr[-2000:]}"
        )
    return wall


def run_startup(rounds: int, commands: dict[str, list[str]] | None = None) -> list[dict[str, Any]]:
    """``rounds`` interleaved rounds of every command; one row per command with its ratio to torch."""
    commands = dict(COMMANDS if commands is None else commands)
    if "import torch" not in commands:
        raise ValueError("the start-up benchmark needs the 'import torch' reference command")
    if rounds < 1:
        raise ValueError(f"start-up rounds={rounds}: run at least one round")
    samples: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(rounds):
        for name, args in commands.items():
            samples[name].append(time_command(args))
    ref = statistics.median(samples["import torch"])
    return [
        {
            "command": name,
            "wall_s_median": statistics.median(s),
            "wall_s_min": min(s),
            "ratio_to_torch": statistics.median(s) / ref,
        }
        for name, s in samples.items()
    ]


def main(argv: list[str] | None = None) -> None:
    from lady.eval.writers import markdown_table, write_csv, write_json

    parser = argparse.ArgumentParser(
        prog="python -m lady.benchmark startup", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (default 5)")
    parser.add_argument("--out", default="outputs/benchmark/startup", help="output directory")
    args = parser.parse_args(argv)
    rows = run_startup(args.rounds)
    out = Path(args.out)
    write_csv(out / "startup.csv", rows, CSV_COLUMNS)
    write_json(
        out / "startup.json", {"python": platform.python_version(), "rounds": args.rounds, "rows": rows}
    )
    print(markdown_table(rows, CSV_COLUMNS, digits=2))
    print(f"startup: wrote {out / 'startup.csv'} and startup.json")
