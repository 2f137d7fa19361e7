"""The scorer on records written by the synthetic world: the expert must score near the top, and above
the constant-velocity floor (slow: writes a small cache)."""

import gzip
import json
import pickle

import pytest
import torch

from lady.metrics import ConstantVelocityPlanner, PDMScorer


@pytest.mark.slow
def test_expert_beats_constant_velocity_on_synthetic_logs(tmp_path):
    from lady.synth.generate import generate

    generate(tmp_path, logs=7, frames_per_log=12, progress=False)
    index = json.loads((tmp_path / "index.json").read_text())
    records, trajectories, status = [], [], []
    for log, entry in index["logs"].items():
        for token in entry["tokens"]:
            folder = tmp_path / log / token
            with gzip.open(folder / "lady_metric.gz") as f:
                records.append(pickle.load(f))
            with gzip.open(folder / "transfuser_target.gz") as f:
                trajectories.append(pickle.load(f)["trajectory"].float())
            with gzip.open(folder / "transfuser_feature.gz") as f:
                status.append(pickle.load(f)["status_feature"])
    metric = {k: torch.stack([r[k] for r in records]) for k in records[0]}
    expert = PDMScorer(tracker="bicycle")(torch.stack(trajectories)[:, None], metric)
    floor = PDMScorer(tracker="bicycle")(ConstantVelocityPlanner()(torch.stack(status))[:, None], metric)
    assert float(expert["nc"].mean()) == 1.0 and float(expert["dac"].mean()) == 1.0
    assert float(expert["pdms"].mean()) > 0.95
    assert float(expert["pdms"].mean()) > float(floor["pdms"].mean()) + 0.05
