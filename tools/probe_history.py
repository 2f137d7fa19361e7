"""Does a trained LADY carry what only history shows? A linear probe of the fused features.

For each window of the test logs the planner encodes the current frame alone (N = 1) and with its
history (N = T); a ridge regression, fitted on some logs and scored on the others (grouped K-fold),
reads from each the ego's own speed (from the fused BEV tokens without the status token) and the lead
vehicle's speed and acceleration (from the 10 Hz object boxes of the metric
record: speed over the first 0.5 s, acceleration over the first 1 s; visible only across frames) and,
as a control, its distance (visible in one frame). If the N = T features predict the speed clearly
better than the N = 1 features, the fusion carries history and the decoder does not use it; if not,
the fusion does not carry it. Also prints how much the planned trajectory moves between N = 1 and N = T,
and, per fusion stage, how much of the current frame's mixer output comes from other tokens at all
(``context_share``: output with the whole sequence against each token alone) and from the earlier frames
(``history_share``: against the current frame's tokens alone), as relative norms; with ``frame_shift``
also the shift term's norm against the current frame's mixer input (``shift_share``: the previous frame's
path that goes around the mixer); and the ego's speed read from each stage's mixer input tokens of the
current frame alone against the current and previous frames (is the motion in what the fusion is given?).

    python tools/probe_history.py CKPT [CKPT ...] --cache data/synthetic_tiny_200x30_seed0_w5_rec0.3_gzip \
        --split 0.7 0.1 0.2 --history 4 [--out probe.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from lady.data import DrivingDataModule, decode_batch
from lady.data.cache import atomic_write_json
from lady.lit.checkpoint import load_planner
from lady.model.losses import agent_loss
from lady.model.prediction import motion_targets, prediction_loss, prediction_targets

LANE_HALF_WIDTH_M = 2.0
DT = 0.1  # object boxes at 10 Hz


def lead_labels(metric: dict) -> np.ndarray:
    """(B, 4): lead vehicle's distance, speed, acceleration, present (0 / 1); ego frame, metres, s."""
    obj = metric["objects"].float().numpy()  # (B, O, 41, 5): x, y, heading, length, width
    valid = metric["objects_valid"].bool().numpy()  # (B, O, 41)
    out = np.zeros((obj.shape[0], 4), np.float32)
    for b in range(obj.shape[0]):
        x, y = obj[b, :, 0, 0], obj[b, :, 0, 1]
        ok = valid[b, :, 0] & valid[b, :, 10] & (x > 2.0) & (np.abs(y) < LANE_HALF_WIDTH_M)
        if not ok.any():
            continue
        i = int(np.argmin(np.where(ok, x, np.inf)))
        p = obj[b, i, :11, :2]
        v0 = np.linalg.norm(p[5] - p[0]) / (5 * DT)
        v1 = np.linalg.norm(p[10] - p[5]) / (5 * DT)
        out[b] = (x[i], v0, (v1 - v0) / (5 * DT), 1.0)
    return out


@torch.no_grad()
def encode(net, camera: torch.Tensor, lidar: torch.Tensor):
    """``net.encoder`` over the frames (state None, current frame kept) and, per fusion stage, the
    mixer's input tokens (B, T * n_tokens, D) and, with frame_shift, the shift term (B, T, n_tokens, D)."""
    seen: list[torch.Tensor] = []
    shifted: list[torch.Tensor] = []
    hooks = [
        f.mixer.register_forward_hook(
            lambda m, args, kw, out: seen.append(kw.get("x", args[0] if args else None)), with_kwargs=True
        )
        for f in net.encoder.fusions
    ]
    # With frame_shift the previous frame also enters through the shift, before the mixer.
    hooks += [
        f.frame_shift.register_forward_hook(lambda m, args, out: shifted.append(out))
        for f in net.encoder.fusions
        if getattr(f, "frame_shift", None) is not None
    ]
    try:
        lidar_map, _, _ = net.encoder(camera, lidar, None, keep="last")
    finally:
        for h in hooks:
            h.remove()
    return lidar_map, seen, shifted


