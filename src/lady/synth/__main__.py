"""Write a synthetic NAVSIM-format cache.

    python -m lady.synth out=data/synth logs=80 profile=tiny seed=0 workers=2
    python -m lady.synth out=data/routes logs=0 routes=4 frames_per_route=480   # long routes
    python -m lady.synth out=data/synth_packed logs=80 format=packed            # packed shards

Arguments are ``key=value``: out (required), logs, profile (tiny | navsim), seed, workers,
frames_per_log, routes, frames_per_route, metric (1 | 0: write lady_metric.gz),
format (gzip | packed: NAVSIM's token files, or the per-log shards of ``lady.data.pack``),
recovery and mistakes (shares of the short logs with recovery samples / mistake episodes).
A rerun with the same arguments skips finished logs and rewrites partial ones.
"""

from __future__ import annotations

import sys

from lady.synth.generate import generate
from lady.utils.cli import parse_key_values

DEFAULTS = {
    "out": None,
    "logs": 80,
    "profile": "tiny",
    "seed": 0,
    "workers": 1,
    "frames_per_log": 30,
    "routes": 0,
    "frames_per_route": 240,
    "metric": True,
    "format": "gzip",
    "recovery": 0.0,
    "mistakes": 0.0,
}


def parse(argv: list[str]) -> dict:
    """``key=value`` arguments into generate()'s keyword arguments."""
    return parse_key_values(argv, DEFAULTS, "lady.synth", required=("out",))


def main(argv: list[str] | None = None) -> None:
    args = parse(sys.argv[1:] if argv is None else argv)
    index = generate(**args)
    print(f"wrote {index}")


if __name__ == "__main__":
    main()
