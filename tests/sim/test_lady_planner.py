"""LADY in the loop: history modes and long-run numerical stability (untrained tiny model)."""

import numpy as np
import pytest
import torch

from lady.model import build_lady
from lady.model.state import state_tensors
from lady.sim.lady_planner import LadyPlanner
from lady.sim.synth_world import RouteSpec, SynthSimWorld


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_lady("tiny").eval()  # history_frames = 4


@pytest.fixture(scope="module")
def route_frames():
    """Sensor frames of a synthetic route every 0.5 s while the expert drives."""
    world = SynthSimWorld(RouteSpec(0, 1000, ("merging",)))
    frames = []
    for _ in range(6):
        frames.append(world.observe())
        for _ in range(5):
            world.step(None)
    return frames


def test_modes_follow_the_history_rule(model):
    modes = {f: LadyPlanner(model, f).mode for f in (1, 4, 10, "inf")}
    assert modes == {1: "padded", 4: "padded", 10: "sliding", "inf": "log"}
    assert LadyPlanner(model, "inf").name == "lady/frames=inf"
    with pytest.raises(ValueError, match="history length"):
        LadyPlanner(model, "forever")


def test_three_modes_identical_on_first_frame(model, route_frames):
    planners = {f: LadyPlanner(model, f, seed=3) for f in (1, 10, "inf")}
    plans = {f: [p.plan(fr) for fr in route_frames[:2]] for f, p in planners.items()}
    for f in (10, "inf"):
        np.testing.assert_allclose(plans[f][0], plans[1][0], atol=1e-5, rtol=1e-5)
    # Within its window the sliding mode equals the carried state: both fuse frames 0..1 from init.
    np.testing.assert_allclose(plans[10][1], plans["inf"][1], atol=1e-4, rtol=1e-4)
    for p in planners.values():
        assert all(p.outputs_finite)


def test_carried_state_absorbs_frames_and_reset_forgets(model, route_frames):
    p = LadyPlanner(model, "inf", seed=1)
    first = p.plan(route_frames[0])
    p.plan(route_frames[1])
    warm = model.init_state(1)
    assert p._state.frames == warm.frames + 2
    moved = [(a - b).abs().max() for a, b in zip(state_tensors(p._state.fusion), state_tensors(warm.fusion))]
    assert max(float(m) for m in moved) > 0  # the route's frames entered the state
    p.reset()
    np.testing.assert_allclose(p.plan(route_frames[0]), first, atol=1e-6)


def _long_run(model, route_frames, n: int) -> LadyPlanner:
    p = LadyPlanner(model, "inf")
    rng = np.random.default_rng(0)
    for _ in range(n):  # a long route: the real frames in a random order
        p.plan(route_frames[int(rng.integers(len(route_frames)))])
    return p


def _assert_bounded(p: LadyPlanner) -> None:
    norms = np.asarray(p.state_max_abs)
    assert all(p.outputs_finite)
    assert np.all(np.isfinite(norms))
    third = len(norms) // 3
    # The carried state settles instead of growing with the number of absorbed frames.
    assert norms[-third:].max() <= 1.5 * norms[:third].max() + 1e-3
    assert norms.max() < 1e3


def test_carried_state_stays_bounded_over_a_long_route(model, route_frames):
    _assert_bounded(_long_run(model, route_frames, 9))


@pytest.mark.slow
def test_carried_state_stays_bounded_over_thousands_of_frames(model, route_frames):
    _assert_bounded(_long_run(model, route_frames, 3000))
