"""Per-call latency and peak-memory measurement for the inference benchmark.

Latency: wall time of one call, measured ``repeats`` times after ``warmup`` untimed calls. On CPU the
clock is ``time.perf_counter``; on CUDA the call is bracketed by ``torch.cuda.Event`` records and
the device is synchronised before reading them, so only device time of the call is counted.

Peak memory: the largest number of tensor bytes alive at any moment of one call, counting what was
already alive when it started (weights, inputs, the carried state) plus the call's own transient
allocations. On CUDA that is ``torch.cuda.max_memory_allocated`` after a reset. On CPU PyTorch keeps
no allocator statistics, and neither ``tracemalloc`` (it does not see torch's allocator) nor the
resident-set size (glibc keeps freed pages, so it only ever grows across models) measures it; the
profiler's memory reporter does: with ``profile_memory=True`` every CPU allocation and free is an
event with a signed byte count, and the running sum of those, in time order, is the transient
footprint. The already-alive part is counted from the tensors themselves (:func:`tensor_bytes`).
The memory pass is a separate call from the timed ones because profiling slows a call down.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import torch

from lady.mixers.state import map_state, state_nbytes

MB = 1024.0**2


@dataclass(frozen=True)
class LatencyStats:
    """Summary of the timed calls, milliseconds."""

    median_ms: float
    p90_ms: float
    samples_ms: tuple[float, ...]


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q``-th percentile (0-100) with linear interpolation between order statistics."""
    xs = sorted(values)
    if not xs:
        raise ValueError("percentile of an empty sequence: time at least one call (repeats >= 1)")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"percentile q={q} is outside [0, 100]")
    pos = (len(xs) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure_latency(
    fn: Callable[[], Any], *, device: torch.device | str = "cpu", warmup: int = 3, repeats: int = 10
) -> LatencyStats:
    """Call ``fn()`` ``warmup`` times untimed, then ``repeats`` times timed; return median and p90 in ms."""
    device = torch.device(device)
    if repeats < 1:
        raise ValueError(f"repeats={repeats}: time at least one call")
    for _ in range(max(warmup, 0)):
        fn()
    _sync(device)
    samples: list[float] = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            samples.append(float(start.elapsed_time(end)))
        else:
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1e3)
    return LatencyStats(statistics.median(samples), percentile(samples, 90.0), tuple(samples))


def tensor_bytes(obj: Any) -> int:
    """Bytes of the distinct tensor storages reachable from ``obj``.

    Walks tensors, modules (parameters and buffers), dataclasses, dicts, lists and tuples; a storage
    shared by several views is counted once.
    """
    seen: set[int] = set()
    total = 0

    def visit(x: Any) -> None:
        nonlocal total
        if isinstance(x, torch.Tensor):
            storage = x.untyped_storage()
            key = storage.data_ptr()
            if key not in seen and storage.nbytes() > 0:
                seen.add(key)
                total += storage.nbytes()
        elif isinstance(x, torch.nn.Module):
            for t in x.parameters():
                visit(t)
            for t in x.buffers():
                visit(t)
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            for f in dataclasses.fields(x):
                visit(getattr(x, f.name))
        elif isinstance(x, dict):
            for v in x.values():
                visit(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                visit(v)

    visit(obj)
    return total


def compact(state: Any) -> Any:
    """The same nested state with every tensor copied to its own, exactly-sized storage."""
    return map_state(lambda t: t.clone(memory_format=torch.contiguous_format), state)


def state_bytes(state: Any) -> int:
    """Analytic size of a nested state: the sum of elements x element size of its tensors."""
    return state_nbytes(state)


def quiet_profiler():
    """``torch.profiler``, imported with Kineto's log level above ERROR. Every profiler use of the project
    goes through this: Kineto logs two USDT lines per profiled call at its default level and reads the level
    once, when the profiler first starts in the process (a user's setting wins)."""
    os.environ.setdefault("KINETO_LOG_LEVEL", "6")
    import torch.profiler

    return torch.profiler


def cpu_transient_peak_bytes(fn: Callable[[], Any]) -> int:
    """Peak of (bytes allocated - bytes freed) by torch's CPU allocator during one call of ``fn``."""
    profiler = quiet_profiler()
    with profiler.profile(activities=[profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    # CPU memory events carry device index -1 (CUDA ones carry the GPU's index).
    events = [
        e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]" and e.device_index() < 0
    ]
    running, peak = 0, 0
    for e in sorted(events, key=lambda e: e.start_ns()):
        running += e.nbytes()
        peak = max(peak, running)
    return peak


def peak_memory_bytes(fn: Callable[[], Any], *, alive: Any, device: torch.device | str = "cpu") -> int:
    """Largest tensor footprint during one call of ``fn``: bytes of ``alive`` plus the call's transient peak.

    ``alive`` is whatever the call holds before it starts (the model, its inputs, the carried state).
    On CUDA the allocator's own peak is used instead, which already includes everything alive.
    """
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        torch.cuda.synchronize(device)
        return int(torch.cuda.max_memory_allocated(device))
    return tensor_bytes(alive) + cpu_transient_peak_bytes(fn)
