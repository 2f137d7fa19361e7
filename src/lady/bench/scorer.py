"""Throughput of the PDM scorer: candidates scored per second.

    python -m lady.bench.scorer                       # B = 32, M = 20 and 100, 30 agents, every tracker
    python -m lady.bench.scorer --threads 1 --speed-spread 1.5 --lateral-spread 1   # plans mostly in lane
    python -m lady.bench.scorer --batch 8 --candidates 20 --threads 1 --device cpu

Records are synthetic: a straight 3-lane road with 30 vehicles in lane-following traffic around the ego
(8-14 m gaps, 4-13 m/s); candidates fan out in speed and lateral offset, so some of them collide or come
close enough to need the exact box test.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from lady.bench.timing import measure_latency
from lady.data.schema import (
    CENTERLINE_POINTS,
    CENTERLINE_START_M,
    METRIC_MAX_OBJECTS,
    METRIC_NUM_STATES,
    get_profile,
)
from lady.metrics.pdm import PDMScorer


def synthetic_batch(
    batch: int, agents: int = 30, seed: int = 0, device: str = "cpu"
) -> dict[str, torch.Tensor]:
    """A batched metric record (schema shapes) with `agents` vehicles moving along a straight road."""
    g = torch.Generator().manual_seed(seed)
    prof = get_profile("navsim")
    h, w = prof.drivable_hw
    x0, y0 = prof.drivable_origin_m
    r = prof.drivable_resolution_m
    ys = y0 + (torch.arange(w) + 0.5) * r
    drivable = (ys.abs() <= 5.25).expand(h, w)  # three 3.5 m lanes
    t = torch.arange(METRIC_NUM_STATES) * 0.1
    s = CENTERLINE_START_M + torch.arange(CENTERLINE_POINTS, dtype=torch.float32)
    centerline = torch.stack([s, torch.zeros_like(s), torch.zeros_like(s)], dim=-1)
    objects = torch.zeros(batch, METRIC_MAX_OBJECTS, METRIC_NUM_STATES, 5)
    # Three lanes of traffic, 10 vehicles each at 8-14 m gaps; each lane flows at its own speed.
    per_lane = agents // 3
    lane = torch.arange(agents) // per_lane  # (A,) 0, 1, 2 (last lane takes the remainder)
    lane = lane.clamp(max=2)
    gaps = 8 + torch.rand(batch, agents, generator=g) * 6
    x = torch.zeros(batch, agents)
    for i in range(3):
        sel = lane == i
        x[:, sel] = torch.cumsum(gaps[:, sel], dim=1) - 40 + torch.rand(batch, 1, generator=g) * 8
    y = (lane.float() - 1) * 3.5
    in_ego_lane = (lane == 1) & (x.abs() < 8)
    x = torch.where(in_ego_lane, x + 16, x)  # keep the ego's own slot free at t = 0
    flow = 4 + torch.rand(batch, 3, generator=g) * 8  # (B, 3) lane speeds
    v = flow[:, lane] + torch.rand(batch, agents, generator=g)
    objects[:, :agents, :, 0] = x[..., None] + v[..., None] * t
    objects[:, :agents, :, 1] = y[:, None]
    objects[:, :agents, :, 3] = 4.5
    objects[:, :agents, :, 4] = 2.0
    valid = torch.zeros(batch, METRIC_MAX_OBJECTS, METRIC_NUM_STATES, dtype=torch.bool)
    valid[:, :agents] = True
    rec = {
        "drivable_area": drivable.expand(batch, h, w).clone(),
        "drivable_origin_res": torch.tensor([x0, y0, r]).expand(batch, 3).clone(),
        "centerline": centerline.expand(batch, -1, -1).clone(),
        "objects": objects,
        "objects_valid": valid,
        "objects_type": torch.zeros(batch, METRIC_MAX_OBJECTS, dtype=torch.int64),
        "expert_progress": flow[:, 1] * 4,
        "ego_dynamics": torch.stack([flow[:, 1], *torch.zeros(3, batch)], dim=-1),
    }
    return {k: v.to(device) for k, v in rec.items()}


def synthetic_candidates(
    batch: int,
    candidates: int,
    ego_speed: torch.Tensor,
    seed: int = 0,
    device: str = "cpu",
    speed_spread: float = 3.0,
    lateral_spread: float = 4.0,
) -> torch.Tensor:
    """(B, M, 8, 3) plans fanning out in speed (current +- speed_spread m/s) and end lateral offset
    (+- lateral_spread m). The defaults change lanes into traffic often (a contact-heavy stress case);
    speed_spread=1.5, lateral_spread=1 keeps most plans in lane."""
    g = torch.Generator().manual_seed(seed + 1)
    t = torch.arange(1, 9) * 0.5
    speed = (
        ego_speed.cpu()[:, None, None]
        + (torch.rand(batch, candidates, 1, generator=g) - 0.5) * 2 * speed_spread
    )
    lateral = (torch.rand(batch, candidates, 1, generator=g) - 0.5) * 2 * lateral_spread
    x = speed * t
    y = lateral * (t / 4.0) ** 2
    heading = torch.atan2(lateral * 2 * t / 16.0, speed.clamp_min(0.1))
    return torch.stack([x, y, heading], dim=-1).to(device)


def measure(
    batch: int,
    candidates: int,
    tracker: str,
    device: str = "cpu",
    repeats: int = 3,
    speed_spread: float = 3.0,
    lateral_spread: float = 4.0,
) -> tuple[float, float, float]:
    """Median candidates per wall-clock second and per process-CPU second of PDMScorer(tracker) over
    `repeats` runs after one warm-up. On a shared machine the CPU-second rate (with --threads 1) is the
    one that does not depend on what else runs. Also returns the share of candidates with a collision
    (NC < 1), since the cost grows with the number of contacts."""
    metric = synthetic_batch(batch, device=device)
    traj = synthetic_candidates(
        batch, candidates, metric["ego_dynamics"][:, 0], device=device, speed_spread=speed_spread,
        lateral_spread=lateral_spread,
    )  # fmt: skip
    scorer = PDMScorer(tracker=tracker)
    collided = float((scorer(traj, metric)["nc"] < 1).float().mean())  # also the warm-up
    cpu: list[float] = []

    def call() -> None:
        start_cpu = time.process_time()
        scorer(traj, metric)
        cpu.append(time.process_time() - start_cpu)

    wall = measure_latency(call, device=device, warmup=0, repeats=repeats)
    n = batch * candidates
    return n / (wall.median_ms / 1e3), n / statistics.median(cpu), collided


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--candidates", type=int, nargs="+", default=[20, 100])
    parser.add_argument("--trackers", nargs="+", default=["none", "bicycle", "lqr"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0 = leave as is)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--speed-spread", type=float, default=3.0, help="candidate speeds: current +- this, m/s"
    )
    parser.add_argument("--lateral-spread", type=float, default=4.0, help="candidate end offsets: +- this, m")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for tracker in args.trackers:
        for m in args.candidates:
            rate, cpu_rate, collided = measure(
                args.batch, m, tracker, args.device, args.repeats, args.speed_spread, args.lateral_spread
            )
            row = {
                "tracker": tracker,
                "batch": args.batch,
                "candidates": m,
                "agents": 30,
                "cand_per_s": round(rate),
                "cand_per_cpu_s": round(cpu_rate),
                "collision_rate": round(collided, 3),
            }
            rows.append(row)
            print(json.dumps(row))
    print(json.dumps({"device": args.device, "threads": torch.get_num_threads(), "torch": torch.__version__}))
    return rows


if __name__ == "__main__":
    main()
