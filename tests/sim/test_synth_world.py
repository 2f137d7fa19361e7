import numpy as np
import pytest

from lady.sim.controller import Control
from lady.sim.synth_world import RouteSpec, SynthSimWorld, route_specs


def test_route_specs_cycle_families_with_fixed_seeds():
    specs = route_specs(4, 100, ["merging", "give_way"], families_per_route=2)
    assert [s.seed for s in specs] == [100, 101, 102, 103]
    assert specs[1].families == ("give_way", "merging")
    assert route_specs(4, 100, ["merging", "give_way"], 2) == specs  # deterministic
    with pytest.raises(ValueError, match="sim.families"):
        route_specs(2, 0, ["drifting"])
    with pytest.raises(ValueError, match="sim.routes"):
        route_specs(0, 0, ["merging"])


def test_same_seed_same_route_and_controls_move_the_ego():
    a, b = (
        SynthSimWorld(RouteSpec(0, 7, ("traffic_light",))),
        SynthSimWorld(RouteSpec(0, 7, ("traffic_light",))),
    )
    assert a.tags == ("traffic_light",) and a.route_length_m > 50
    np.testing.assert_array_equal(a.centerline(), b.centerline())
    start = a.ego
    infos = [a.step(Control(accel=1.0, steer=0.0)) for _ in range(20)]
    assert a.ego.speed > start.speed
    assert infos[-1].progress_m > infos[0].progress_m > 0
    assert not any(i.off_road for i in infos)
    boxes = a.boxes()
    assert boxes[0].kind == -1  # the ego first
    frame = a.observe()
    assert frame["camera_feature"].shape == (3, 64, 256) and frame["status_feature"].shape == (8,)
    assert float(frame["status_feature"][4]) == pytest.approx(a.ego.speed, rel=1e-4)
    image, extent = a.background()
    assert image.ndim == 3 and image.shape[2] == 3 and extent[1] > extent[0]
