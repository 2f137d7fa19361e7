"""Sequence-mixer benchmark: chunked vs step-loop vs FLA naive throughput, step latency, state size.

    python -m lady.benchmark mixers                    # B=2, L=3200, d=256, 4 heads (the paper's 10×320)
    python -m lady.benchmark mixers --quick --out DIR  # tiny sizes, seconds

Throughput is tokens/s (B·L / wall time; best of --repeats rounds, each round running the forms of a
level in turn so that load changes hit them alike) for forward-only (no grad) and forward+backward, at
two levels: the whole block (``block(x)`` vs a loop of one-token ``block(x_t, state)`` calls, plus the
block's nn.Linear layers alone on the same tokens — the ceiling on any chunked forward, reported as
"linears-only ×step") and its core op (``chunk_*`` vs ``fused_recurrent_*`` vs FLA's naive chunked
function where one exists). The step loops are timed on --step-length tokens (a loop's cost
is linear in L, so its tokens/s carries over). Writes mixers.csv, latency.csv and mixers.json to
--out (atomically) and prints a table.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from lady.mixers import MIXERS, build_mixer, state_nbytes
from lady.mixers import ops as mops
from lady.mixers.ops import kernel_path
from lady.utils.io import atomic_write_bytes

LINEAR = ("rwkv7", "gla", "mamba2", "deltanet")


def _best_times(fns: dict[tuple, Callable[[], object]], repeats: int) -> dict[tuple, float]:
    """Best wall time of each callable over ``repeats`` rounds that run every callable once, in turn.

    Interleaving the forms that are compared with each other makes a change in the machine's load
    (other jobs on a shared CPU) hit all of them alike instead of whichever happened to run then.
    """
    for fn in fns.values():
        fn()  # warm-up
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[key] = min(best[key], time.perf_counter() - t0)
    return best


def _no_grad(fn: Callable[[], object]) -> Callable[[], object]:
    def run():
        with torch.no_grad():
            return fn()

    return run


def _fwd_bwd(fn: Callable[[], torch.Tensor], params: list[torch.Tensor]) -> Callable[[], None]:
    def run():
        out = fn()
        out.float().square().mean().backward()
        for p in params:
            p.grad = None

    return run


# ---------------------------------------------------------------- core-op inputs per mixer
def _op_inputs(name: str, block, B: int, L: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """Op inputs with the block's head sizes and realistic decays."""

    def rn(*s):
        return torch.randn(*s, generator=gen)

    H = block.n_heads
    if name == "rwkv7":
        K = block.head_dim
        kk = F.normalize(rn(B, L, H, K), dim=-1)
        return dict(
            r=rn(B, L, H, K), w=-0.6065 * torch.sigmoid(rn(B, L, H, K)), k=rn(B, L, H, K) * 0.1,
            v=rn(B, L, H, K), a=-kk, b=kk * torch.rand(B, L, H, K, generator=gen),
        )  # fmt: skip
    if name == "gla":
        K, V = block.head_k, block.head_v
        return dict(q=rn(B, L, H, K), k=rn(B, L, H, K), v=rn(B, L, H, V), g=F.logsigmoid(rn(B, L, H, K)) / 16)
    if name == "mamba2":
        N, P = block.d_state, block.head_dim
        return dict(
            q=rn(B, L, H, N), k=rn(B, L, H, N), v=rn(B, L, H, P) * 0.05, g=-0.05 * torch.rand(B, L, H)
        )
    if name == "deltanet":
        K = block.head_dim
        return dict(
            q=F.normalize(rn(B, L, H, K), dim=-1), k=F.normalize(rn(B, L, H, K), dim=-1),
            v=rn(B, L, H, K), beta=torch.rand(B, L, H, generator=gen),
        )  # fmt: skip
    raise ValueError(name)


def _op_calls(name: str):
    """(chunked, recurrent, fla_naive or None) callables taking the op-input dict, returning o."""
    if name == "rwkv7":
        chunk, rec = mops.chunk_rwkv7, mops.fused_recurrent_rwkv7
    elif name == "gla":
        chunk, rec = mops.chunk_gla, mops.fused_recurrent_gla
    elif name == "mamba2":
        chunk, rec = mops.chunk_simple_gla, mops.fused_recurrent_simple_gla
    else:
        chunk, rec = mops.chunk_delta_rule, mops.fused_recurrent_delta_rule
    scale = {"rwkv7": 1.0, "mamba2": 1.0}.get(name)

    def c(inp):
        return chunk(*inp.values(), scale=scale)[0] if scale is not None else chunk(*inp.values())[0]

    def r(inp):
        return rec(*inp.values(), scale=scale)[0] if scale is not None else rec(*inp.values())[0]

    return c, r, _fla_naive(name)


