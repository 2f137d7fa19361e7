"""Size and speed of the LADY model on this machine.

    python -m lady.model.measure --backbone rwkv7 --cross lica --frames 10 --stream 100 --threads 2

Prints the parameter counts of ``paper`` and ``tiny``, the forward+backward time per sample at
``tiny`` over a T-frame window, and the streaming per-frame latency (``plan``) after ``frames`` and
after ``stream`` frames of history (flat for the linear backbones), with the state size.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tqdm import tqdm

from lady.data.schema import NUM_AGENTS, NUM_BEV_CLASSES, NUM_POSES, NUM_STATUS, get_profile
from lady.model.configs import build_lady


def random_batch(profile: str, b: int, t: int) -> dict[str, torch.Tensor]:
    p = get_profile(profile)
    return {
        "camera": torch.rand(b, t, 3, *p.camera_hw),
        "lidar": torch.rand(b, t, 1, *p.lidar_hw),
        "status": torch.randn(b, t, NUM_STATUS),
        "trajectory": torch.cumsum(torch.rand(b, NUM_POSES, 3), 1),
        "agent_states": torch.randn(b, NUM_AGENTS, 5),
        "agent_labels": torch.rand(b, NUM_AGENTS) < 0.3,
        "bev_semantic_map": torch.randint(0, NUM_BEV_CLASSES, (b, *p.bev_hw)),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="rwkv7")
    ap.add_argument("--cross", default="lica")
    ap.add_argument("--frames", type=int, default=10, help="training window T and the first latency point")
    ap.add_argument("--stream", type=int, default=100, help="the second latency point (frames of history)")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    result: dict = {"backbone": args.backbone, "cross": args.cross, "threads": torch.get_num_threads()}
    for size in ("paper", "tiny"):
        model = build_lady(size, backbone=args.backbone, cross=args.cross)
        result[f"params_{size}"] = sum(p.numel() for p in model.parameters())

    # forward + backward over a T-frame window, per sample
    batch = random_batch("tiny", args.batch, args.frames)
    model.train()
    times = []
    for _ in tqdm(range(args.repeats + 1), desc="forward+backward"):
        t0 = time.perf_counter()
        out, _ = model(batch)
        model.loss(out, batch)["loss"].backward()
        times.append(time.perf_counter() - t0)
    result["train_ms_per_sample"] = 1000 * statistics.median(times[1:]) / args.batch

    # streaming: one frame per call with the carried state
    model.eval()
    frame = {k: v[:1, 0] for k, v in random_batch("tiny", 1, 1).items() if k in ("camera", "lidar", "status")}
    state = model.init_state(1)
    lat, size = {}, {}
    window = args.repeats
    with torch.no_grad():
        for i in tqdm(range(1, args.stream + window + 1), desc="streaming"):
            t0 = time.perf_counter()
            _, _, state = model.plan(frame, state)
            dt = time.perf_counter() - t0
            for point in (args.frames, args.stream):
                if point <= i < point + window:
                    lat.setdefault(point, []).append(dt)
                    size[point] = state.nbytes
    for point in (args.frames, args.stream):
        result[f"stream_ms_after_{point}"] = 1000 * statistics.median(lat[point])
        result[f"state_bytes_after_{point}"] = size[point]
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
