"""Metric caches out and back: synthetic -> metric_cache.pkl (the devkit's classes) -> lady.navsim.records ->
lady_metric.gz, scored like the directly written record; NAVSIM's pdm_score on the exported files, also
for LadyAgent's plans."""

from __future__ import annotations

import csv
import shutil

import numpy as np
import pytest
import torch

from lady.data.cache import load_token
from lady.data.index import read_index
from lady.data.schema import FEATURE_BUILDER, METRIC_BUILDER, TARGET_BUILDER

pytestmark = [pytest.mark.navsim, pytest.mark.slow]

LOGS = 2  # 16 tokens: the first two logs of the tiny cache (the second has cars that appear later)


@pytest.fixture(scope="module")
def round_trip(tiny_cache, tmp_path_factory):
    from lady.navsim import devkit_version

    if devkit_version() is None:
        pytest.skip("the NAVSIM devkit is not importable (docs/navsim.md)")
    from lady.navsim.metric_cache import export_metric_caches
    from lady.navsim.records import write_records

    tmp = tmp_path_factory.mktemp("round_trip")
    logs = sorted(read_index(tiny_cache).logs)[:LOGS]
    files = export_metric_caches(tiny_cache, tmp / "metric_cache", logs=logs, progress=False)
    back = tmp / "cache"
    shutil.copytree(tiny_cache, back)
    for f in back.glob(f"*/*/{METRIC_BUILDER}.gz"):
        f.unlink()
    report = write_records(tmp / "metric_cache", back, progress=False)
    return tmp / "metric_cache", back, logs, files, report


def _candidates(expert: torch.Tensor) -> torch.Tensor:
    """(10, 8, 3): the expert, lateral offsets of +-0.5 / 1.5 m, speed x 0.5 / 0.8 / 1.2 / 1.5, a brake."""
    out = [expert]
    ramp = torch.linspace(0.125, 1.0, 8)
    for dy in (-1.5, -0.5, 0.5, 1.5):
        c = expert.clone()
        c[:, 1] += dy * ramp
        out.append(c)
    for s in (0.5, 0.8, 1.2, 1.5):
        c = expert.clone()
        c[:, :2] *= s
        out.append(c)
    c = expert.clone()
    c[:, :2] *= torch.linspace(0.9, 0.3, 8)[:, None]
    out.append(c)
    return torch.stack(out)


def test_export_layout_is_navsims(round_trip, tiny_cache):
    root, _, logs, files, report = round_trip
    index = read_index(tiny_cache)
    tokens = {t for lg in logs for t in index.logs[lg].tokens}
    assert len(files) == len(tokens) == 16
    for f in files:
        log, scenario_type, token, name = f.relative_to(root).parts
        assert log in logs and token in tokens and name == "metric_cache.pkl"
        assert scenario_type in {index.logs[log].scenario_of(index.logs[log].tokens.index(token))}
    (csv_file,) = (root / "metadata").glob("*.csv")
    with open(csv_file, newline="") as fh:
        assert sorted(r["file_name"] for r in csv.DictReader(fh)) == sorted(str(f.resolve()) for f in files)
    assert report.written == 16 and len(report.missing) == index.num_tokens - 16


