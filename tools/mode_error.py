"""Is a planner's open-loop error in its refinement or in its choice of mode?

For every k-th token of the first logs of a cache, plans the frame alone (N = 1) and compares three
trajectories with the expert's: the positive mode's anchor (the anchor nearest the GT, the mode the
training loss refines), that mode's refined candidate, and the plan (the candidate the selection picks).
If the refined candidate is much nearer the GT than the plan, the decoder can draw the right trajectory
and the selection misses it:

    python tools/mode_error.py outputs/reference/<run>/checkpoints/last.ckpt [more checkpoints] \
        [--cache data/synthetic_tiny_200x30_seed0_w5_gzip] [--logs 60] [--every 5] [--select confidence]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from lady.data import cache
from lady.lit.checkpoint import load_planner
from lady.model.lady import SELECTIONS
from lady.model.losses import nearest_anchor


def mode_errors(model, root: Path, logs: int, every: int) -> dict[str, float]:
    """Mean L2 (m, over the 8 poses) to the GT of the positive anchor, its refined candidate and the plan,
    the lateral error at 4 s of the first two, and how often the plan is the positive mode."""
    index = json.loads((root / "index.json").read_text())["logs"]
    anchors = model.decoder.anchors
    rows = []
    for log in sorted(index)[:logs]:
        for token in index[log]["tokens"][::every]:
            d = cache.load_token(root, log, token, ("transfuser_feature", "transfuser_target"))
            gt = torch.as_tensor(d["trajectory"])[None, :, :2]
            frame = {k: d[f"{k}_feature"][None] for k in ("camera", "lidar", "status")}
            plan, out, _ = model.plan(frame)
            pos = int(nearest_anchor(anchors, gt)[0])
            cand = out["candidates"][0, pos, :, :2]
            rows.append(
                (
                    (anchors[pos] - gt[0]).norm(dim=-1).mean().item(),
                    (cand - gt[0]).norm(dim=-1).mean().item(),
                    (plan[0, :, :2] - gt[0]).norm(dim=-1).mean().item(),
                    (anchors[pos, -1, 1] - gt[0, -1, 1]).abs().item(),
                    (cand[-1, 1] - gt[0, -1, 1]).abs().item(),
                    float(int(out["selected"][0]) == pos),
                )
            )
    if not rows:
        raise SystemExit(f"{root}: no tokens in the first {logs} logs")
    a = np.array(rows).mean(0)
    keys = ("anchor_l2", "candidate_l2", "plan_l2", "anchor_lat4s", "candidate_lat4s", "plan_is_positive")
    return {"tokens": len(rows), **dict(zip(keys, a.tolist(), strict=True))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--cache", default="data/synthetic_tiny_200x30_seed0_w5_gzip")
    ap.add_argument("--logs", type=int, default=60)
    ap.add_argument("--every", type=int, default=5, help="every k-th token of a log")
    ap.add_argument("--select", choices=SELECTIONS, help="override the checkpoints' selection")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.cache)
    if not (root / "index.json").is_file():
        raise SystemExit(f"--cache {root}: no index.json (not a lady cache)")
    for ckpt in args.ckpts:
        r = mode_errors(load_planner(ckpt, select=args.select), root, args.logs, args.every)
        print(
            f"{ckpt}: {r['tokens']} tokens, mean L2 to the GT: positive anchor {r['anchor_l2']:.2f} m, "
            f"its refined candidate {r['candidate_l2']:.2f} m, the plan {r['plan_l2']:.2f} m; lateral at 4 s:"
            f" anchor {r['anchor_lat4s']:.2f} m, candidate {r['candidate_lat4s']:.2f} m; the plan is the "
            f"positive mode in {100 * r['plan_is_positive']:.0f} % of the tokens"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
