"""Figures from the benchmark's files, and the start-up ratios' arithmetic."""

import pytest

from lady.bench.figures import figures_markdown
from lady.bench.startup import run_startup
from lady.eval.writers import write_csv


def test_figures_read_the_files_and_say_where_lady_is_slower(tmp_path):
    cols = ("model", "mode", "frames", "latency_ms_median", "latency_ms_p90", "peak_mem_mb", "state_mb")
    rows = [
        {"model": "lady", "mode": "streaming", "frames": 1, "latency_ms_median": 100.0},
        {"model": "lady", "mode": "streaming", "frames": 50, "latency_ms_median": 110.0},
        {"model": "transformer_mf", "mode": "kv_cache", "frames": 1, "latency_ms_median": 80.0},
        {"model": "transformer_mf", "mode": "recompute", "frames": 50, "latency_ms_median": 2200.0},
    ]
    write_csv(
        tmp_path / "benchmark.csv",
        [{**r, "latency_ms_p90": 0, "peak_mem_mb": 0, "state_mb": 0} for r in rows],
        cols,
    )
    md = figures_markdown([tmp_path])
    assert "2200.0 (20.0x)" in md
    assert "N = 1: transformer_mf kv_cache 80.0 ms < lady streaming 100.0 ms" in md
    with pytest.raises(FileNotFoundError, match="holds none of"):
        figures_markdown([tmp_path / "empty"])


def test_startup_ratios_divide_by_import_torch():
    cmds = {"import torch": ["-c", "pass"], "sleepy": ["-c", "import time; time.sleep(0.3)"]}
    rows = {r["command"]: r for r in run_startup(2, cmds)}
    assert rows["import torch"]["ratio_to_torch"] == 1.0
    assert rows["sleepy"]["wall_s_median"] > 0.3 and rows["sleepy"]["ratio_to_torch"] > 1.0
    with pytest.raises(RuntimeError, match="exited 3"):
        run_startup(1, {"import torch": ["-c", "import sys; sys.exit(3)"]})