@torch.no_grad()
def features(net, batch: dict, n: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, list]:
    """Pooled fused features (B, F), the planned trajectory (B, 8, 3), the agent prediction head's
    ADE (m, over the batch's matched agents; with a BEV motion head the pair (ADE, [error sum over the
    covered pixels, their count, error sum over the moving ones (> 1 m/s), their count, a standing
    predictor's error sum there])), the fused BEV tokens alone, without the ego-status
    token (B, n_bev * D), and per fusion stage the mixer's input tokens of the current and of the
    previous frame, flattened ([(cur, prev)], each (B, n_tokens * D); empty for n = 1), from the last
    n frames."""
    sub = {k: batch[k][:, -n:] for k in ("camera", "lidar", "status")}
    lidar_map, seen, _ = encode(net, sub["camera"], sub["lidar"])
    context = net.context(lidar_map, sub["status"][:, -1])
    ego, agents = net.queries(context)
    feat = torch.cat([context.mean(1), ego[:, 0], agents.mean(1)], dim=-1)
    noise = torch.zeros((sub["camera"].shape[0], *net.noise_shape), dtype=torch.float32)
    out, _ = net(sub, noise=noise, judge="last")
    gt_states, gt_valid = batch["agent_states"].float(), batch["agent_labels"].bool()
    _, _, perm = agent_loss(out["agent_states"], out["agent_logits"], gt_states, gt_valid, net.loss_weights)
    future, valid = prediction_targets(gt_states, gt_valid, batch["metric"])
    ade = float(prediction_loss(out["agent_future"], perm, future, valid)[1])
    if "bev_motion" in out:  # the BEV motion head's error sums (m/s) over covered / moving pixels
        ego_v = batch["status"][:, -1, 4:6].float() if net.bev_motion_relative else None
        target, occupied = motion_targets(batch["metric"], net.bev_hw, net.bev_pixel_m, ego_v)
        err = (out["bev_motion"] - target).abs().sum(1)  # (B, H, W)
        moving = occupied & (target.norm(dim=1) > 1.0)
        motion = [
            float(err[occupied].sum()),
            float(occupied.sum()),
            float(err[moving].sum()),
            float(moving.sum()),
        ]
        motion.append(float(target.abs().sum(1)[moving].sum()))  # a standing predictor on the moving pixels
        ade = (ade, motion)
    tokens = []
    if n > 1:
        for fusion, x in zip(net.encoder.fusions, seen, strict=True):
            k = fusion.tokens_per_frame
            tokens.append((x[:, -k:].flatten(1).numpy(), x[:, -2 * k : -k].flatten(1).numpy()))
    return feat.numpy(), out["trajectory"].numpy(), ade, context[:, :-1].flatten(1).numpy(), tokens


@torch.no_grad()
def mixing_shares(net, batch: dict, n: int) -> list[dict[str, float]]:
    """Per fusion stage: relative change of the current frame's mixer output when the other tokens
    (context_share) or the earlier frames (history_share) are taken away."""
    _, seen, shifted = encode(net, batch["camera"][:, -n:], batch["lidar"][:, -n:])
    shares = []
    for i, (fusion, x) in enumerate(zip(net.encoder.fusions, seen, strict=True)):
        k = fusion.tokens_per_frame
        b, length, d = x.shape
        full = fusion.mixer(x)[0][:, -k:]
        alone = fusion.mixer(x.reshape(b * length, 1, d))[0].reshape(b, length, d)[:, -k:]
        current = fusion.mixer(x[:, -k:])[0]
        norm = full.norm()
        shares.append(
            {
                "context_share": float((full - alone).norm() / norm),
                "history_share": float((full - current).norm() / norm),
            }
        )
        if shifted:  # the current frame's shift term against the mixer input it is part of
            k_shift = shifted[i][:, -1]
            shares[-1]["shift_share"] = float(k_shift.norm() / x[:, -k:].norm())
    return shares


def ridge_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5) -> float:
    """Out-of-fold R^2 of a ridge regression on standardised features, grouped by log (no log is in
    both the fitting and the scored part); the best of a grid of penalties (the same grid for every
    feature set, so the comparison between them is fair)."""
    logs = np.unique(groups)
    fold_of = {g: i % folds for i, g in enumerate(np.random.default_rng(0).permutation(logs))}
    fold = np.array([fold_of[g] for g in groups])
    best = -np.inf
    for alpha in np.logspace(-1, 4, 11):
        pred = np.zeros_like(y)
        for k in range(min(folds, len(logs))):
            tr, te = fold != k, fold == k
            mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
            a, b = (x[tr] - mu) / sd, (x[te] - mu) / sd
            ym = y[tr].mean()
            if a.shape[1] > a.shape[0]:  # more features than samples: the same ridge in its dual form
                pred[te] = b @ (a.T @ np.linalg.solve(a @ a.T + alpha * np.eye(a.shape[0]), y[tr] - ym)) + ym
                continue
            w = np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ (y[tr] - ym))
            pred[te] = b @ w + ym
        best = max(best, float(1 - ((pred - y) ** 2).sum() / ((y - y.mean()) ** 2).sum()))
    return best


