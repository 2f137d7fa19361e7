"""How often ``lady.metrics.PDMScorer`` agrees with the official NAVSIM scorer, on synthetic tokens.

    python -m lady.metrics.agreement out=DIR tokens=N version=v1 [tracker=none|bicycle|lqr] [seed=0]
        [frames=8] [profile=tiny] [anchors=PATH.npy] [ep_reference=expert|scored] [max_tokens_per_log=8]

Draws ``tokens`` synthetic tokens from logs of every scenario family (``plan_jobs``: families in equal
shares, ``frames`` frames per log), builds each token twice — the official scorer's inputs from the world
(:mod:`lady.navsim.scene`) and LADY's metric record (``lady_metric``) — and scores the same candidates with
both: the expert, anchors (a built-in fan of arcs, or ``anchors=`` a (K, 8, 3) .npy), perturbed experts
(lateral offsets, speed scalings, hard brakes). Writes into ``out``:

- ``agreement.json``: per sub-score (nc, dac, ttc, ep, c) and pdms: ``exact_rate`` (equal values for the
  discrete sub-scores; within 0.05 for ep, c and pdms), ``mae``, ``spearman``, ``confusion`` (counts of
  ours/official value pairs of the discrete ones), the worst disagreements (token, family, candidate,
  values), per-family rates, and both scorers' candidates/s;
- ``agreement.md``: the table; ``agreement.png``: ours vs official PDMS;
- ``scores.npz``: every candidate's scores from both.

The official scorer is the devkit's: ``version=v1`` needs NAVSIM v1.1 on the path. ``version=v2`` (EPDMS
against the v2 devkit) is refused until ``PDMScorer`` has the EPDMS terms.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

DISCRETE = ("nc", "dac", "ttc")
CONTINUOUS = ("ep", "c", "pdms")
KEYS = DISCRETE + CONTINUOUS
TOLERANCE = 0.05
DEFAULTS = {
    "out": None,
    "tokens": 40,
    "version": "v1",
    "tracker": "none",
    "seed": 0,
    "frames": 8,
    "profile": "tiny",
    "anchors": None,
    "ep_reference": "scored",
    "worst": 20,
    "inputs": None,
}


# ---------------------------------------------------------------------- candidates
def _arc(v: float, kappa: float, times: np.ndarray) -> np.ndarray:
    """(len(times), 3) poses of a constant-speed, constant-curvature drive from the origin."""
    s = v * times
    if abs(kappa) < 1e-9:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], -1)
    h = kappa * s
    return np.stack([np.sin(h) / kappa, (1 - np.cos(h)) / kappa, h], -1)


def default_anchors() -> np.ndarray:
    """(9, 8, 3) a fan of arcs: 3, 8 and 14 m/s at curvature -0.04, 0, 0.04 1/m."""
    t = 0.5 * np.arange(1, 9)
    return np.stack([_arc(v, k, t) for v in (3.0, 8.0, 14.0) for k in (-0.04, 0.0, 0.04)])


def candidates(expert: np.ndarray, speed: float, anchors: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The candidates of a token: (M, 8, 3) poses and their names.

    expert (8, 3) in the ego frame; speed the ego's (m/s); anchors (K, 8, 3).
    """
    t = 0.5 * np.arange(1, 9)
    out, names = [expert], ["expert"]
    ramp = np.minimum(t / 2.0, 1.0)  # lateral offsets reached after 2 s
    for d in (-2.0, -1.0, -0.5, 0.5, 1.0, 2.0):
        c = expert.copy()
        normal = np.stack([-np.sin(expert[:, 2]), np.cos(expert[:, 2])], -1)
        c[:, :2] += (d * ramp)[:, None] * normal
        out.append(c)
        names.append(f"lateral{d:+.1f}")
    for f in (0.0, 0.5, 0.8, 1.2, 1.5):
        c = expert.copy()
        c[:, :2] *= f  # scales the travelled distance (a straight-ish path: speed scaling)
        out.append(c)
        names.append(f"speed_x{f:.1f}")
    for decel in (3.0, 6.0, 9.0):
        dist = np.where(t < speed / decel, speed * t - decel * t**2 / 2, speed**2 / (2 * decel))
        # the expert's path, walked only ``dist`` far: interpolate along its polyline
        path = np.concatenate([np.zeros((1, 3)), expert])
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
        if arc[-1] < 1e-3:
            c = np.zeros_like(expert)
        else:
            c = np.stack([np.interp(np.minimum(dist, arc[-1]), arc, path[:, i]) for i in range(3)], -1)
        out.append(c)
        names.append(f"brake{decel:.0f}")
    for i, a in enumerate(anchors):
        out.append(a)
        names.append(f"anchor{i}")
    return np.stack(out).astype(np.float64), names


