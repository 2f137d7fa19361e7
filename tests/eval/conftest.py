"""Fixtures for the evaluation tests: a small random cache and a tiny LADY with non-trivial weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lady.data.datasets import TokenReader
from lady.data.index import read_index
from lady.data.random_cache import write_random_cache
from lady.data.schema import get_profile

# log_000 is exactly as long as the longest finite history of the tests (12); log_002 has a gap.
LOG_LENGTHS = (12, 5, 7)
GAPS = {"log_002": [3]}
TRAIN_FRAMES = 4


@pytest.fixture(scope="session")
def eval_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval_cache") / "cache"
    write_random_cache(root, "tiny", frames_per_log=LOG_LENGTHS, metric=True, gaps=GAPS, seed=3)
    return root


@pytest.fixture(scope="session")
def eval_reader(eval_cache: Path):
    return TokenReader(eval_cache, get_profile("tiny"), has_metric=True), read_index(eval_cache)


def _wake_zero_inits(model: torch.nn.Module) -> torch.nn.Module:
    # Several blocks are zero-initialised and pass nothing between frames at init, which would make
    # history-length comparisons vacuous; trained weights never are.
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            if p.numel() > 1 and not p.any():
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)
    return model


@pytest.fixture(scope="session")
def tiny_lady():
    from lady.model import build_lady

    torch.manual_seed(0)
    return _wake_zero_inits(build_lady("tiny", history_frames=TRAIN_FRAMES)).eval()


class MeanADE:
    """A minimal stand-in metric: mean ADE and frame count, overall and per scenario."""

    def __init__(self):
        self.sum, self.n, self.per = 0.0, 0, {}

    def update(self, outputs, batch):
        ade = (outputs["trajectory"][..., :2] - batch["trajectory"][..., :2]).norm(dim=-1).mean(-1)  # (B,)
        self.sum += float(ade.sum())
        self.n += len(ade)
        for s, a in zip(batch["scenario"], ade.tolist()):
            tot, k = self.per.get(s, (0.0, 0))
            self.per[s] = (tot + a, k + 1)

    def compute(self):
        return {
            "ade": self.sum / self.n,
            "frames": self.n,
            "scenario": {s: {"ade": t / k} for s, (t, k) in self.per.items()},
        }
