"""The NAVSIM path of docs/navsim.md on a synthetic cache exported to NAVSIM's formats: metric caches out ->
lady.navsim.records -> lady.train experiment=navsim_paper (tiny, CPU) validating with PDMS ->
lady.evaluate -> NAVSIM's pdm_score of LadyAgent loaded from the trained checkpoint."""

from __future__ import annotations

import math

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig

from lady.data.cache import load_token
from lady.data.index import read_index
from lady.data.schema import FEATURE_BUILDER, METRIC_BUILDER
from lady.utils.config import CONF_DIR
from tests.conftest import ci_overrides, compose_train

pytestmark = [pytest.mark.navsim, pytest.mark.slow]


def test_navsim_flow_from_export_to_pdm_score(navsim_v1, tmp_path):
    from navsim.evaluate.pdm_score import pdm_score
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    from lady.evaluate import evaluate
    from lady.navsim import LadyAgent
    from lady.navsim.agent_input import agent_input_from_features
    from lady.navsim.metric_cache import main as export_main
    from lady.navsim.records import load_metric_cache
    from lady.navsim.records import main as records_main
    from lady.synth import generate
    from lady.train import train

    # a synthetic cache whose scorer records come only from NAVSIM metric caches
    cache, metric_cache = tmp_path / "cache", tmp_path / "metric_cache"
    generate(cache, logs=3, frames_per_log=8, profile="tiny", seed=0, progress=False)
    for f in cache.glob(f"*/*/{METRIC_BUILDER}.gz"):
        f.unlink()
    assert export_main(["--cache", str(cache), "--out", str(metric_cache)]) == 0
    assert records_main(["--metric-cache", str(metric_cache), "--cache", str(cache)]) == 0
    assert len(list(cache.glob(f"*/*/{METRIC_BUILDER}.gz"))) == 24

    # the paper's recipe with CPU-sized overrides: validates with PDMS, ReduceLROnPlateau on val/pdms
    run = tmp_path / "run"
    overrides = ["experiment=navsim_paper", *ci_overrides(cache, tmp_path / "anchors.npy")] + [
        "data.expected_profile=tiny", "model.net.size=tiny", "trainer.devices=1", "data.split=[0.4,0.3,0.3]",
        "++data.test_split=null",
        "data.history_frames=4", "data.pin_memory=false",
    ]  # fmt: skip
    cfg = compose_train(overrides, run)
    HydraConfig().set_config(cfg)
    metrics, _ = train(cfg)
    GlobalHydra.instance().clear()
    assert 0.0 <= metrics["val/pdms"] <= 1.0 and 0.0 <= metrics["test/pdms"] <= 1.0
    ckpt = run / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()

    # lady.evaluate on the same cache, history lengths 1 and 4
    eval_overrides = [f"ckpt_path={ckpt}", "eval.frames=[1,4]"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        ecfg = compose("eval", overrides=eval_overrides)
    GlobalHydra.instance().clear()
    result = evaluate(ecfg, tmp_path / "eval", eval_overrides)
    assert (tmp_path / "eval" / "metrics.csv").is_file()
    assert result is not None

    # NAVSIM's pdm_score of LadyAgent (checkpoint loaded by initialize) on an exported metric cache
    agent = LadyAgent(checkpoint_path=str(ckpt))
    agent.initialize()
    index = read_index(cache)
    log = sorted(index.logs)[0]
    tokens = index.logs[log].tokens
    frames = [load_token(cache, log, t, (FEATURE_BUILDER,)) for t in tokens[2:6]]
    trajectory = agent.compute_trajectory(agent_input_from_features(frames))
    (mc_path,) = metric_cache.glob(f"{log}/*/{tokens[5]}/metric_cache.pkl")
    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    res = pdm_score(
        load_metric_cache(mc_path, metric_cache),
        trajectory,
        sampling,
        PDMSimulator(sampling),
        PDMScorer(sampling),
    )
    assert 0.0 <= res.score <= 1.0 and not math.isnan(res.score)