# ---------------------------------------------------------------------- statistics
def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    if len(a) < 2 or np.all(a == a[0]) or np.all(b == b[0]):
        return None
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def agreement_stats(
    ours: dict[str, np.ndarray], official: dict[str, np.ndarray], meta: list[dict], worst: int = 20
) -> dict:
    """Agreement of two score dicts (key -> (C,)) over C candidates described by ``meta`` (C dicts)."""
    stats = {}
    for key in KEYS:
        a, b = np.asarray(ours[key], np.float64), np.asarray(official[key], np.float64)
        diff = np.abs(a - b)
        same = diff < 1e-6 if key in DISCRETE else diff <= TOLERANCE + 1e-9
        entry = {
            "exact_rate": float(same.mean()) if len(a) else None,
            "mae": float(diff.mean()) if len(a) else None,
            "spearman": _spearman(a, b),
            "mean_ours": float(a.mean()) if len(a) else None,
            "mean_official": float(b.mean()) if len(a) else None,
        }
        if key in DISCRETE or key == "c":
            pairs: dict[str, int] = {}
            for x, y in zip(a, b):
                k = f"ours={x:g},official={y:g}"
                pairs[k] = pairs.get(k, 0) + 1
            entry["confusion"] = dict(sorted(pairs.items()))
        order = np.argsort(-diff, kind="stable")[:worst]
        entry["worst"] = [
            {**meta[i], "ours": float(a[i]), "official": float(b[i])} for i in order if diff[i] > 1e-6
        ]
        stats[key] = entry
    return stats


def per_family(ours: dict, official: dict, meta: list[dict]) -> dict:
    fams = sorted({m["family"] for m in meta})
    out = {}
    for f in fams:
        idx = np.array([m["family"] == f for m in meta])
        row = {"candidates": int(idx.sum())}
        for key in KEYS:
            a, b = np.asarray(ours[key])[idx], np.asarray(official[key])[idx]
            diff = np.abs(a - b)
            row[key] = float((diff < 1e-6).mean() if key in DISCRETE else (diff <= TOLERANCE + 1e-9).mean())
        out[f] = row
    return out


# ---------------------------------------------------------------------- the run
def _parse(argv: list[str]) -> dict:
    cfg = dict(DEFAULTS)
    for arg in argv:
        if "=" not in arg:
            raise SystemExit(
                f"agreement: expected key=value arguments, got {arg!r}; keys: {', '.join(DEFAULTS)}"
            )
        k, v = arg.split("=", 1)
        if k not in DEFAULTS:
            raise SystemExit(f"agreement: unknown option {k!r}; expected one of {', '.join(DEFAULTS)}")
        cfg[k] = v
    if cfg["out"] is None:
        raise SystemExit("agreement: out=DIR is required")
    for k in ("tokens", "seed", "frames", "worst"):
        cfg[k] = int(cfg[k])
    if cfg["version"] not in ("v1", "v2"):
        raise SystemExit(f"agreement: version={cfg['version']!r}; expected v1 or v2")
    if cfg["version"] == "v2":
        raise SystemExit(
            "agreement: version=v2 (EPDMS) is not available yet: PDMScorer has no EPDMS terms; "
            "use version=v1 with the NAVSIM v1.1 devkit (docs/metrics.md)"
        )
    if cfg["ep_reference"] not in ("expert", "scored"):
        raise SystemExit(f"agreement: ep_reference={cfg['ep_reference']!r}; expected expert or scored")
    return cfg


