"""Recovery samples: the ego is put off the expert's path and the recorded future drives it back."""

import numpy as np
import pytest

from lady.data.schema import SCENARIO_FAMILIES
from lady.synth.generate import (
    RECOVERY_LATERAL_M,
    LogJob,
    build_world,
    plan_jobs,
    recovery_steps,
    simulate,
)
from lady.utils.config import recovery_suffix


def test_share_picks_logs_without_changing_the_others():
    plain = plan_jobs(seed=0, logs=200, frames_per_log=30)
    mixed = plan_jobs(seed=0, logs=200, frames_per_log=30, recovery=0.3)
    assert [j.name for j in plain] == [j.name for j in mixed]
    assert [(j.seed, j.families) for j in plain] == [(j.seed, j.families) for j in mixed]
    assert not any(j.recovery for j in plain)
    share = np.mean([j.recovery for j in mixed])
    assert 0.2 < share < 0.4
    assert {j.families[0] for j in mixed if j.recovery} == set(SCENARIO_FAMILIES)
    with pytest.raises(ValueError, match="prepare_cache.recovery"):
        plan_jobs(seed=0, logs=2, frames_per_log=30, recovery=1.5)
    assert recovery_suffix(0.0) == "" and recovery_suffix("0.3") == "_rec0.3"


def _lateral(snap_a, snap_b) -> float:
    """Offset of b's ego from a's, across a's heading (m)."""
    x, y, h = snap_a.ego_pose
    d = snap_b.ego_pose[:2] - np.array([x, y])
    return float(-d[0] * np.sin(h) + d[1] * np.cos(h))


def test_the_ego_is_put_off_its_path_and_the_expert_drives_it_back():
    job = LogJob("t", 5, ("car_following",), 12)
    plain = simulate(build_world(job), job.frames)
    pert = simulate(build_world(job), job.frames, recovery_seed=1)
    steps = recovery_steps(job.frames)
    assert steps[:2] == [15, 45] and all(k % 5 == 0 for k in steps)  # at token times
    k = steps[0]
    for i in range(k):
        np.testing.assert_array_equal(plain[i].ego_pose, pert[i].ego_pose)
    # One step later the ego is off to one side by the drawn amount (plus the step's own motion)...
    off = _lateral(plain[k], pert[k])
    assert RECOVERY_LATERAL_M[0] - 0.05 < abs(off) < RECOVERY_LATERAL_M[1] + 0.05
    # ... and the recorded drive (the target of this token and the next) takes it back within 3 s.
    back = _lateral(plain[k + 29], pert[k + 29])
    assert abs(back) < 0.5 * abs(off)
