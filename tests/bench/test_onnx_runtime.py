"""The benchmark's onnxruntime rows: the exported step is fed the torch streaming state and agrees."""

from __future__ import annotations

import pytest
import torch

from lady.bench.model import synthetic_batch_factory
from lady.model import build_lady


@pytest.mark.slow
def test_onnxruntime_rows_match_the_torch_step(tmp_path):
    pytest.importorskip("onnxscript", reason="the 'export' extra (onnxscript) is not installed")
    pytest.importorskip("onnxruntime", reason="the 'export' extra (onnxruntime) is not installed")
    from lady.bench.onnx_runtime import onnxruntime_rows

    torch.manual_seed(0)
    model = build_lady("tiny", backbone="rwkv7", cross="lica").eval()
    make = synthetic_batch_factory(model, torch.float32)
    rows, summary = onnxruntime_rows(
        model, "lady", [1, 3], make, warmup=0, repeats=2, threads=1, work_dir=str(tmp_path)
    )
    assert [(r["model"], r["mode"], r["frames"]) for r in rows] == [
        ("lady", "onnxruntime", 1),
        ("lady", "onnxruntime", 3),
    ]
    for n in (1, 3):
        per = summary["per_frames"][n]
        assert per["max_abs_trajectory_diff"] < 1e-4
        assert per["onnxruntime_ms"] > 0 and per["torch_plan_ms"] > 0
