import time

import pytest
import torch

from lady.bench.timing import (
    MB,
    cpu_transient_peak_bytes,
    measure_latency,
    peak_memory_bytes,
    percentile,
    tensor_bytes,
)


def test_percentile_interpolates():
    assert percentile(range(1, 11), 90) == pytest.approx(9.1)
    assert percentile([3.0], 50) == 3.0
    with pytest.raises(ValueError):
        percentile([], 50)


def test_latency_sees_a_sleep_and_skips_warmup():
    calls = []

    def fn():
        calls.append(1)
        time.sleep(0.01)

    stats = measure_latency(fn, warmup=2, repeats=3)
    assert len(calls) == 5 and len(stats.samples_ms) == 3
    assert 9.0 <= stats.median_ms <= 200.0
    assert stats.p90_ms >= stats.median_ms


def test_cpu_transient_peak_counts_overlapping_allocations():
    def fn():
        a = torch.ones(1024, 256)  # 1 MiB
        b = torch.ones(1024, 256) + a  # ones + the sum: 2 MiB more, a still alive
        del a
        return b.sum()

    with torch.inference_mode():
        peak = cpu_transient_peak_bytes(fn)
    assert 3 * MB <= peak <= 3.1 * MB


def test_peak_memory_adds_what_is_alive_and_tensor_bytes_dedups_views():
    w = torch.zeros(1024, 256)  # 1 MiB
    assert tensor_bytes([w, w[:10], {"v": w.T}]) == MB
    module = torch.nn.Linear(256, 256, bias=False)
    assert tensor_bytes(module) == 256 * 256 * 4
    with torch.inference_mode():
        peak = peak_memory_bytes(lambda: torch.ones(1024, 256).sum(), alive=w)
    assert 2 * MB <= peak <= 2.1 * MB
