"""Long routes: the expert drives them without incidents, and each is sized to end near the end of its log."""

import json

import numpy as np
import pytest

from lady.synth.generate import LOG_MANIFEST, build_world, generate, plan_jobs
from lady.synth.scenarios import GOAL_AT


def _drive(job) -> dict:
    """Drive a sized route with the expert for its whole log; count incidents and note completion."""
    world = build_world(job, sized=True)
    steps = (job.frames - 1) * 5
    out = {"collisions": [], "red_light": 0, "off_road": 0, "done_step": None, "families": set()}
    for k in range(steps):
        ev = world.step()
        out["collisions"] += [(round(ev.t, 1), ev.family, c.object_id) for c in ev.collisions]
        out["red_light"] += len(ev.red_light)
        out["off_road"] += int(ev.off_road)
        out["families"].add(ev.family)
        if ev.route_completed and out["done_step"] is None:
            out["done_step"] = k + 1
    out["steps"] = steps
    return out


def _check(jobs) -> None:
    for job in jobs:
        r = _drive(job)
        assert not r["collisions"], f"{job.name}: expert collided (t, family, id) {r['collisions']}"
        assert r["red_light"] == 0 and r["off_road"] == 0, (job.name, r)
        # complete within the log, not long before its end
        assert r["done_step"] is not None, f"{job.name}: route not completed in {r['steps']} steps"
        assert 0.75 * r["steps"] <= r["done_step"] <= GOAL_AT * r["steps"] + 1, (job.name, r)
        assert len(r["families"]) >= 2, (job.name, r["families"])


def test_expert_completes_one_minute_routes_safely():
    _check(plan_jobs(seed=21, logs=0, frames_per_log=1, routes=2, frames_per_route=120))


@pytest.mark.slow
def test_expert_completes_four_minute_routes_safely():
    """Six 4-minute routes (the case that used to collide: merging queues, turns into a priority road)."""
    _check(plan_jobs(seed=0, logs=0, frames_per_log=1, routes=6, frames_per_route=480))


def test_route_goal_follows_the_frame_count(tmp_path):
    generate(tmp_path, logs=0, routes=1, frames_per_route=60, seed=4, metric=False, progress=False)
    ((job,),) = [plan_jobs(4, 0, 30, 1, 60)]
    man = json.loads((tmp_path / job.name / LOG_MANIFEST).read_text())
    # the goal recorded from the written drive is the one a sized world (for the closed loop) gets
    world = build_world(job, sized=True)
    assert man["goal_s"] == pytest.approx(world.goal_s, abs=1e-9)
    assert man["route_length_m"] == pytest.approx(world.goal_s - world.plan.ego_start_s, abs=1e-2)
    assert 0.75 * 59 * 0.5 <= man["completed_at_s"] <= GOAL_AT * 59 * 0.5 + 0.1
    # a longer log gets a longer route
    longer = build_world(plan_jobs(4, 0, 30, 1, 120)[0], sized=True)
    assert longer.goal_s - longer.plan.ego_start_s > 1.5 * man["route_length_m"]
    # an unsized world keeps the goal 140 m before the road ends
    plain = build_world(job)
    assert plain.goal_s == pytest.approx(plain.route.length - 140.0)
    assert np.isfinite(man["goal_s"]) and man["goal_s"] < plain.goal_s


@pytest.mark.slow
def test_expert_turns_at_a_busy_priority_junction_safely():
    """Route 3 of seed 3: a left turn off a priority road with a dense cross stream. The expert crept over
    the stop line, stopped yielding there, entered, and the stream (not yielding to an ego in the square)
    hit it."""
    _check(plan_jobs(seed=3, logs=0, frames_per_log=1, routes=4, frames_per_route=480)[3:])
