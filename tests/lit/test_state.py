from dataclasses import dataclass

import torch

from lady.lit.state import detach_state, map_state, reset_rows, state_batch_size
from lady.mixers.state import register_state


@register_state
@dataclass
class Inner:
    s: torch.Tensor  # (B, H, K, V)
    shift: torch.Tensor  # (B, D)


@register_state
@dataclass
class Outer:
    layers: list
    frames: int


def _state(b=3, fill=1.0, grad=False):
    s = torch.full((b, 2, 4, 4), fill, requires_grad=grad)
    return Outer(layers=[Inner(s=s * 1, shift=torch.full((b, 5), fill)), None], frames=7)


def test_detach_cuts_the_graph_and_keeps_values():
    st = _state(grad=True)
    d = detach_state(st)
    assert not d.layers[0].s.requires_grad and d.layers[0].s.grad_fn is None
    assert torch.equal(d.layers[0].s, st.layers[0].s.detach())
    assert d.frames == 7 and d.layers[1] is None


def test_reset_rows_takes_fresh_rows_where_masked():
    old, fresh = _state(fill=5.0), _state(fill=-1.0)
    out = reset_rows(old, fresh, torch.tensor([True, False, True]))
    assert out.layers[0].s[0].eq(-1).all() and out.layers[0].s[2].eq(-1).all()
    assert out.layers[0].s[1].eq(5).all()
    assert out.layers[0].shift[:, 0].tolist() == [-1.0, 5.0, -1.0]


def test_batch_size_and_map():
    st = _state(b=4)
    assert state_batch_size(st) == 4
    doubled = map_state(lambda t: t * 2, st)
    assert doubled.layers[0].shift.eq(2).all()
    assert state_batch_size(Outer(layers=[], frames=0)) is None
