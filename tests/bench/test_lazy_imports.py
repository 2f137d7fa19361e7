"""Start-up: the commands and the model import no heavy library they do not use."""

import logging
import subprocess
import sys

HEAVY = ("lightning", "torchmetrics", "diffusers", "scipy.optimize", "scipy.signal")


def test_no_heavy_import():
    """One interpreter imports both commands, builds a model and logs; none of HEAVY gets imported."""
    code = (
        "import lady.simulate, lady.evaluate\n"
        "from lady.model import build_lady\n"
        "from lady.utils import RankedLogger\n"
        "build_lady('tiny'); RankedLogger('x').info('hi')\n"
        f"import sys; print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout


def test_ranked_logger_follows_lightnings_rank(caplog):
    from lightning_utilities.core.rank_zero import rank_zero_only

    from lady.utils.pylogger import RankedLogger

    log = RankedLogger("lady.test_rank")
    before = getattr(rank_zero_only, "rank", None)
    try:
        rank_zero_only.rank = 1
        with caplog.at_level(logging.INFO, logger="lady.test_rank"):
            log.info("silent on rank 1")
            rank_zero_only.rank = 0
            log.info("spoken on rank 0")
    finally:
        if before is None:
            del rank_zero_only.rank
        else:
            rank_zero_only.rank = before
    assert [r.getMessage() for r in caplog.records] == ["[rank: 0] spoken on rank 0"]