def _fla_naive(name: str):
    try:
        if name == "rwkv7":
            from fla.ops.generalized_delta_rule.dplr.naive import dplr_chunkwise

            def fn(inp):
                hf = [inp[n].transpose(1, 2) for n in ("r", "k", "v", "a", "b", "w")]
                return dplr_chunkwise(hf[0] * hf[0].shape[-1] ** 0.5, *hf[1:], chunk_size=32)[0]

            return fn
        if name == "mamba2":
            from fla.ops.simple_gla.naive import naive_chunk_simple_gla

            return lambda inp: naive_chunk_simple_gla(*inp.values(), scale=1.0)[0]
        if name == "deltanet":
            from fla.ops.delta_rule.naive import delta_rule_chunkwise

            return lambda inp: delta_rule_chunkwise(
                *(t.transpose(1, 2) for t in inp.values()), chunk_size=32
            )[0]
    except ImportError:
        return None
    return None  # FLA has no naive chunked GLA


# ---------------------------------------------------------------- measurements
def _linears_only(block, B: int, L: int, gen: torch.Generator) -> Callable[[], None]:
    """Every nn.Linear of the block applied once to B·L tokens: the dense work no chunked form can skip,
    so its tokens/s bounds the block's chunked forward."""
    layers = [m for m in block.modules() if isinstance(m, torch.nn.Linear)]
    inputs = [torch.randn(B, L, m.in_features, generator=gen) for m in layers]

    def run():
        for m, x in zip(layers, inputs):
            m(x)

    return run


def _step_loop(block, x: torch.Tensor) -> torch.Tensor:
    state, ys = None, []
    for t in range(x.shape[1]):
        y, state = block(x[:, t : t + 1], state)
        ys.append(y)
    return torch.cat(ys, dim=1)


def bench_mixer(name: str, args, gen: torch.Generator) -> tuple[list[dict], list[dict]]:
    B, L, Ls, D, H = args.batch, args.length, args.step_length, args.d_model, args.heads
    torch.manual_seed(0)
    block = build_mixer(name, D, H)
    params = [p for p in block.parameters() if p.requires_grad]
    x = torch.randn(B, L, D, generator=gen)
    xs = x[:, :Ls]

    # (level, form, mode) -> (callable, tokens per batch row); each level's forms are timed interleaved
    block_fns = {
        ("block", "chunked", "fwd"): (_no_grad(lambda: block(x)), L),
        ("block", "linears_only", "fwd"): (_no_grad(_linears_only(block, B, L, gen)), L),
        ("block", "step_loop", "fwd"): (_no_grad(lambda: _step_loop(block, xs)), Ls),
        ("block", "chunked", "fwd_bwd"): (_fwd_bwd(lambda: block(x)[0], params), L),
        ("block", "step_loop", "fwd_bwd"): (_fwd_bwd(lambda: _step_loop(block, xs), params), Ls),
    }
    levels = [block_fns]
    if name in LINEAR:
        inp = _op_inputs(name, block, B, L, gen)
        inp_s = {n: t[:, :Ls] for n, t in inp.items()}
        chunk, rec, naive = _op_calls(name)
        forms = [("chunked", chunk, inp, L), ("step_loop", rec, inp_s, Ls)]
        if naive is not None and L % 32 == 0:
            forms.append(("fla_naive", naive, inp, L))
        op_fns = {}
        for form, fn, data, length in forms:
            leaves = {n: t.clone().requires_grad_(True) for n, t in data.items()}
            op_fns["op", form, "fwd"] = (_no_grad(lambda fn=fn, data=data: fn(data)), length)
            op_fns["op", form, "fwd_bwd"] = (
                _fwd_bwd(lambda fn=fn, leaves=leaves: fn(leaves), list(leaves.values())),
                length,
            )
        levels.append(op_fns)
    rows: list[dict] = []
    for fns in levels:
        best = _best_times({k: fn for k, (fn, _) in fns.items()}, args.repeats)
        for (level, form, mode), (_, length) in fns.items():
            rows.append(dict(mixer=name, level=level, form=form, mode=mode, length=length,
                             tokens_per_s=B * length / best[level, form, mode]))  # fmt: skip
    return rows, _latency_and_state(name, block, args, gen)


