"""tracker="lqr" against the official PDMSimulator (LQR tracker + kinematic bicycle) on synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lady.synth.generate import plan_jobs

pytestmark = pytest.mark.navsim


def test_lqr_matches_pdm_simulator(navsim_any):
    """Every candidate family (expert, lateral offsets, speed scalings, hard brakes, anchors) simulated by
    lady.metrics.lqr.lqr_rollout stays within 0.05 m and 0.01 rad (and 0.05 m/s) of the devkit's
    PDMSimulator over the 4 s."""
    from lady.metrics.agreement import candidates, default_anchors
    from lady.metrics.lqr import lqr_rollout
    from lady.navsim.scene import build_scene, record_log
    from lady.navsim.score import OfficialScorer
    from lady.synth.geometry import poses_to_local

    scorer = OfficialScorer()
    for job in plan_jobs(0, 3, 8):
        log = record_log(job)
        for frame in (0, 6):
            scene = build_scene(log, frame)
            snap = log.steps[frame * 5].snap
            c, names = candidates(scene.expert_poses, float(snap.ego_dynamics[0]), default_anchors())
            official = scorer.simulate(scene.metric_cache(), c)[1:]  # (M, 41, 11) world frame
            ours = lqr_rollout(torch.from_numpy(c)[None], torch.from_numpy(snap.ego_dynamics)[None].double())
            local = np.stack([poses_to_local(s[:, :3], snap.ego_pose) for s in official])
            pos = np.hypot(local[..., 0] - ours.x[0].numpy(), local[..., 1] - ours.y[0].numpy())
            head = np.abs(np.angle(np.exp(1j * (local[..., 2] - ours.heading[0].numpy()))))
            speed = np.abs(np.abs(official[..., 3]) - ours.speed[0].numpy())
            assert pos.max() < 0.05, (job.name, frame, names[int(pos.max(1).argmax())], pos.max())
            assert head.max() < 0.01, (job.name, frame, names[int(head.max(1).argmax())], head.max())
            assert speed.max() < 0.05, (job.name, frame, names[int(speed.max(1).argmax())], speed.max())
