"""Where a streaming frame's time goes: the parts of ``LADY.plan``, timed interleaved in one process.

    python -m lady.benchmark breakdown                 # model=tiny, rwkv7 x LICA, one thread
    python -m lady.benchmark breakdown model=paper repeats=5

Parts (batch 1, eval mode, ``torch.inference_mode``, random weights, a warm state):

* ``cnn`` -- the bare camera and LiDAR branches (stem + four stages, no fusion): the floor a frame
  cannot go below. (The LiDAR FPN feeds only the BEV semantic head, which ``plan`` does not run.)
* ``encoder`` -- the encoder with the four temporal fusions, carrying the state, without the FPN
  (what ``plan`` runs).
* ``queries`` -- the context tokens and the ego / agent query decoder.
* ``decoder`` -- the truncated-diffusion decoder (every DDIM step over the anchors; the candidate
  heads on the last layer of the last step, as in ``plan``).
* ``plan`` -- the whole streaming step.

Each round times one call of every part, so a change of machine load shifts all parts alike.

``compile=true`` times every part, the CNN floor included, as ``torch.compile`` (Inductor) graphs of
the same calls (``compile_options``, e.g. ``freezing``: constant-folded, prepacked weights). A whole
``plan`` is one graph without breaks; its trajectory is checked against the eager one before timing.
On CPU the first call compiles C++ kernels (minutes); the model row is then named ``<size>+compile``.
Writes ``breakdown.csv`` (``model,part,latency_ms_median,latency_ms_p90,ratio_to_cnn``; ``ratio_to_cnn``
is the part's median over the CNN's), ``breakdown.json`` (environment, config, the rows,
``plan_over_cnn``, each part's counted GFLOP and GFLOP/s, and ``flop_floor``: the plan / cnn ratio the
arithmetic alone allows) and ``breakdown.md`` into the Hydra run dir. ``profile=true`` adds each part's
profiler self time by kind of op (convolution, pooling + batch norm, matrix products, the rest).
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from lady.bench.timing import percentile, quiet_profiler

PARTS = ("cnn", "encoder", "queries", "decoder", "plan")
CSV_COLUMNS = ("model", "part", "latency_ms_median", "latency_ms_p90", "ratio_to_cnn")


def cnn_forward(
    model: torch.nn.Module, camera: torch.Tensor, lidar: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The image branches without any fusion: camera (B, 3, Hc, Wc), lidar (B, 1, Hl, Wl) -> both
    branches' last maps."""
    enc = model.encoder
    cam, lid = enc.camera_branch.stem(camera), enc.lidar_branch.stem(lidar)
    for cam_stage, lid_stage in zip(enc.camera_branch.stages, enc.lidar_branch.stages, strict=True):
        cam, lid = cam_stage(cam), lid_stage(lid)
    return cam, lid


@torch.inference_mode()
def breakdown_parts(model: torch.nn.Module, seed: int = 0) -> dict[str, Callable[[], Any]]:
    """One zero-argument call per part of ``PARTS`` for a batch-1 frame of random inputs."""
    g = torch.Generator().manual_seed(seed)
    param = next(model.parameters())
    device, dtype = param.device, param.dtype
    frame = {
        "camera": torch.randn(1, 3, *model.camera_hw, generator=g),
        "lidar": torch.rand(1, 1, *model.lidar_hw, generator=g),
        "status": torch.randn(1, 8, generator=g),
    }
    frame = {k: v.to(device=device, dtype=dtype) for k, v in frame.items()}
    noise = torch.randn(1, *model.decoder.anchors.shape, generator=g).to(device=device, dtype=dtype)
    state = model.init_state(1, device)
    cam, lid = frame["camera"][:, None], frame["lidar"][:, None]
    # With multi-sweep LiDAR (lidar_sweeps) the bare LiDAR branch reads that many stacked frames.
    sweeps = frame["lidar"].repeat(1, model.encoder.lidar_sweeps, 1, 1)
    with_camera = model.camera_context
    lidar_map, _, _, *camera_map = model.encoder(
        cam, lid, state.fusion, keep="last", bev=False, with_camera=with_camera
    )
    context = model.context(lidar_map, frame["status"], *camera_map)
    ego, agents = model.queries(context)
    tokens = torch.cat([context, agents, ego], dim=1)
    return {
        "cnn": lambda: cnn_forward(model, frame["camera"], sweeps),
        "encoder": lambda: model.encoder(
            cam, lid, state.fusion, keep="last", bev=False, with_camera=with_camera
        ),
        "queries": lambda: model.queries(model.context(lidar_map, frame["status"], *camera_map)),
        "decoder": lambda: model.decoder(tokens, ego=ego, noise=noise, judge="last"),
        "plan": lambda: model.plan(frame, state, noise=noise),
    }