def _latency_and_state(name, block, args, gen) -> list[dict]:
    """One-token step latency and state bytes after absorbing each history length (B = --batch)."""
    out = []
    B, D = args.batch, args.d_model
    absorbed, state = 0, None
    with torch.no_grad():
        for target in args.absorb:
            if name == "transformer" and target > args.kv_limit:
                out.append(dict(mixer=name, tokens_absorbed=target, step_latency_ms=None, state_bytes=None))
                continue
            while absorbed < target:
                n = min(args.absorb_chunk, target - absorbed)
                _, state = block(torch.randn(B, n, D, generator=gen), state)
                absorbed += n
            x1 = torch.randn(B, 1, D, generator=gen)
            times = []
            for _ in range(args.latency_repeats):
                t0 = time.perf_counter()
                block(x1, state)
                times.append(time.perf_counter() - t0)
            times.sort()
            out.append(dict(mixer=name, tokens_absorbed=target, step_latency_ms=1e3 * times[len(times) // 2],
                            state_bytes=state_nbytes(state)))  # fmt: skip
    return out


# ---------------------------------------------------------------- reporting
def summarise(rows: list[dict]) -> list[dict]:
    """Per mixer, level and mode: chunked tokens/s and its speed-up over the step loop and FLA naive."""
    idx = {(r["mixer"], r["level"], r["form"], r["mode"]): r["tokens_per_s"] for r in rows}
    out = []
    for mixer, level, form, mode in idx:
        if form != "chunked":
            continue
        c = idx[(mixer, level, form, mode)]
        s, n = idx.get((mixer, level, "step_loop", mode)), idx.get((mixer, level, "fla_naive", mode))
        d = idx.get((mixer, level, "linears_only", mode))
        out.append(dict(mixer=mixer, level=level, mode=mode, chunked_tok_s=c, step_loop_tok_s=s,
                        x_vs_step=c / s if s else None, fla_naive_tok_s=n,
                        x_vs_fla_naive=c / n if n else None,
                        linears_only_x_vs_step=d / s if d and s else None))  # fmt: skip
    return out


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


def format_table(summary: list[dict], latency: list[dict]) -> str:
    lines = [
        f"{'mixer':<12}{'level':<7}{'mode':<9}{'chunked tok/s':>15}{'step tok/s':>12}{'×step':>8}"
        f"{'FLA naive tok/s':>17}{'×naive':>8}{'linears-only ×step':>20}"
    ]
    for r in summary:
        lines.append(
            f"{r['mixer']:<12}{r['level']:<7}{r['mode']:<9}{_fmt(r['chunked_tok_s'], ',.0f'):>15}"
            f"{_fmt(r['step_loop_tok_s'], ',.0f'):>12}{_fmt(r['x_vs_step'], '.1f'):>8}"
            f"{_fmt(r['fla_naive_tok_s'], ',.0f'):>17}{_fmt(r['x_vs_fla_naive'], '.1f'):>8}"
            f"{_fmt(r['linears_only_x_vs_step'], '.1f'):>20}"
        )
    lines += ["", f"{'mixer':<12}{'absorbed':>10}{'step ms':>10}{'state bytes':>14}"]
    for r in latency:
        lines.append(
            f"{r['mixer']:<12}{r['tokens_absorbed']:>10,}{_fmt(r['step_latency_ms'], '.3f'):>10}"
            f"{_fmt(r['state_bytes'], ','):>14}"
        )
    return "\n".join(lines)


def _csv_bytes(rows: list[dict]) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue().encode()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m lady.benchmark mixers", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="outputs/benchmark_mixers", help="output folder")
    p.add_argument("--mixers", nargs="+", default=sorted(MIXERS), choices=sorted(MIXERS))
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--length", type=int, default=3200, help="tokens per sequence for the chunked forms")
    p.add_argument("--step-length", type=int, default=128, help="tokens the step loops are timed on")
    p.add_argument("--d-model", type=int, default=256)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2, help="timed repeats (best is kept)")
    p.add_argument("--absorb", type=int, nargs="+", default=[10, 1_000, 100_000], help="history lengths")
    p.add_argument("--absorb-chunk", type=int, default=4096, help="tokens per call while absorbing history")
    p.add_argument(
        "--kv-limit", type=int, default=10_000, help="longest history the KV-cache baseline absorbs"
    )
    p.add_argument("--latency-repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a smoke test (seconds)")
    args = p.parse_args(argv)
    if args.quick:
        args.length, args.step_length, args.d_model, args.heads = 32, 4, 32, 2
        args.repeats, args.absorb, args.absorb_chunk, args.latency_repeats = 1, [10, 100, 300], 512, 3
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    threads_before = torch.get_num_threads()  # restored: main() also runs inside other processes (tests)
    torch.set_num_threads(args.threads)
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads_before)


def _run(args: argparse.Namespace) -> dict:
    gen = torch.Generator().manual_seed(0)
    rows, latency = [], []
    for name in tqdm(args.mixers, desc="mixers"):
        r, lat = bench_mixer(name, args, gen)
        rows += r
        latency += lat
    summary = summarise(rows)
    out = Path(args.out)
    report = dict(
        config={k: v for k, v in vars(args).items() if k != "out"},
        device="cpu", kernel_path=kernel_path("cpu"), torch=torch.__version__,
        python=platform.python_version(), platform=platform.platform(), threads=torch.get_num_threads(),
        dtype="float32",
        throughput=rows, summary=summary, latency=latency,
    )  # fmt: skip
    atomic_write_bytes(out / "mixers.csv", _csv_bytes(rows))
    atomic_write_bytes(out / "latency.csv", _csv_bytes(latency))
    atomic_write_bytes(out / "mixers.json", json.dumps(report, indent=2).encode())
    print(format_table(summary, latency))
    print(f"\nwritten to {out}/ (mixers.csv, latency.csv, mixers.json)")
    return report


if __name__ == "__main__":
    main()