def test_round_trip_scores_like_the_direct_record(round_trip, tiny_cache):
    """Same sub-scores on >= 99 % of candidates once the round trip's record keeps the tracks present at
    t = 0, as the direct record does; with all tracks (NAVSIM's observation also holds objects that
    appear later) only candidates meeting such a late track may differ."""
    from lady.metrics import PDMScorer

    _, back, logs, _, _ = round_trip
    index = read_index(tiny_cache)
    scorer = PDMScorer(tracker="none")
    same = {k: [] for k in ("nc", "dac", "ttc", "c", "ep")}
    late_only = []
    for lg in logs:
        for tok in index.logs[lg].tokens:
            direct = load_token(tiny_cache, lg, tok, (METRIC_BUILDER, TARGET_BUILDER))
            trip = load_token(back, lg, tok, (METRIC_BUILDER,))
            cands = _candidates(direct["trajectory"].float())[None]
            # the devkit's observation horizon (v1.1: 4.9 s, v2: 4 s) bounds the round trip's tracks;
            # the direct record is compared over the same horizon
            covered = int(trip["objects_valid"].any(0).nonzero().max()) + 1
            direct = dict(direct, objects_valid=direct["objects_valid"].clone())
            direct["objects_valid"][:, covered:] = False
            d = scorer(cands, {k: direct[k][None] for k in trip})
            full = scorer(cands, {k: v[None] for k, v in trip.items()})
            now = dict(trip)
            now["objects_valid"] = trip["objects_valid"] & trip["objects_valid"][:, :1]
            r = scorer(cands, {k: v[None] for k, v in now.items()})
            for k in ("nc", "dac", "ttc", "c"):
                same[k].append(d[k][0] == r[k][0])
            same["ep"].append((d["ep"][0] - r["ep"][0]).abs() <= 0.05)
            has_late = (trip["objects_valid"].any(1) & ~trip["objects_valid"][:, 0]).any()
            late_only.append((full["nc"][0] == r["nc"][0]) | has_late)
    rates = {k: torch.cat(v).float().mean().item() for k, v in same.items()}
    assert all(rate >= 0.99 for rate in rates.values()), rates
    assert torch.cat(late_only).all()  # NC differs only in tokens with a track that appears later
    # the tracks present now agree with the direct record box for box at t = 0
    lg = logs[0]
    tok = index.logs[lg].tokens[3]
    direct = load_token(tiny_cache, lg, tok, (METRIC_BUILDER,))
    trip = load_token(back, lg, tok, (METRIC_BUILDER,))
    # (as sets: tracks at equal distance may take their slots in another order)
    want = direct["objects"][direct["objects_valid"][:, 0], 0]  # (n, 5)
    got = trip["objects"][trip["objects_valid"][:, 0], 0]
    gap = (want[:, None, :2] - got[None, :, :2]).norm(dim=-1).min(1).values  # (n,)
    assert len(want) > 0 and gap.max() < 1e-3
    torch.testing.assert_close(trip["centerline"], direct["centerline"], atol=0.01, rtol=0)
    assert (trip["drivable_area"] != direct["drivable_area"]).float().mean() < 0.03


def test_official_pdm_score_runs_on_the_exported_files(round_trip, navsim_v1):
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from lady.navsim.records import load_metric_cache

    root, back, _, files, _ = round_trip
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    scores = []
    for f in files[:4]:
        mc = load_metric_cache(f, root)
        token = f.parent.name
        expert = load_token(back, f.parts[-4], token, (TARGET_BUILDER,))["trajectory"].numpy()
        res = pdm_score(
            mc, Trajectory(expert.astype(np.float32)), sampling, PDMSimulator(sampling), PDMScorer(sampling)
        )
        scores.append(res.score)
    assert all(0.0 <= s <= 1.0 for s in scores) and np.mean(scores) > 0.8, scores


def test_lady_agent_scores_through_pdm_score(round_trip, navsim_v1):
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from lady.model import build_lady
    from lady.navsim import LadyAgent
    from lady.navsim.agent_input import agent_input_from_features
    from lady.navsim.records import load_metric_cache

    root, back, logs, files, _ = round_trip
    torch.manual_seed(0)
    agent = LadyAgent(net=build_lady("tiny", anchors=8, history_frames=4))
    agent.initialize()
    entry = read_index(back).logs[logs[0]]
    token = entry.tokens[5]
    frames = [load_token(back, logs[0], t, (FEATURE_BUILDER,)) for t in entry.tokens[2:6]]
    trajectory = agent.compute_trajectory(agent_input_from_features(frames))
    (f,) = [f for f in files if f.parent.name == token]
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    res = pdm_score(
        load_metric_cache(f, root), trajectory, sampling, PDMSimulator(sampling), PDMScorer(sampling)
    )
    assert 0.0 <= res.score <= 1.0 and res.no_at_fault_collisions in (0.0, 0.5, 1.0)