@torch.inference_mode()
def time_parts(
    parts: dict[str, Callable[[], Any]], *, warmup: int, repeats: int, device: torch.device
) -> dict[str, list[float]]:
    """Milliseconds per call of every part, ``repeats`` interleaved rounds after ``warmup`` rounds."""
    import time

    if repeats < 1:
        raise ValueError(f"breakdown repeats={repeats}: time at least one round")

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(max(warmup, 0)):
        for fn in parts.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in parts}
    for _ in range(repeats):
        for name, fn in parts.items():
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            samples[name].append((time.perf_counter() - t0) * 1e3)
    return samples


def compile_parts(
    parts: dict[str, Callable[[], Any]], options: dict[str, Any] | None = None
) -> dict[str, Callable[[], Any]]:
    """Every part as a ``torch.compile`` graph (static shapes), compiled by its first call here."""
    import warnings

    compiled = {}
    with torch.inference_mode(), warnings.catch_warnings():
        # The lru_cache-wrapped helpers build constant masks and tables from shapes only; Dynamo traces
        # through them (correct for pure functions) and would warn once per call site.
        warnings.filterwarnings("ignore", message="Dynamo detected a call to a `functools.lru_cache`")
        for name, fn in parts.items():
            compiled[name] = torch.compile(fn, dynamic=False, options=dict(options or {}))
            compiled[name]()
    return compiled


# What the profiler's self time is filed under: the CNN's own kernels, dense products (the mixers'
# and heads' projections and the chunked WKV), and everything else (element-wise, norms, copies, views).
OP_KINDS = {
    "conv": (
        "aten::mkldnn_convolution",
        "aten::_slow_conv2d_forward",
        "aten::thnn_conv2d",
        "aten::convolution",
    ),
    "pool_norm": ("aten::max_pool2d_with_indices", "aten::native_batch_norm", "aten::max_pool2d"),
    "matmul": (
        "aten::mm",
        "aten::addmm",
        "aten::bmm",
        "aten::baddbmm",
        "aten::addbmm",
        "aten::_addmm_activation",
    ),
}


