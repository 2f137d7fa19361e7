"""The one walker of the state tree (``torch.utils._pytree`` underneath)."""

import dataclasses
from typing import NamedTuple

import torch

from lady.mixers import GLAState
from lady.mixers.state import map_state, register_state, state_tensors, zip_state


class Pair(NamedTuple):
    a: torch.Tensor
    b: torch.Tensor


def _tree():
    s = GLAState(torch.ones(2, 1, 2, 2), torch.zeros(2, 0, 4), torch.zeros(2, 0, 4), torch.zeros(2, 0, 4))
    return {"layers": [s, None], "pair": Pair(torch.full((2, 3), 2.0), torch.arange(2)), "frames": 5}


def test_map_reaches_every_tensor_and_keeps_other_leaves():
    out = map_state(lambda t: t + 1, _tree())
    assert isinstance(out["layers"][0], GLAState) and out["layers"][0].recurrent.eq(2).all()
    assert out["layers"][1] is None and out["frames"] == 5
    assert isinstance(out["pair"], Pair) and out["pair"].b.tolist() == [1, 2]
    assert len(state_tensors(_tree())) == 6


def test_zip_pairs_tensors_and_keeps_a_none_of_the_first_state():
    a, b = _tree(), _tree()
    b["layers"][1] = GLAState(*(torch.ones(2, 1) for _ in range(4)))  # a has None there
    out = zip_state(lambda x, y: x - y, a, b)
    assert out["layers"][0].recurrent.eq(0).all() and out["layers"][1] is None


def test_any_dataclass_is_walked_into():
    @dataclasses.dataclass
    class Loose:
        x: torch.Tensor
        n: int

    out = map_state(lambda t: t * 3, [Loose(torch.ones(1), 2)])
    assert isinstance(out[0], Loose) and out[0].x.item() == 3 and out[0].n == 2
    assert zip_state(lambda a, b: a + b, out[0], Loose(torch.ones(1), 5)).x.item() == 4
    Registered = register_state(dataclasses.make_dataclass("Registered", [("x", torch.Tensor)]))
    assert state_tensors(Registered(torch.ones(2)))[0].shape == (2,)
