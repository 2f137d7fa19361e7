import math

import pytest
import torch

from lady.metrics.driving import BestOfNMetric, DisplacementMetric, DrivingMetrics, PDMScoreMetric
from lady.metrics.pdm import PDMScorer

TAGS = ("car_following", "merging")


def _data(road):
    recs = [
        road.record(speed=5.0),  # clean
        road.record(speed=10.0, tracks=(road.Track(25.0, 0.0),)),  # a stopped car in the way
        road.record(speed=5.0),
        road.record(speed=10.0, tracks=(road.Track(25.0, 0.0),)),
    ]
    metric = road.collate(recs)
    selected = torch.stack([road.plan(5.0), road.plan(10.0), road.plan(5.0), road.plan(10.0)])
    braking = road.plan(10.0, accel=-4.0)  # stops after 12.5 m, short of the car at 25 m
    candidates = torch.stack([selected, torch.stack([braking] * 4)], dim=1)  # (4, 2, 8, 3)
    target = selected.clone()
    target[:, :, 1] += 1.0  # the logged path runs 1 m to the left
    scenario = ["car_following", "merging", "car_following", "unknown_tag"]
    return selected, candidates, target, metric, scenario


def test_driving_metrics_values_and_groups(road):
    selected, candidates, target, metric, scenario = _data(road)
    m = DrivingMetrics(PDMScorer(), tags=TAGS)
    m.update(selected, candidates, target, metric, scenario)
    out = m.compute()
    assert out["nc"] == pytest.approx(0.5) and out["collision"] == pytest.approx(0.5)
    assert out["pdms"] == pytest.approx(0.5)  # two perfect samples, two crashes
    assert out["bon_pdms"] > out["pdms"]  # braking rescues the crashes
    assert (
        out["ade"] == pytest.approx(1.0)
        and out["fde"] == pytest.approx(1.0)
        and out["l2_2s"] == pytest.approx(1.0)
    )
    assert out["pdms/car_following"] == pytest.approx(1.0)  # samples 0 and 2
    assert out["pdms/merging"] == pytest.approx(0.0)  # sample 1
    assert "pdms/unknown_tag" not in out  # unknown tags count in the overall mean only
    # Without candidates there is no Best-of-N.
    m2 = DrivingMetrics(PDMScorer(), tags=TAGS)
    m2.update(selected, None, target, metric)
    assert math.isnan(m2.compute()["bon_pdms"]) and m2.compute()["pdms"] == pytest.approx(0.5)


@pytest.mark.filterwarnings("ignore:The ``compute`` method")  # by_hand's states are set, not updated
def test_merging_two_metric_states_equals_one_pass(road):
    selected, candidates, target, metric, scenario = _data(road)
    scorer = PDMScorer()
    single = DrivingMetrics(scorer, tags=TAGS)
    single.update(selected, candidates, target, metric, scenario)
    halves = [DrivingMetrics(scorer, tags=TAGS), DrivingMetrics(scorer, tags=TAGS)]
    for part, rows in zip(halves, (slice(0, 1), slice(1, 4))):
        part.update(selected[rows], candidates[rows], target[rows], {k: v[rows] for k, v in metric.items()},
                    scenario[rows])  # fmt: skip
    # What DDP's all-reduce does to the states ("sum"), done by hand, and torchmetrics' own merge.
    by_hand = DrivingMetrics(scorer, tags=TAGS)
    by_hand.sums = halves[0].sums + halves[1].sums
    by_hand.counts = halves[0].counts + halves[1].counts
    merged = halves[0]
    merged.merge_state(halves[1])
    want = single.compute()
    for other in (by_hand.compute(), merged.compute()):
        assert other.keys() == want.keys()
        for k in want:
            assert other[k] == pytest.approx(want[k], nan_ok=True)


def test_state_shapes_are_fixed_by_tags(road):
    m = DrivingMetrics(PDMScorer(), tags=TAGS)
    assert m.sums.shape == (3, len(m.keys)) and m._reductions["sums"] is not None
    selected, candidates, target, metric, _ = _data(road)
    m.update(selected, candidates, target, metric, None)
    assert m.sums.shape == (3, len(m.keys))
    with pytest.raises(ValueError, match="scenario tags"):
        m.update(selected, candidates, target, metric, ["merging"])


def test_single_purpose_metrics_agree_with_driving_metrics(road):
    selected, candidates, target, metric, scenario = _data(road)
    scorer = PDMScorer()
    full = DrivingMetrics(scorer, tags=TAGS)
    full.update(selected, candidates, target, metric, scenario)
    full = full.compute()
    pdm, bon, disp = PDMScoreMetric(scorer, TAGS), BestOfNMetric(scorer, TAGS), DisplacementMetric(TAGS)
    pdm.update(selected, metric, scenario)
    bon.update(candidates, metric, scenario)
    disp.update(selected, target, scenario)
    for part in (pdm.compute(), bon.compute(), disp.compute()):
        for k, v in part.items():
            assert v == pytest.approx(full[k])