@torch.inference_mode()
def count_flops(parts: dict[str, Callable[[], Any]]) -> dict[str, float]:
    """FLOPs of one call of every part (``torch.utils.flop_counter``: convolutions and matrix products,
    2 per multiply-add; element-wise work is not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    flops = {}
    for name, fn in parts.items():
        counter = FlopCounterMode(display=False)
        with counter:
            fn()
        flops[name] = float(counter.get_total_flops())
    return flops


@torch.inference_mode()
def profile_parts(parts: dict[str, Callable[[], Any]], calls: int = 3) -> dict[str, dict[str, float]]:
    """Milliseconds of profiler self time per call of every part, by kind of op (``OP_KINDS``, the rest
    ``other``): where a part's time goes beyond the arithmetic it has to do."""
    profiler = quiet_profiler()
    kind_of = {op: kind for kind, ops in OP_KINDS.items() for op in ops}
    out = {}
    for name, fn in parts.items():
        with profiler.profile(activities=[profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(calls):
                fn()
        kinds = dict.fromkeys((*OP_KINDS, "other"), 0.0)
        for event in prof.key_averages():
            kinds[kind_of.get(event.key, "other")] += event.self_cpu_time_total / 1e3 / calls
        out[name] = kinds
    return out


def first_tensor(out: Any) -> torch.Tensor:
    """A part's first output tensor (the trajectory of ``plan``, the first map of the others)."""
    while not isinstance(out, torch.Tensor):
        out = out[0]
    return out


def breakdown_rows(name: str, samples: dict[str, Sequence[float]]) -> list[dict[str, Any]]:
    """One CSV row per part; ``ratio_to_cnn`` divides the part's median by the CNN's."""
    cnn = statistics.median(samples["cnn"])
    rows = []
    for part, ms in samples.items():
        med = statistics.median(ms)
        rows.append(
            {
                "model": name,
                "part": part,
                "latency_ms_median": med,
                "latency_ms_p90": percentile(ms, 90.0),
                "ratio_to_cnn": med / cnn,
            }
        )
    return rows


def run_breakdown(cfg: Any, out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """Build the model of ``cfg`` (``model.net.size``, ``backbone``, ``cross``), time its parts, write
    the files; returns the rows. ``threads`` applies for the run and is restored afterwards."""
    from omegaconf import OmegaConf

    from lady.bench.model import DTYPES, environment
    from lady.eval.writers import atomic_write_text, markdown_table, write_csv, write_json
    from lady.model import build_lady

    if cfg.dtype not in DTYPES:
        raise ValueError(f"breakdown dtype {cfg.dtype!r} is unknown; expected one of {sorted(DTYPES)}")
    threads_before = torch.get_num_threads()
    try:
        if cfg.get("threads"):
            torch.set_num_threads(int(cfg.threads))
        device = torch.device(cfg.device)
        size = str(cfg.model.net.size)
        torch.manual_seed(int(cfg.seed))
        model = build_lady(
            size,
            backbone=str(cfg.backbone.name),
            cross=str(cfg.cross.name),
            history_frames=int(cfg.history_frames),
        )
        model = model.to(device=device, dtype=DTYPES[cfg.dtype]).eval()
        parts = breakdown_parts(model, seed=int(cfg.seed))
        name, max_diff = size, None
        if cfg.get("compile"):
            compiled = compile_parts(parts, cfg.get("compile_options"))
            with torch.inference_mode():
                max_diff = float(
                    (first_tensor(compiled["plan"]()) - first_tensor(parts["plan"]())).abs().max()
                )
            if max_diff > 1e-5:
                raise RuntimeError(
                    f"breakdown compile=true: the compiled plan's trajectory differs by {max_diff:.2e}"
                )
            parts, name = compiled, f"{size}+compile"
        samples = time_parts(parts, warmup=int(cfg.warmup), repeats=int(cfg.repeats), device=device)
        rows = breakdown_rows(name, samples)
        flops = count_flops(breakdown_parts(model, seed=int(cfg.seed)))
        profiled = profile_parts(parts) if cfg.get("profile") else None
        env = environment(device, str(cfg.dtype), cfg.get("threads"))
    finally:
        torch.set_num_threads(threads_before)
    ratio = next(r["ratio_to_cnn"] for r in rows if r["part"] == "plan")
    # The plan / cnn ratio the arithmetic alone allows: every other part run at the CNN's FLOP rate.
    flop_floor = flops["plan"] / flops["cnn"]
    medians = {r["part"]: r["latency_ms_median"] for r in rows}
    gflops = {p: flops[p] / 1e9 for p in flops}
    rates = {p: gflops[p] / (medians[p] / 1e3) for p in flops}  # GFLOP/s at the median
    out = Path(out_dir)
    meta = {
        "size": size,
        "backbone": str(cfg.backbone.name),
        "cross": str(cfg.cross.name),
        "environment": env,
        "config": OmegaConf.to_container(cfg, resolve=False),
        "plan_over_cnn": ratio,
        "compiled": bool(cfg.get("compile")),
        "compiled_plan_max_abs_diff": max_diff,
        "gflop": gflops,
        "gflop_per_s": rates,
        "flop_floor": flop_floor,
        "profile_self_ms": profiled,
        "samples_ms": samples,
        "columns": list(CSV_COLUMNS),
        "rows": rows,
    }
    write_csv(out / "breakdown.csv", rows, CSV_COLUMNS)
    write_json(out / "breakdown.json", meta)
    table = markdown_table(
        [{**r, "gflop": gflops[r["part"]], "gflop_per_s": rates[r["part"]]} for r in rows],
        (*CSV_COLUMNS, "gflop", "gflop_per_s"),
        digits=2,
    )
    lines = [table, "", f"plan / cnn = {ratio:.2f}; FLOP floor (plan / cnn FLOPs) = {flop_floor:.2f}"]
    if profiled is not None:
        kinds = (*OP_KINDS, "other")
        prof_rows = [{"part": p, **{k: v[k] for k in kinds}} for p, v in profiled.items()]
        lines += ["", "Profiler self time per call (ms), by kind of op:", ""]
        lines += [markdown_table(prof_rows, ("part", *kinds), digits=1)]
    atomic_write_text(out / "breakdown.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    threads = env["torch_threads"]
    print(
        f"plan / cnn = {ratio:.2f}, FLOP floor {flop_floor:.2f}  ({size}, {cfg.backbone.name} x "
        f"{cfg.cross.name}, {threads} thread(s))"
    )
    print(f"breakdown: wrote {out / 'breakdown.csv'}, breakdown.json and breakdown.md")
    return rows


def main() -> None:
    """``python -m lady.benchmark breakdown [overrides]``: Hydra entry over ``conf/breakdown.yaml``."""
    import hydra

    from lady.utils.config import CONF_DIR  # also registers the ${lady.*} resolvers

    @hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="breakdown")
    def _main(cfg) -> None:
        from hydra.core.hydra_config import HydraConfig

        run_breakdown(cfg, HydraConfig.get().runtime.output_dir)

    _main()