def run(cfg: dict, progress: bool = True) -> dict:
    """Score ``cfg['tokens']`` tokens with both scorers and write the report into ``cfg['out']``."""
    from lady.navsim import require_devkit

    require_devkit("v1.1" if cfg["version"] == "v1" else "v2")
    from lady.data.schema import SCENARIO_FAMILIES
    from lady.metrics.pdm import PDMScorer
    from lady.synth.generate import plan_jobs

    out = Path(cfg["out"])
    out.mkdir(parents=True, exist_ok=True)
    trackers = [t for t in str(cfg["tracker"]).split(",") if t]
    n_tokens, frames = cfg["tokens"], cfg["frames"]
    n_logs = max(math.ceil(n_tokens / frames), 1)
    n_logs = max(n_logs, min(len(SCENARIO_FAMILIES), n_tokens))  # every family, when there are tokens for it
    per_log = math.ceil(n_tokens / n_logs)
    jobs = plan_jobs(cfg["seed"], n_logs, frames)
    anchors = default_anchors() if cfg["anchors"] is None else np.load(cfg["anchors"]).astype(np.float64)
    if anchors.ndim != 3 or anchors.shape[1:] != (8, 3):
        raise SystemExit(f"agreement: anchors={cfg['anchors']} has shape {anchors.shape}; expected (K, 8, 3)")
    if cfg["inputs"] is not None:  # re-score the candidates and official scores of an earlier run
        saved = torch.load(cfg["inputs"], weights_only=True)  # tensors, lists and strings only
        records, meta = saved["records"], saved["meta"]
        cands = list(saved["candidates"].numpy())
        off_scores = {k: list(v.numpy()) for k, v in saved["official"].items()}
        t_official, t_build, done = saved["t_official"], saved["t_build"], saved["tokens"]
    else:
        collected = _collect(cfg, jobs, per_log, anchors, progress)
        records, cands, meta, off_scores, t_official, t_build, done = collected
        saved = {
            "records": records,
            "candidates": torch.from_numpy(np.stack(cands)),
            "meta": meta,
            "official": {k: torch.from_numpy(np.stack(v)) for k, v in off_scores.items()},
            "t_official": t_official,
            "t_build": t_build,
            "tokens": done,
        }
        torch.save(saved, out / "inputs.pt")  # re-score with inputs=<out>/inputs.pt
    # ours: every token's candidates in one batched call per tracker (the first is the report's main one)
    batch = {k: torch.stack([r[k] for r in records]) for k in records[0]}
    traj = torch.from_numpy(np.stack(cands)).float()
    reference = traj[:, 0] if cfg["ep_reference"] == "scored" else None  # the expert, in PDM-Closed's place
    offl = {k: np.concatenate(off_scores[k]) for k in KEYS}
    n_cand = len(meta)
    by_tracker, ours_main = {}, None
    for tracker in trackers:
        scorer = PDMScorer(tracker=tracker)
        scorer(traj[:1], {k: v[:1] for k, v in batch.items()}, None if reference is None else reference[:1])
        t0 = time.perf_counter()
        ours_t = scorer(traj, batch, reference=reference)
        t_ours = time.perf_counter() - t0
        ours = {k: ours_t[k].reshape(-1).numpy().astype(np.float64) for k in KEYS}
        by_tracker[tracker] = {
            "ours_candidates_per_s": n_cand / max(t_ours, 1e-9),
            "scores": agreement_stats(ours, offl, meta, cfg["worst"]),
            "per_family": per_family(ours, offl, meta),
        }
        ours_main = ours if ours_main is None else ours_main
    main_t = by_tracker[trackers[0]]
    report = {
        "command": "python -m lady.metrics.agreement "
        + " ".join(f"{k}={v}" for k, v in cfg.items() if v is not None),
        "version": cfg["version"],
        "tracker": trackers[0],
        "ep_reference": cfg["ep_reference"],
        "tokens": done,
        "candidates": n_cand,
        "candidates_per_token": n_cand // max(done, 1),
        "families": sorted({m["family"] for m in meta}),
        "rates": {
            "ours_candidates_per_s": main_t["ours_candidates_per_s"],
            "official_candidates_per_s": n_cand / max(t_official, 1e-9),
            "scene_build_s_per_token": t_build / max(done, 1),
        },
        "scores": main_t["scores"],
        "per_family": main_t["per_family"],
        "other_trackers": {t: v for t, v in by_tracker.items() if t != trackers[0]},
    }
    ours = ours_main
    _write(out, report, ours, offl, meta)
    return report


