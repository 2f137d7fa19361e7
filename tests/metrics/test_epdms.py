"""EPDMS pieces (lady.metrics.epdms): lane keeping, the human filter and the aggregation; lane keeping
against the NAVSIM v2 devkit's own term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lady.data.schema import CENTERLINE_POINTS, CENTERLINE_START_M, CENTERLINE_STEP_M
from lady.metrics.epdms import epdms, extended_comfort, human_filter, lane_keeping
from lady.metrics.geometry import project_to_centerline


def _runs(*pieces: tuple[float, int]) -> torch.Tensor:
    """(1, 1, T) lateral offsets from (value, count) pieces."""
    return torch.cat([torch.full((n,), v) for v, n in pieces])[None, None]


def test_lane_keeping_fails_after_two_seconds_off_the_centerline():
    assert lane_keeping(_runs((0.0, 10), (0.6, 19), (0.0, 12))).item() == 1.0  # 1.9 s off
    assert lane_keeping(_runs((0.0, 10), (-0.6, 20), (0.0, 11))).item() == 0.0  # 2.0 s off (either side)
    assert lane_keeping(_runs((0.6, 15), (0.2, 1), (0.6, 15), (0.0, 10))).item() == 1.0  # a break resets
    assert lane_keeping(_runs((0.5, 41))).item() == 1.0  # the limit itself is inside
    # states in an intersection neither count nor break the run
    lateral = _runs((0.6, 12), (0.0, 5), (0.6, 8), (0.0, 16))
    inside = torch.zeros_like(lateral, dtype=torch.bool)
    inside[..., 12:17] = True
    assert lane_keeping(lateral).item() == 1.0 and lane_keeping(lateral, inside).item() == 0.0


def test_human_filter_and_aggregation():
    ones = torch.ones(2, 3)
    terms = {k: ones.clone() for k in ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")}
    terms["ttc"][0, 1] = 0.0
    terms["ep"] = torch.tensor([[1.0, 0.5, 0.25], [1.0, 1.0, 1.0]])
    terms["tlc"][1, 2] = 0.0
    got = epdms(terms)
    want = torch.tensor([[1.0, (5 * 0.5 + 0 + 2 + 2) / 14, (5 * 0.25 + 5 + 4) / 14], [1.0, 1.0, 0.0]])
    torch.testing.assert_close(got, want)
    with_ec = {**terms, "ec": torch.tensor([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])}
    assert epdms(with_ec)[0, 0].item() == pytest.approx(14 / 16)
    # the human drive fails TTC in sample 0 and TLC in sample 1: those terms pass for every candidate there
    human = {"ttc": torch.tensor([0.0, 1.0]), "tlc": torch.tensor([1.0, 0.0])}
    filtered = human_filter(terms, human)
    assert filtered["ttc"][0].tolist() == [1.0, 1.0, 1.0] and filtered["tlc"][1].tolist() == [1.0, 1.0, 1.0]
    assert torch.equal(filtered["ep"], terms["ep"]) and torch.equal(
        terms["ttc"][0], torch.tensor([1.0, 0, 1])
    )
    with pytest.raises(KeyError, match="lk"):
        epdms({k: v for k, v in terms.items() if k != "lk"})


@pytest.mark.navsim
def test_lane_keeping_equals_the_v2_devkits_term(navsim_v2):
    """Box centres weaving around a curved route centerline, some through an intersection square: our LK
    from the record's 1 m centerline equals the devkit's ``_calculate_lane_keeping`` on the same states."""
    import shapely
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import WeightedMetricIndex
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_path import PDMPath
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    radius = 120.0  # a left curve of the route: centre line (R sin(s/R), R (1 - cos(s/R)))

    def on_curve(s, d):
        h = s / radius
        return np.stack([np.sin(h) * (radius - d), radius - np.cos(h) * (radius - d)], -1), h

    g = np.random.default_rng(0)
    m, t = 40, 41
    times = np.arange(t) * 0.1
    s = 5.0 + g.uniform(2, 14, (m, 1)) * times  # arc positions (M, T)
    # lateral offsets: piecewise constant levels away from the 0.5 m limit, switching at random steps
    levels = g.choice([-1.2, -0.7, -0.3, 0.0, 0.3, 0.7, 1.2], (m, 4))
    switch = np.sort(g.integers(0, t, (m, 3)), axis=1)
    d = levels[np.arange(m)[:, None], (np.arange(t)[None, :, None] >= switch[:, None, :]).sum(-1)]
    xy, _ = on_curve(s, d)  # (M, T, 2)
    # the record's centerline: 1 m steps from s = -10 m; the devkit's path over the same arc
    cs = CENTERLINE_START_M + CENTERLINE_STEP_M * np.arange(CENTERLINE_POINTS)
    cxy, ch = on_curve(cs, np.zeros_like(cs))
    centerline = torch.tensor(np.concatenate([cxy, ch[:, None]], -1), dtype=torch.float32)
    square = shapely.Polygon([(30, -5), (42, -5), (42, 15), (30, 15)])  # straddles the route at x 30-42
    sc = PDMScorer(TrajectorySampling(num_poses=40, interval_length=0.1))
    sc._num_proposals = m
    sc._ego_coords = np.repeat(xy[:, :, None], 5, axis=2)  # only the CENTER point is read
    sc._centerline = PDMPath([StateSE2(float(x), float(y), float(h)) for (x, y), h in zip(cxy, ch)])
    sc._drivable_area_map = PDMDrivableMap(["1"], [SemanticMapLayer.INTERSECTION], np.array([square]))
    sc._weighted_metrics = np.zeros((len(WeightedMetricIndex), m))
    sc._calculate_lane_keeping()
    official = sc._weighted_metrics[WeightedMetricIndex.LANE_KEEPING]

    centers = torch.tensor(xy, dtype=torch.float32)[None]  # (1, M, T, 2)
    _, lateral = project_to_centerline(centers, centerline[None], CENTERLINE_START_M, CENTERLINE_STEP_M)
    inside = torch.from_numpy(shapely.contains_xy(square, xy[..., 0], xy[..., 1]))[None]
    ours = lane_keeping(lateral, inside)[0].numpy()
    assert 5 < official.sum() < m - 5  # both outcomes occur
    assert inside.any() and np.array_equal(ours, official)
    assert not np.array_equal(lane_keeping(lateral)[0].numpy(), official)  # the intersection rule matters


def test_extended_comfort_compares_the_shared_time_of_two_plans():
    t = torch.arange(41) * 0.1
    accel = (1.0 + 0.3 * torch.sin(t))[None, None].repeat(1, 3, 1)  # (1, 3, 41)
    heading = (0.05 * t)[None, None].repeat(1, 3, 1)
    # the previous plan, 0.5 s earlier: the same drive shifted by 5 states
    t_prev = torch.arange(-5, 36) * 0.1
    prev_accel, prev_heading = 1.0 + 0.3 * torch.sin(t_prev)[None], 0.05 * t_prev[None]  # (1, 41)
    accel[0, 1] += 1.0  # a step of 1 m/s^2: RMS 1.0 > 0.7
    heading[0, 2] += 0.15 * torch.sin(3 * t)  # weaving: yaw rate differs by up to 0.45 rad/s
    got = extended_comfort(accel, heading, prev_accel, prev_heading)
    assert got.tolist() == [[1.0, 0.0, 0.0]]
    # one previous plan per candidate works the same
    again = extended_comfort(
        accel, heading, prev_accel[:, None].expand(1, 3, 41), prev_heading[:, None].expand(1, 3, 41)
    )
    assert torch.equal(again, got)


@pytest.mark.navsim
def test_extended_comfort_equals_the_v2_devkits_two_frame_comfort(navsim_v2):
    """Random smooth plan pairs: ours equals ``ego_is_two_frame_extended_comfort`` on the devkit's overlap
    (the current plan's first 36 states against the previous plan's last 36)."""
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_comfort_metrics import (
        ego_is_two_frame_extended_comfort,
    )
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import StateIndex

    g = np.random.default_rng(1)
    n, t = 200, 41
    times = np.arange(t) * 0.1
    base_a = g.uniform(-2, 2, (n, 1)) + g.uniform(0, 1, (n, 1)) * np.sin(g.uniform(0.5, 3, (n, 1)) * times)
    base_h = g.uniform(-3, 3, (n, 1)) + g.uniform(-0.3, 0.3, (n, 1)) * times
    scale = g.choice([0.01, 0.05, 0.2, 1.0], (n, 1))  # how far the two frames' plans differ
    states = np.zeros((2, n, t, StateIndex.size()))
    for i in range(2):  # i = 0 the previous plan, 1 the current one; the same drive 5 states apart
        shift = times + 0.5 * i
        a = base_a + scale * g.normal(size=(n, 1)) * np.sin(2 * shift) * i
        h = base_h + 0.05 * i + scale * 0.3 * g.normal(size=(n, 1)) * np.sin(1.5 * shift) * i
        states[i, ..., StateIndex.ACCELERATION_X] = a * 0.8
        states[i, ..., StateIndex.ACCELERATION_Y] = a * 0.6
        states[i, ..., StateIndex.HEADING] = np.angle(np.exp(1j * h))  # wrapped
    prev, cur = states
    official = ego_is_two_frame_extended_comfort(cur[:, :-5], prev[:, 5:], np.arange(36) * 0.1)
    mag = torch.from_numpy(
        np.hypot(states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y])
    )
    heading = torch.from_numpy(states[..., StateIndex.HEADING])
    ours = extended_comfort(mag[1][None], heading[1][None], mag[0][None], heading[0][None])[0].numpy()
    assert 20 < official.sum() < n - 20  # both outcomes occur
    np.testing.assert_array_equal(ours.astype(bool), official)


@pytest.mark.navsim
def test_history_comfort_equals_the_v2_devkits_comfort_on_the_padded_states(navsim_v2):
    """v2's comfort (accelerations shifted to the box centre) on 15 past states + 41 plan states: ours
    equals ``ego_is_comfortable(...).all(-1)`` of the v2 devkit, per check and overall."""
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_comfort_metrics import ego_is_comfortable
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import StateIndex

    from lady.metrics.epdms import comfort_checks_v2, history_comfort

    g = np.random.default_rng(2)
    n, tp, t = 300, 15, 41
    times = np.arange(tp + t) * 0.1
    amp = g.choice([0.3, 1.0, 2.5], (n, 1))  # from comfortable to not
    w = g.uniform(0.5, 4.0, (n, 1))
    states = np.zeros((n, tp + t, StateIndex.size()))
    states[..., StateIndex.ACCELERATION_X] = g.uniform(-2, 1, (n, 1)) + amp * np.sin(w * times)
    states[..., StateIndex.ACCELERATION_Y] = 0.5 * amp * np.cos(w * times)
    yaw_rate = g.uniform(-0.3, 0.3, (n, 1)) + 0.3 * amp * np.sin(0.7 * w * times)
    states[..., StateIndex.ANGULAR_VELOCITY] = yaw_rate
    states[..., StateIndex.ANGULAR_ACCELERATION] = 0.3 * amp * 0.7 * w * np.cos(0.7 * w * times)
    states[..., StateIndex.HEADING] = np.angle(
        np.exp(1j * (g.uniform(-3, 3, (n, 1)) + np.cumsum(yaw_rate, 1) * 0.1))
    )
    official = ego_is_comfortable(states, times)  # (n, 6)
    sig = {
        "a_lon": states[..., StateIndex.ACCELERATION_X],
        "a_lat": states[..., StateIndex.ACCELERATION_Y],
        "heading": states[..., StateIndex.HEADING],
        "yaw_rate": states[..., StateIndex.ANGULAR_VELOCITY],
        "yaw_accel": states[..., StateIndex.ANGULAR_ACCELERATION],
    }
    sig = {k: torch.from_numpy(v) for k, v in sig.items()}
    checks = comfort_checks_v2(*(sig[k] for k in ("a_lon", "a_lat", "heading", "yaw_rate", "yaw_accel")))
    np.testing.assert_array_equal(checks.numpy(), official)
    assert 20 < official.all(-1).sum() < n - 20 and not official[:, 0].all()  # both outcomes, lon included
    # HC: the same states split into the past (one per sample) and one candidate each
    past = {k: v[:, :tp] for k, v in sig.items()}
    current = {k: v[:, None, tp:] for k, v in sig.items()}
    np.testing.assert_array_equal(history_comfort(past, current)[:, 0].numpy().astype(bool), official.all(-1))
