"""What each hand-written fast path of lady.mixers costs or gains in a model step.

    OMP_NUM_THREADS=1 python tools/mixer_paths.py --backbones rwkv7 gla mamba2 deltanet --repeats 7

Builds the ``tiny`` LADY (demo shapes: batch 16, 4 history frames) per backbone and times, interleaved
in this one process at one thread, (a) a training step (forward, loss, backward) and (b) an inference
forward (eval, ``torch.no_grad``), once with every fast path and once with each fast path swapped for
its plain-PyTorch twin (``--paths`` picks them; default: those the backbone runs). Times are the
process's CPU time (one thread), which a shared machine disturbs far less than wall time.
Prints the median time of each variant and its ratio
to the all-fast one; a ratio of 1.10 means the fast path saves 10 % of the step.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests.model.conftest.make_batch

from tests.model.conftest import make_batch  # noqa: E402

from lady.mixers import layers, mamba2, rwkv7  # noqa: E402
from lady.mixers.ops import _chunking, simple_gla  # noqa: E402
from lady.model import build_lady  # noqa: E402


def _plain_scan(S0, M, c, d, Q, O):
    # The batched inter-chunk scan through autograd: same loop, same batched readout.
    N, states, S = c.shape[0], [], S0
    for n in range(N):
        states.append(S)
        nxt = c[n] if d is None else torch.addcmul(c[n], S, d[n])
        S = nxt if M is None else torch.baddbmm(nxt, M[n], S)
    Ss = torch.stack(states)
    o = torch.baddbmm(O.flatten(0, 1), Q.flatten(0, 1), Ss.flatten(0, 1)).view(O.shape)
    return o, S


def _plain_decay_scan(S0, d, c):
    states, S = [], S0
    for n in range(c.shape[1]):
        states.append(S)
        S = torch.addcmul(c[:, n], S, d[:, n])
    return torch.stack(states, 1), S


def _plain_conv(x, cache, w, bias):
    W, (B, _, D) = w.shape[0], x.shape
    prev = cache if cache is not None else x.new_zeros(B, W - 1, D)
    xin = torch.cat([prev, x], dim=1).transpose(1, 2)  # (B, D, W-1+L)
    return F.conv1d(xin, w.t().unsqueeze(1), bias, groups=D).transpose(1, 2)


def _plain_rms(x, weight, eps):
    y = F.rms_norm(x, (x.shape[-1],), eps=eps)
    return y if weight is None else y * weight


def _plain_lerps(x, prev, mu):
    xx, _ = layers.token_shift(x, prev)
    return tuple(torch.addcmul(x, xx, m) for m in mu)


class _Apply:
    def __init__(self, fn):
        self.apply = fn


# path name -> [(module, attribute, plain replacement)]
PATHS = {
    "scan_fn": [(_chunking, "_ScanFn", _Apply(_plain_scan))],
    "decay_scan_fn": [(simple_gla, "_DecayScan", _Apply(_plain_decay_scan))],
    "causal_conv_fn": [(layers, "_causal_conv", _plain_conv)],
    "rms_norm_fn": [(layers, "_RMSNormFn", _Apply(_plain_rms))],
    "squared_relu_fn": [(layers, "_SquaredReLU", _Apply(lambda x: torch.relu(x).square()))],
    "shift_lerp_fn": [(rwkv7, "_ShiftLerp", _Apply(_plain_lerps))],
    "in_place_no_grad": [(m, "no_autograd", lambda *t: False) for m in (layers, rwkv7, mamba2)],
    "op_segments": [(_chunking, "_SEGMENT_BYTES", 2**62)],
    "block_segments": [(mamba2.Mamba2Block, "activation_width", lambda self: None)],
}


# The fast paths each backbone's blocks run (tiny defaults: GLA without short convs).
USED = {
    "rwkv7": ["scan_fn", "shift_lerp_fn", "squared_relu_fn", "in_place_no_grad", "op_segments"],
    "gla": ["scan_fn", "rms_norm_fn", "in_place_no_grad", "op_segments"],
    "mamba2": [
        "decay_scan_fn",
        "causal_conv_fn",
        "rms_norm_fn",
        "in_place_no_grad",
        "op_segments",
        "block_segments",
    ],
    "deltanet": ["scan_fn", "causal_conv_fn", "rms_norm_fn", "in_place_no_grad", "op_segments"],
}


@contextlib.contextmanager
def plain(paths):
    saved = [(m, a, getattr(m, a)) for p in paths for m, a, _ in PATHS[p]]
    try:
        for p in paths:
            for m, a, new in PATHS[p]:
                setattr(m, a, new)
        yield
    finally:
        for m, a, old in saved:
            setattr(m, a, old)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--backbones", nargs="+", default=["rwkv7"])
    ap.add_argument("--paths", nargs="+", default=None, help="default: the paths the backbone runs")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    batch = make_batch("tiny", b=args.batch, t=args.frames, seed=0, distinct=True)
    for backbone in args.backbones:
        torch.manual_seed(0)
        model = build_lady("tiny", backbone=backbone, cross="lica", history_frames=args.frames)

        def train_step(model=model):
            model.train()
            out, _ = model(batch)
            model.loss(out, batch)["loss"].backward()
            model.zero_grad(set_to_none=True)

        def infer(model=model):
            model.eval()
            with torch.no_grad():
                model(batch, generator=torch.Generator().manual_seed(0))

        # Paths removed since the measurement in docs/mixers.md are skipped (run this script against the
        # mixers of commit e6a32b7 to see them all).
        paths = [p for p in (args.paths or USED[backbone]) if all(hasattr(m, a) for m, a, _ in PATHS[p])]
        variants = [("all fast", [])] + [(f"plain {p}", [p]) for p in paths] + [("all plain", paths)]
        for mode, fn in (("train step", train_step), ("inference", infer)):
            fn()  # warm-up
            times = {name: [] for name, _ in variants}
            for _ in range(args.repeats):
                for name, paths in variants:
                    with plain(paths):
                        t0 = time.process_time()
                        fn()
                        times[name].append(time.process_time() - t0)
            base = statistics.median(times["all fast"])
            for name, _ in variants:
                med = statistics.median(times[name])
                print(
                    f"{backbone:9s} {mode:10s} {name:26s} {med * 1e3:8.1f} ms  x{med / base:5.3f}", flush=True
                )


if __name__ == "__main__":
    main()