def probe(ckpt: str, args) -> dict:
    torch.manual_seed(0)
    net = load_planner(ckpt)
    dm = DrivingDataModule(
        args.cache, history_frames=args.history, batch_size=32, split=tuple(args.split), seed=args.seed
    )
    dm.setup("test")
    rows: dict[str, list] = {
        k: [] for k in ("f1", "fT", "t1", "tT", "y", "log", "fam", "b1", "bT", "ego_speed", "tokens")
    }
    ades: dict[str, list[float]] = {"N1": [], f"N{args.history}": []}
    motion: dict[str, list] = {"N1": [], f"N{args.history}": []}
    shares = None
    for batch in map(decode_batch, dm.test_dataloader()):  # a packed cache's 8-bit codes as floats
        if shares is None:
            shares = mixing_shares(net, batch, args.history)
        f1, t1, ade1, b1, _ = features(net, batch, 1)
        fT, tT, adeT, bT, tokens = features(net, batch, args.history)
        rows["b1"].append(b1), rows["bT"].append(bT), rows["tokens"].append(tokens)
        rows["ego_speed"].append(batch["status"][:, -1, 4].float().numpy())
        if isinstance(ade1, tuple):
            (ade1, m1), (adeT, mT) = ade1, adeT
            motion["N1"].append(m1), motion[f"N{args.history}"].append(mT)
        ades["N1"].append(ade1), ades[f"N{args.history}"].append(adeT)
        rows["f1"].append(f1), rows["fT"].append(fT), rows["t1"].append(t1), rows["tT"].append(tT)
        rows["y"].append(lead_labels(batch["metric"]))
        rows["log"] += list(batch["log"])
        rows["fam"] += list(batch["scenario"])
    f1, fT, y = (np.concatenate(rows[k]) for k in ("f1", "fT", "y"))
    t1, tT = np.concatenate(rows["t1"]), np.concatenate(rows["tT"])
    logs, has = np.asarray(rows["log"]), y[:, 3] > 0
    result = {
        "ckpt": ckpt,
        "windows": int(len(y)),
        "with_lead": int(has.sum()),
        "trajectory_change_m": float(np.linalg.norm(t1[..., :2] - tT[..., :2], axis=-1).mean()),
        "fusion_stages": shares,
        # Other agents move visibly only across frames: the prediction ADE should fall with history.
        "agent_ade_m": {k: float(np.mean(v)) for k, v in ades.items()},
    }
    if motion["N1"]:  # the agents' velocity on the BEV grid (m/s): history should lower the error
        sums = {k: np.asarray(v).sum(0) for k, v in motion.items()}
        result["bev_motion_l1"] = {k: float(v[0] / max(v[1], 1)) for k, v in sums.items()}
        result["bev_motion_l1_moving"] = {k: float(v[2] / max(v[3], 1)) for k, v in sums.items()}
        result["bev_motion_l1_moving"]["standing"] = float(sums["N1"][4] / max(sums["N1"][3], 1))
    # The ego's own speed, from the fused BEV tokens only (the status token excluded): with
    # status_kinematics=false this is visible only across frames.
    b1, bT, ego_v = (np.concatenate(rows[k]) for k in ("b1", "bT", "ego_speed"))
    result["ego_speed"] = {
        "r2_N1": ridge_r2(b1, ego_v, logs),
        f"r2_N{args.history}": ridge_r2(bT, ego_v, logs),
    }
    # Is the ego's motion in what the fusion is given? Its speed from each stage's input tokens of the
    # current frame alone and of the current and previous frames together (and their difference).
    result["ego_speed_from_stage_tokens"] = []
    for i in range(len(rows["tokens"][0])):
        cur = np.concatenate([t[i][0] for t in rows["tokens"]])
        prev = np.concatenate([t[i][1] for t in rows["tokens"]])
        result["ego_speed_from_stage_tokens"].append(
            {
                "r2_current": ridge_r2(cur, ego_v, logs),
                "r2_current_and_previous": ridge_r2(np.concatenate([cur, cur - prev], 1), ego_v, logs),
            }
        )
    for j, name in enumerate(("distance", "speed", "acceleration")):
        result[name] = {
            "r2_N1": ridge_r2(f1[has], y[has, j], logs[has]),
            f"r2_N{args.history}": ridge_r2(fT[has], y[has, j], logs[has]),
        }
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ckpts", nargs="+")
    ap.add_argument("--cache", required=True)
    ap.add_argument("--split", type=float, nargs=3, default=[0.7, 0.1, 0.2])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--history", type=int, default=4)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    results = [probe(c, args) for c in args.ckpts]
    for r in results:
        print(json.dumps(r, indent=1))
    if args.out:
        atomic_write_json(Path(args.out), results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
