"""The official NAVSIM v1.1 PDM score of many candidates per metric cache, with the devkit's own code.

``navsim.evaluate.pdm_score.pdm_score`` scores one trajectory per call: it simulates the PDM-Closed
reference and the candidate with ``PDMSimulator`` (LQR tracker, kinematic bicycle) and scores both with
``PDMScorer``; EP is the candidate's raw progress over the larger of the two (after the multiplicative
metrics). Every sub-score but EP is per proposal, so :class:`OfficialScorer` simulates and scores the
reference and all M candidates in one call and then normalises EP pair by pair, exactly as M calls of
``pdm_score`` would (``tests/navsim`` checks the two agree).

    scorer = OfficialScorer()
    scores = scorer(scene.metric_cache(), candidates)   # candidates (M, 8, 3) in the ego frame
    scores["pdms"], scores["nc"], ...                    # (M,) float64 each
"""

from __future__ import annotations

import numpy as np

from lady.navsim import require_devkit

require_devkit()

from navsim.common.dataclasses import Trajectory  # noqa: E402
from navsim.evaluate.pdm_score import get_trajectory_as_array, transform_trajectory  # noqa: E402
from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer  # noqa: E402
from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator  # noqa: E402
from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import (  # noqa: E402
    MultiMetricIndex,
    WeightedMetricIndex,
)
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling  # noqa: E402

PROPOSAL_SAMPLING = TrajectorySampling(num_poses=40, interval_length=0.1)  # run_pdm_score's proposal sampling
CANDIDATE_SAMPLING = TrajectorySampling(num_poses=8, interval_length=0.5)
KEYS = ("nc", "dac", "ttc", "ep", "c", "pdms", "progress")


class OfficialScorer:
    """NAVSIM v1.1's PDMS of candidates (M, P, 3) against a ``MetricCache`` (module docstring)."""

    def __init__(self, candidate_sampling: TrajectorySampling = CANDIDATE_SAMPLING) -> None:
        self.candidate_sampling = candidate_sampling
        self.simulator = PDMSimulator(PROPOSAL_SAMPLING)
        self.scorer = PDMScorer(PROPOSAL_SAMPLING)

    def states(self, cache, candidates: np.ndarray) -> np.ndarray:
        """(1 + M, 41, 11) interpolated states: the reference first, then the candidates."""
        ego = cache.ego_state
        rows = [get_trajectory_as_array(cache.trajectory, PROPOSAL_SAMPLING, ego.time_point)]
        for poses in np.asarray(candidates, dtype=np.float64):
            traj = transform_trajectory(Trajectory(poses, self.candidate_sampling), ego)
            rows.append(get_trajectory_as_array(traj, PROPOSAL_SAMPLING, ego.time_point))
        return np.stack(rows)

    def simulate(self, cache, candidates: np.ndarray) -> np.ndarray:
        """(1 + M, 41, 11) states after the official LQR + bicycle simulation (reference first)."""
        return self.simulator.simulate_proposals(self.states(cache, candidates), cache.ego_state)

    def __call__(self, cache, candidates: np.ndarray) -> dict[str, np.ndarray]:
        simulated = self.simulate(cache, candidates)
        sc = self.scorer
        sc.score_proposals(
            simulated, cache.observation, cache.centerline, cache.route_lane_ids, cache.drivable_area_map
        )
        multi = sc._multi_metrics.prod(axis=0)  # (1 + M,)
        raw = sc._progress_raw * multi
        ref, cand = raw[0], raw[1:]
        best = np.maximum(ref, cand)
        threshold = sc._config.progress_distance_threshold
        ep = np.where(best > threshold, cand / np.maximum(best, 1e-12), (multi[1:] > 0).astype(np.float64))
        weighted = sc._weighted_metrics[:, 1:].copy()
        weighted[WeightedMetricIndex.PROGRESS] = ep
        weights = sc._config.weighted_metrics_array
        pdms = multi[1:] * (weighted * weights[:, None]).sum(axis=0) / weights.sum()
        return {
            "nc": sc._multi_metrics[MultiMetricIndex.NO_COLLISION, 1:].copy(),
            "dac": sc._multi_metrics[MultiMetricIndex.DRIVABLE_AREA, 1:].copy(),
            "ttc": weighted[WeightedMetricIndex.TTC],
            "ep": ep,
            "c": weighted[WeightedMetricIndex.COMFORTABLE].astype(np.float64),
            "pdms": pdms,
            "progress": sc._progress_raw[1:].copy(),
        }


def pdm_score_one(cache, poses: np.ndarray, sampling: TrajectorySampling = CANDIDATE_SAMPLING):
    """``navsim.evaluate.pdm_score.pdm_score`` of one trajectory (the devkit's per-call path)."""
    from navsim.evaluate.pdm_score import pdm_score

    return pdm_score(
        cache,
        Trajectory(np.asarray(poses, dtype=np.float64), sampling),
        PROPOSAL_SAMPLING,
        PDMSimulator(PROPOSAL_SAMPLING),
        PDMScorer(PROPOSAL_SAMPLING),
    )


__all__ = ["KEYS", "OfficialScorer", "PROPOSAL_SAMPLING", "pdm_score_one"]
