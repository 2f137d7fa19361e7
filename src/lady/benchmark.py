"""Benchmark entry point.

python -m lady.benchmark mixers [--quick] [--out DIR]   # sequence-mixer throughput / state size
python -m lady.benchmark breakdown [hydra overrides]    # the parts of one streaming frame (breakdown.csv)
python -m lady.benchmark startup [--rounds N]           # command start-up against `import torch`
python -m lady.benchmark figures RUN_DIR [...]          # the docs' figures from those runs' CSV files
python -m lady.benchmark [hydra overrides]              # model latency / memory vs history length
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "mixers":
        from lady.bench.mixers import main as mixers_main

        mixers_main(argv[1:])
        return
    if argv and argv[0] == "figures":
        from lady.bench.figures import main as figures_main

        figures_main(argv[1:])
        return
    if argv and argv[0] == "startup":
        from lady.bench.startup import main as startup_main

        startup_main(argv[1:])
        return
    if argv and argv[0] == "breakdown":
        from lady.bench.breakdown import main as breakdown_main

        sys.argv = [sys.argv[0], *argv[1:]]  # Hydra reads its overrides from sys.argv
        breakdown_main()
        return
    try:
        from lady.bench.model import main as model_main
    except ModuleNotFoundError as e:
        if e.name != "lady.bench.model":
            raise
        raise SystemExit(
            "the model benchmark (lady.bench.model) is not available in this checkout; "
            "run `python -m lady.benchmark mixers` for the mixer benchmark."
        ) from None
    model_main()  # Hydra reads its overrides from sys.argv


if __name__ == "__main__":
    main()
