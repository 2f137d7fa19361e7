"""Fixtures of the reliability probes."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def tiny_net_state() -> dict[str, torch.Tensor]:
    from lady.model import build_lady

    torch.manual_seed(0)
    return {f"net.{k}": v for k, v in build_lady("tiny").state_dict().items()}
