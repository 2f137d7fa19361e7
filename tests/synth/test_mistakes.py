"""Mistake logs: the ego drives with mistake episodes and every token's target is the expert's drive from
that token's state, on a fork of the world (DAgger by forking)."""

import json

import numpy as np
import pytest

from lady.data import cache
from lady.data.schema import SCENARIO_FAMILIES, TARGET_BUILDER
from lady.synth.generate import (
    MISTAKE_KINDS,
    STEPS_PER_FRAME,
    LogJob,
    build_world,
    generate,
    plan_jobs,
    simulate,
    simulate_mistakes,
    token_name,
)
from lady.synth.geometry import poses_to_local
from lady.utils.config import recovery_suffix


def test_share_picks_logs_without_changing_the_others():
    plain = plan_jobs(seed=0, logs=200, frames_per_log=30, recovery=0.3)
    mixed = plan_jobs(seed=0, logs=200, frames_per_log=30, recovery=0.3, mistakes=0.3)
    assert [(j.name, j.seed, j.families, j.recovery) for j in plain] == [
        (j.name, j.seed, j.families, j.recovery) for j in mixed
    ]
    assert not any(j.recovery and j.mistakes for j in mixed)  # the other logs' share
    share = np.mean([j.mistakes for j in mixed if not j.recovery])
    assert 0.2 < share < 0.4
    assert {j.families[0] for j in mixed if j.mistakes} == set(SCENARIO_FAMILIES)
    with pytest.raises(ValueError, match="prepare_cache.mistakes"):
        plan_jobs(seed=0, logs=2, frames_per_log=30, mistakes=-0.1)
    assert recovery_suffix("0.3", "mis") == "_mis0.3" and recovery_suffix(0, "mis") == ""


def test_forks_replay_the_expert_exactly():
    """Before the first episode the drive is the expert's and a fork driven by the expert retraces it, so
    the fork is the world's own future (same traffic, same spawns), not an approximation."""
    job = LogJob("t", 5, ("car_following",), 12)
    plain = simulate(build_world(job), job.frames)
    drive, futures, episodes = simulate_mistakes(build_world(job), job.frames, seed=3)
    first = episodes[0][0]
    assert first >= 10
    for i in range(first + 1):
        np.testing.assert_array_equal(drive[i].ego_pose, plain[i].ego_pose)
    for i, snap in enumerate(futures[0]):
        np.testing.assert_array_equal(snap.ego_pose, plain[i + 1].ego_pose)
        np.testing.assert_array_equal(snap.boxes, plain[i + 1].boxes)
    assert len(drive) == (job.frames - 1) * STEPS_PER_FRAME + 1 and len(futures) == job.frames


def test_episodes_and_the_way_back():
    """A stop episode leaves the ego standing on an empty road; the target of a standing token is the
    expert pulling away, and a token of a braking episode shows the braking in its status."""
    job = LogJob("t", 21, ("overtaking",), 30)
    drive, futures, episodes = simulate_mistakes(build_world(job), job.frames, seed=21)
    again = simulate_mistakes(build_world(job), job.frames, seed=21)
    assert episodes == again[2]
    assert {k for _, k in episodes} <= set(MISTAKE_KINDS)
    start = next(s for s, k in episodes if k == "stop")
    standing = [
        f
        for f in range(job.frames)
        if f * STEPS_PER_FRAME > start and drive[f * STEPS_PER_FRAME].ego_dynamics[0] < 0.05
    ]
    assert standing, "the stop episode never brought the ego to a standstill"
    f = standing[0]
    k = f * STEPS_PER_FRAME
    target = poses_to_local(np.stack([futures[f][s].ego_pose for s in range(4, 40, 5)]), drive[k].ego_pose)
    assert target[-1, 0] > 3.0  # the expert pulls away within 4 s ...
    later = poses_to_local(drive[min(k + 40, len(drive) - 1)].ego_pose[None], drive[k].ego_pose)[0]
    assert later[0] < target[-1, 0]  # ... sooner than the recorded drive, which still stands
    braking = [drive[s].ego_dynamics[2] for s in range(start + 1, start + 6)]
    assert max(braking) < -0.5


def test_generated_tokens_take_the_forked_future(tmp_path):
    generate(tmp_path, logs=1, frames_per_log=8, seed=4, mistakes=1.0, progress=False)
    log = next(p for p in tmp_path.iterdir() if p.is_dir())
    man = json.loads((log / "log.json").read_text())
    assert man["mistakes"] is True and not man["recovery"]
    assert json.loads((tmp_path / "meta.json").read_text())["mistakes"] == 1.0
    (job,) = plan_jobs(seed=4, logs=1, frames_per_log=8, mistakes=1.0)
    drive, futures, _ = simulate_mistakes(build_world(job), job.frames, seed=job.seed + 2)
    for f in (0, 5):
        tok = cache.load_token(tmp_path, log.name, token_name(log.name, f), (TARGET_BUILDER,))
        traj = tok["trajectory"].numpy()
        want = poses_to_local(
            np.stack([futures[f][s].ego_pose for s in range(4, 40, 5)]), drive[f * STEPS_PER_FRAME].ego_pose
        )
        np.testing.assert_allclose(traj, want, atol=1e-9)
