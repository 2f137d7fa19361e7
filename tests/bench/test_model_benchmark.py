"""`python -m lady.benchmark` at tiny sizes: every variant x mode x N row, and the output files."""

import csv
import json

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra

from lady.bench.harness import CSV_COLUMNS
from lady.bench.model import run_benchmark
from lady.utils.config import CONF_DIR

CONF = CONF_DIR


@pytest.fixture
def bench_cfg():
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(
            "benchmark",
            overrides=["frames=[1,3]", "warmup=0", "repeats=1", "absorb_chunk=2", "history_frames=2"],
        )
    yield cfg
    GlobalHydra.instance().clear()


def test_tiny_benchmark_writes_every_row(bench_cfg, tmp_path, capfd):
    rows = run_benchmark(bench_cfg, tmp_path)
    printed = capfd.readouterr()
    # It says where the files went, and the memory profiler's per-call log lines stay quiet.
    assert str(tmp_path / "benchmark.csv") in printed.out
    assert "USDT" not in printed.err and "SyncActivityProfilerHandler" not in printed.err
    expected = {
        (name, mode, n) for name, spec in bench_cfg.variants.items() for mode in spec.modes for n in (1, 3)
    }
    assert len(expected) == 10
    with open(tmp_path / "benchmark.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == CSV_COLUMNS
        got = list(reader)
    assert {(r["model"], r["mode"], int(r["frames"])) for r in got} == expected
    assert len(got) == len(rows) == 10
    for r in got:
        assert float(r["latency_ms_median"]) > 0 and float(r["peak_mem_mb"]) > 0
    by = {(r["model"], r["mode"], int(r["frames"])): float(r["state_mb"]) for r in got}
    # A linear-attention state has one size whatever it absorbed; the KV cache grows by 2 frames.
    assert by[("lady", "streaming", 1)] == pytest.approx(by[("lady", "streaming", 3)])
    assert by[("transformer_mf", "kv_cache", 3)] > by[("transformer_mf", "kv_cache", 1)]
    # Memory is deterministic: flat for LADY streaming, growing for the recomputed window.
    mem = {(r["model"], r["mode"], int(r["frames"])): float(r["peak_mem_mb"]) for r in got}
    assert mem[("lady", "streaming", 3)] == pytest.approx(mem[("lady", "streaming", 1)], rel=1e-3)
    assert mem[("transformer_mf", "recompute", 3)] > mem[("transformer_mf", "recompute", 1)]
    meta = json.loads((tmp_path / "benchmark.json").read_text())
    assert meta["environment"]["device"] == "cpu" and meta["environment"]["kernel_path"] == "torch"
    assert meta["environment"]["dtype"] == "float32" and meta["environment"]["torch"]
    assert meta["size"] == "tiny" and len(meta["rows"]) == 10
    assert (tmp_path / "benchmark.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "benchmark.md").read_text().count("\n") == 12


def test_paper_size_is_selected_by_the_model_group():
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("benchmark", overrides=["model=paper"])
    GlobalHydra.instance().clear()
    assert cfg.model.net.size == "paper"
    assert list(cfg.frames) == [1, 10, 30, 50, 100]


@pytest.mark.gpu
def test_streaming_is_flat_on_cuda(tmp_path):
    """On a GPU: LADY's per-frame latency at N = 50 within 30 % of N = 1 and peak memory within 5 %."""
    import torch

    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("benchmark", overrides=["device=cuda", "frames=[1,50]", "warmup=5", "repeats=30"])
    GlobalHydra.instance().clear()
    rows = {(r["model"], r["mode"], r["frames"]): r for r in run_benchmark(cfg, tmp_path)}
    lo, hi = rows[("lady", "streaming", 1)], rows[("lady", "streaming", 50)]
    assert hi["latency_ms_median"] < 1.3 * lo["latency_ms_median"]
    assert hi["peak_mem_mb"] < 1.05 * lo["peak_mem_mb"]
