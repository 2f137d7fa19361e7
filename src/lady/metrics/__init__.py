"""PDM-style scorer (NAVSIM v1.1 PDMS and sub-scores, batched in torch), torchmetrics wrappers and the
floor planners (Contract 5, docs/design.md). See docs/metrics.md."""

from lady.metrics.baselines import ConstantVelocityPlanner, EgoStatusMLP
from lady.metrics.driving import BestOfNMetric, DisplacementMetric, DrivingMetrics, PDMScoreMetric
from lady.metrics.geometry import PACIFICA, VehicleParameters
from lady.metrics.pdm import SCORE_KEYS, PDMScorer

__all__ = [
    "PACIFICA",
    "SCORE_KEYS",
    "BestOfNMetric",
    "ConstantVelocityPlanner",
    "DisplacementMetric",
    "DrivingMetrics",
    "EgoStatusMLP",
    "PDMScoreMetric",
    "PDMScorer",
    "VehicleParameters",
]