def _collect(cfg: dict, jobs: list, per_log: int, anchors: np.ndarray, progress: bool = True) -> tuple:
    """Build the tokens' scenes and records, and score their candidates with the official scorer."""
    from lady.navsim.scene import STEPS_PER_FRAME, build_scene, record_log
    from lady.navsim.score import OfficialScorer
    from lady.synth.render import Renderer
    from lady.synth.targets import Recording, metric_record

    n_tokens = cfg["tokens"]
    renderer = Renderer.get(cfg["profile"])
    official = OfficialScorer()
    cands, records, meta, off_scores = [], [], [], {k: [] for k in KEYS}
    t_official = t_build = 0.0
    done = 0
    for job in jobs:
        if done >= n_tokens:
            break
        t0 = time.perf_counter()
        log = record_log(job)
        snaps = log.snaps
        recording = Recording(snaps)
        t_build += time.perf_counter() - t0
        # frames spread over the log
        picks = np.unique(np.linspace(0, job.frames - 1, min(per_log, job.frames, n_tokens - done)).round())
        for frame in picks.astype(int):
            t0 = time.perf_counter()
            scene = build_scene(log, int(frame))
            cache = scene.metric_cache()
            k = int(frame) * STEPS_PER_FRAME
            record = metric_record(snaps, k, renderer, log.world, recording)
            t_build += time.perf_counter() - t0
            c, names = candidates(scene.expert_poses, float(snaps[k].ego_dynamics[0]), anchors)
            t0 = time.perf_counter()
            s = official(cache, c)
            t_official += time.perf_counter() - t0
            for key in KEYS:
                off_scores[key].append(s[key])
            cands.append(c)
            records.append(record)
            meta += [{"token": scene.token, "family": scene.family, "candidate": n} for n in names]
            done += 1
            if progress:
                print(f"\r{done}/{n_tokens} tokens", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return records, cands, meta, off_scores, t_official, t_build, done


def _write(out: Path, report: dict, ours: dict, official: dict, meta: list[dict]) -> None:
    from lady.data.cache import atomic_write_json

    atomic_write_json(out / "agreement.json", report)
    np.savez_compressed(
        out / "scores.npz",
        **{f"ours_{k}": v for k, v in ours.items()},
        **{f"official_{k}": v for k, v in official.items()},
        token=np.array([m["token"] for m in meta]),
        candidate=np.array([m["candidate"] for m in meta]),
        family=np.array([m["family"] for m in meta]),
    )
    lines = [
        f"# Scorer agreement: LADY (tracker={report['tracker']}, EP vs {report['ep_reference']}) vs "
        f"NAVSIM {report['version']}",
        "",
        f"`{report['command']}`",
        "",
        f"{report['tokens']} tokens, {report['candidates']} candidates ({report['candidates_per_token']} per "
        f"token), families: {', '.join(report['families'])}.",
        "",
        "| score | exact rate | MAE | Spearman | mean ours | mean official |",
        "|---|---|---|---|---|---|",
    ]
    for k, s in report["scores"].items():
        sp = "n/a" if s["spearman"] is None else f"{s['spearman']:.3f}"
        tol = "" if k in DISCRETE else " (±0.05)"
        lines.append(
            f"| {k}{tol} | {s['exact_rate']:.4f} | {s['mae']:.4f} | {sp} | {s['mean_ours']:.4f} | "
            f"{s['mean_official']:.4f} |"
        )
    for t, other in report.get("other_trackers", {}).items():
        lines += ["", f"tracker={t} ({other['ours_candidates_per_s']:.0f} candidates/s):", ""]
        lines += ["| score | exact rate | MAE | Spearman |", "|---|---|---|---|"]
        for k, sc in other["scores"].items():
            sp = "n/a" if sc["spearman"] is None else f"{sc['spearman']:.3f}"
            lines.append(f"| {k} | {sc['exact_rate']:.4f} | {sc['mae']:.4f} | {sp} |")
    r = report["rates"]
    lines += [
        "",
        f"Candidates/s: ours {r['ours_candidates_per_s']:.0f}, official {r['official_candidates_per_s']:.1f} "
        f"(scene building {r['scene_build_s_per_token']:.2f} s/token, not counted).",
        "",
        "## Per family (exact rates)",
        "",
        "| family | candidates | " + " | ".join(KEYS) + " |",
        "|---|---|" + "---|" * len(KEYS),
    ]
    for f, row in report["per_family"].items():
        lines.append(f"| {f} | {row['candidates']} | " + " | ".join(f"{row[k]:.3f}" for k in KEYS) + " |")
    lines += ["", "## Worst PDMS disagreements", "", "| token | family | candidate | ours | official |"]
    lines.append("|---|---|---|---|---|")
    for w in report["scores"]["pdms"]["worst"][:10]:
        lines.append(
            f"| {w['token']} | {w['family']} | {w['candidate']} | {w['ours']:.3f} | {w['official']:.3f} |"
        )
    (out / "agreement.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 5))
        ax.scatter(official["pdms"], ours["pdms"], s=6, alpha=0.4)
        ax.plot([0, 1], [0, 1], "k--", lw=0.8)
        ax.set_xlabel(f"official PDMS (NAVSIM {report['version']})")
        ax.set_ylabel(f"LADY PDMS (tracker={report['tracker']})")
        ax.set_title(f"{report['candidates']} candidates, {report['tokens']} tokens")
        fig.tight_layout()
        fig.savefig(out / "agreement.png", dpi=120)
        plt.close(fig)
    except ImportError:
        pass


def main(argv: list[str] | None = None) -> None:
    cfg = _parse(sys.argv[1:] if argv is None else argv)
    report = run(cfg)
    print((Path(cfg["out"]) / "agreement.md").read_text())
    print(json.dumps(report["rates"]))


if __name__ == "__main__":
    main()
