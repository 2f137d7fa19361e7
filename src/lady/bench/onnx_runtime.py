"""The benchmark's ``onnxruntime`` rows: LADY's streaming step exported to ONNX and run by onnxruntime.

    python -m lady.benchmark onnxruntime.enabled=true            # adds (lady, onnxruntime) rows

At every history length N the exported step (:mod:`lady.export`) is fed the state the torch
streaming case absorbed from the same N - 1 frames and the same new frame, then timed in rounds
interleaved with the same step in PyTorch (``LADY.plan`` with the same noise: the computation that
was exported), so the ratio of the two is fair. onnxruntime runs on the CPU with
``intra_op_num_threads`` = the benchmark's ``threads``. ``peak_mem_mb`` is not measured for
onnxruntime (its allocator is invisible to the torch profiler) and is written empty.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from lady.bench.harness import absorb
from lady.bench.timing import MB, compact, percentile, state_bytes
from lady.mixers.state import state_tensors

MODE = "onnxruntime"


def _time_interleaved(calls: Mapping[str, Callable[[], Any]], warmup: int, repeats: int) -> dict:
    for _ in range(max(warmup, 0)):
        for fn in calls.values():
            fn()
    samples: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(max(repeats, 1)):
        for name, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            samples[name].append((time.perf_counter() - t0) * 1e3)
    return samples


@torch.inference_mode()
def onnxruntime_rows(
    model: torch.nn.Module,
    name: str,
    frames: Sequence[int],
    make_batch: Callable[[int], dict[str, torch.Tensor]],
    *,
    warmup: int,
    repeats: int,
    threads: int | None,
    absorb_chunk: int = 10,
    opset: int = 18,
    work_dir: str | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(rows of the benchmark CSV for ``name`` in mode ``onnxruntime``, a summary with the interleaved
    torch ``plan`` latency and the ratio per N). ``model`` must be on the CPU in float32."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ImportError(
            "onnxruntime.enabled=true needs the 'export' extra (pip install -e '.[export]')"
        ) from None
    from lady.export import OUTPUTS, export_onnx, state_names

    param = next(model.parameters())
    if param.device.type != "cpu" or param.dtype != torch.float32:
        raise ValueError("the onnxruntime rows run on the CPU in float32: use device=cpu dtype=float32")
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        t0 = time.perf_counter()
        paths = export_onnx(model, Path(tmp) / "lady_step.onnx")
        export_s = time.perf_counter() - t0
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads, opts.inter_op_num_threads = int(threads), 1
        session = ort.InferenceSession(str(paths["model"]), opts, providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(1, *model.noise_shape, generator=g)
    rows, per_n = [], {}
    for n in frames:
        state = model.init_state(1)
        if n > 1:
            state = compact(absorb(model, make_batch(n - 1), absorb_chunk, state=state))
        batch = make_batch(1)
        frame = {k: v[:, 0] for k, v in batch.items() if k in ("camera", "lidar", "status")}
        tensors = state_tensors(state.fusion)
        feed = {k: v.numpy() for k, v in frame.items()}
        feed["noise"] = noise.numpy()
        feed.update(zip(state_names(len(tensors)), (t.contiguous().numpy() for t in tensors), strict=True))
        got = session.run(list(OUTPUTS), feed)
        want, _, _ = model.plan(frame, state, noise=noise)
        err = float((torch.from_numpy(got[0]) - want).abs().max())
        samples = _time_interleaved(
            {
                "onnxruntime": lambda feed=feed: session.run(None, feed),
                "torch_plan": lambda frame=frame, state=state: model.plan(frame, state, noise=noise),
            },
            warmup,
            repeats,
        )
        ort_ms, torch_ms = (statistics.median(samples[k]) for k in ("onnxruntime", "torch_plan"))
        rows.append(
            {
                "model": name,
                "mode": MODE,
                "frames": n,
                "latency_ms_median": ort_ms,
                "latency_ms_p90": percentile(samples["onnxruntime"], 90.0),
                "peak_mem_mb": "",
                "state_mb": state_bytes(state) / MB,
            }
        )
        per_n[n] = {
            "onnxruntime_ms": ort_ms,
            "torch_plan_ms": torch_ms,
            "onnxruntime_over_torch": ort_ms / torch_ms,
            "max_abs_trajectory_diff": err,
        }
    summary = {"variant": name, "export_s": export_s, "onnxruntime": ort.__version__, "per_frames": per_n}
    return rows, summary
