"""How much does history tell about motion in the data itself? The ceiling a planner's history could reach.

The planner's own LiDAR branch (``tiny_cnn``, stem + four stages, global mean, a linear read-out) is
trained from scratch on nothing but three targets: the ego's speed (status entry 4 of the current frame),
and, on windows with a lead vehicle in the ego's lane, the lead's speed and acceleration (from the metric
record's 10 Hz boxes, as ``tools/probe_history.py`` reads them). It is fitted once on the current LiDAR
frame alone and once on the current frame with the ``--frames - 1`` frames before it stacked as channels
(newest first, as ``model.net.lidar_sweeps`` feeds them) and scored on the test windows (R²). The gap
between the two is what history can add; the single-frame score is what a frame already says (the scene's
layout tells a lot about how fast one drives in it).

    python tools/motion_in_data.py --cache data/synthetic_tiny_200x30_seed0_w5_rec0.3_gzip \
        --split 0.7 0.1 0.2 [--frames 2 --train 3000 --epochs 8 --out motion.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

from probe_history import lead_labels  # noqa: E402

from lady.data import DrivingDataModule, decode_batch  # noqa: E402
from lady.data.cache import atomic_write_json  # noqa: E402
from lady.model.backbone import build_backbone  # noqa: E402

TARGETS = ("ego_speed", "lead_speed", "lead_acceleration")


def windows(loader, n: int) -> dict[str, torch.Tensor]:
    """The first ``n`` windows of ``loader``: LiDAR (n, T, H, W) oldest first, targets (n, 3) and whether
    the lead targets exist (n,)."""
    lidar, targets, lead = [], [], []
    for batch in map(decode_batch, loader):  # a packed cache's 8-bit codes as floats
        labels = torch.from_numpy(lead_labels(batch["metric"]))  # distance, speed, acceleration, present
        lidar.append(batch["lidar"][:, :, 0].float())
        targets.append(torch.stack([batch["status"][:, -1, 4].float(), labels[:, 1], labels[:, 2]], 1))
        lead.append(labels[:, 3] > 0)
        if sum(len(t) for t in targets) >= n:
            break
    if not targets:
        raise SystemExit("motion_in_data: the split holds no windows")
    return {"lidar": torch.cat(lidar)[:n], "y": torch.cat(targets)[:n], "lead": torch.cat(lead)[:n]}


class Reader(nn.Module):
    """The planner's LiDAR branch over ``in_channels`` stacked frames, global mean, linear to the targets."""

    def __init__(self, in_channels: int):
        super().__init__()
        self.branch = build_backbone("tiny_cnn", in_channels, (16, 32, 64, 128))
        self.head = nn.Linear(self.branch.channels[-1], len(TARGETS))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.branch.stem(x)
        for stage in self.branch.stages:
            x = stage(x)
        return self.head(x.mean(dim=(2, 3)))


def fit_r2(train: dict, test: dict, frames: int, epochs: int, seed: int) -> dict[str, float]:
    """Held-out R² per target of a Reader fitted with Adam (batch 64) on the newest ``frames`` frames."""
    torch.manual_seed(seed)
    x, xt = train["lidar"].flip(1)[:, :frames], test["lidar"].flip(1)[:, :frames]  # newest first
    y, mask = train["y"], torch.stack([torch.ones_like(train["lead"]), train["lead"], train["lead"]], 1)
    mu = (y * mask).sum(0) / mask.sum(0)
    sd = (((y - mu) ** 2 * mask).sum(0) / mask.sum(0)).sqrt().clamp_min(1e-6)
    model = Reader(frames)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    for _ in range(epochs):
        model.train()
        for idx in torch.randperm(len(x)).split(64):
            err = (model(x[idx]) - (y[idx] - mu) / sd) ** 2 * mask[idx]
            loss = err.sum() / mask[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
    model.eval()
    with torch.no_grad():
        pred = model(xt) * sd + mu
    out = {}
    for i, name in enumerate(TARGETS):
        keep = torch.ones_like(test["lead"]) if i == 0 else test["lead"]
        p, t = pred[keep, i], test["y"][keep, i]
        out[name] = float(1 - ((p - t) ** 2).mean() / t.var())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True)
    ap.add_argument("--split", type=float, nargs=3, default=[0.7, 0.1, 0.2])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=2, help="frames stacked for the history reading")
    ap.add_argument("--train", type=int, default=3000, help="training windows")
    ap.add_argument("--test", type=int, default=1200, help="test windows")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.frames < 2:
        ap.error("--frames must be at least 2 (the current frame and one before it)")
    torch.set_num_threads(1)
    dm = DrivingDataModule(
        args.cache, history_frames=args.frames, batch_size=64, split=tuple(args.split), seed=args.seed
    )
    dm.setup("fit")
    dm.setup("test")
    train, test = windows(dm.train_dataloader(), args.train), windows(dm.test_dataloader(), args.test)
    result = {
        "cache": args.cache,
        "frames": args.frames,
        "train_windows": len(train["y"]),
        "test_windows": len(test["y"]),
        "test_windows_with_lead": int(test["lead"].sum()),
        "r2_current_frame": fit_r2(train, test, 1, args.epochs, args.seed),
        f"r2_{args.frames}_frames": fit_r2(train, test, args.frames, args.epochs, args.seed),
    }
    for name in TARGETS:
        one, many = result["r2_current_frame"][name], result[f"r2_{args.frames}_frames"][name]
        print(f"{name}: R² from the current LiDAR frame {one:.3f}, from {args.frames} frames {many:.3f}")
    print(json.dumps(result, indent=1))
    if args.out:
        atomic_write_json(Path(args.out), result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
