import pytest
import torch

from lady.mixers import MIXERS, build_mixer


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| / max |b|."""
    return ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()


def perturb_(module: torch.nn.Module, scale: float = 0.05, seed: int = 0) -> torch.nn.Module:
    """Add noise to every parameter: several inits are zero (RWKV-7 output and FFN value, LoRA A), which
    would make the streaming tests blind to the parts behind them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return module


SMALL = {"mamba2": {"d_state": 16}}  # keep the SSM state small in tests


def small_block(name: str, d_model: int = 32, n_heads: int = 2, **kw):
    torch.manual_seed(0)
    return perturb_(build_mixer(name, d_model, n_heads, **{**SMALL.get(name, {}), **kw}))


@pytest.fixture(params=sorted(MIXERS))
def mixer_name(request) -> str:
    return request.param
