"""Write a synthetic NAVSIM-format cache: short one-family logs and long multi-family routes.

Deterministic by seed (same seed, same loaded tensors), parallel over logs, resumable: a log counts as done
only once all its tokens and its manifest ``<log>/log.json`` are written (atomically, manifest last);
a rerun skips done logs and rewrites partial ones. ``index.json`` and ``meta.json`` come last.
"""

from __future__ import annotations

import copy
import hashlib
import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lady.data import cache, pack, packed
from lady.data.schema import (
    FRAME_INTERVAL_S,
    METRIC_BUILDER,
    REQUIRED_BUILDERS,
    SCENARIO_FAMILIES,
    get_profile,
)
from lady.synth.actors import DT
from lady.synth.render import Renderer
from lady.synth.scenarios import make_route, route_families, short_log_plan
from lady.synth.targets import FUTURE_STEPS, STEPS_PER_FRAME, Recording, token_builders
from lady.synth.world import EgoControl, World, goal_for_frames, size_route
from lady.utils.io import atomic_write_json

LOG_MANIFEST = "log.json"
# Version of what the world writes for a given seed. Bump it whenever a change to the world, the expert,
# the sensors or the targets changes the output: it is recorded in ``meta.json`` and is part of the
# default synthetic cache directory name (``conf/data/synthetic.yaml``), so a cache written by an older
# world is never silently reused.
# 2: protected left-turn phases, yielding past the stop line, main-road cars holding for the ego in
#    priority junctions, bypasses given up when oncoming traffic closes the gap.
# 3: the camera is an 8-bit image / 255 (k / 255 exactly, as NAVSIM's), not float RGB.
# 4: the metric record's object boxes reach 4.9 s (50 states, record version 2), as NAVSIM's TTC looks.
# 5: the metric record's version-3 layers (route band, junctions, lights, past ego states: NAVSIM v2's rules).
WORLD_VERSION = 5
TIMESTAMP_BASE_US = 1_600_000_000_000_000


@dataclass(frozen=True)
class LogJob:
    name: str
    seed: int
    families: tuple[str, ...]  # one: a short log placed before the family's event; several: a route
    frames: int
    recovery: bool = False  # the ego is knocked off the expert's path every few seconds (see recovery_steps)
    mistakes: bool = False  # the ego drives with mistake episodes, labelled by the expert (see MistakeDriver)


def log_seed(seed: int, index: int, kind: str) -> int:
    return int(np.random.SeedSequence([seed, index, 0 if kind == "log" else 1]).generate_state(1)[0])


def plan_jobs(
    seed: int,
    logs: int,
    frames_per_log: int,
    routes: int = 0,
    frames_per_route: int = 240,
    recovery: float = 0.0,
    mistakes: float = 0.0,
) -> list[LogJob]:
    """The logs of a cache: ``logs`` short logs (families in equal shares) and ``routes`` long ones.

    ``recovery``: the share of short logs recorded with recovery perturbations; ``mistakes``: the share
    of the other short logs driven with mistake episodes (:class:`MistakeDriver`). Which logs they are
    depends on (seed, log index) only, and every other log is the same as in a cache without them
    (same names, same content), so the train / val / test split of the logs is unchanged."""
    for key, share in (("recovery", recovery), ("mistakes", mistakes)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"prepare_cache.{key}={share} is a share of the logs; expected 0 <= share <= 1")
    jobs = []
    rng = np.random.default_rng(seed)
    offset = int(rng.integers(len(SCENARIO_FAMILIES)))
    for i in range(logs):
        fam = SCENARIO_FAMILIES[(i + offset) % len(SCENARIO_FAMILIES)]
        rec = recovery > 0 and np.random.default_rng([seed, i, 2]).random() < recovery
        mis = not rec and mistakes > 0 and np.random.default_rng([seed, i, 3]).random() < mistakes
        name = f"synth-{seed:04d}-log{i:05d}"
        jobs.append(LogJob(name, log_seed(seed, i, "log"), (fam,), frames_per_log, bool(rec), bool(mis)))
    for i in range(routes):
        s = log_seed(seed, i, "route")
        fams = route_families(s, frames_per_route, FRAME_INTERVAL_S)
        jobs.append(LogJob(f"synth-{seed:04d}-route{i:04d}", s, fams, frames_per_route))
    return jobs


def token_name(log: str, frame: int) -> str:
    return hashlib.sha1(f"{log}/{frame}".encode()).hexdigest()[:16]


def build_world(job: LogJob, sized: bool = False) -> World:
    """The world of a log. ``sized``: a long route's goal is set where the expert completes it near the
    end of the log (:func:`world.size_route`, one expert run); ``run_log`` instead takes the goal from
    the drive it records, which is the same drive."""
    if len(job.families) == 1:
        return World(short_log_plan(job.seed, job.families[0]), job.seed)
    plan = make_route(job.seed, list(job.families))
    if sized:
        plan = size_route(plan, job.seed, job.frames)
    return World(plan, job.seed)


# Recovery samples (DAgger by perturbation): the ego is put off the expert's path at one 10 Hz step
# every RECOVERY_EVERY_S, at a token's time, and the expert drives on from there, so the recorded
# future of that token and the next ones is the expert's plan back to its lane and speed.
RECOVERY_EVERY_S = 3.0
RECOVERY_LATERAL_M = (0.4, 1.2)  # |offset| across the lane, either side
RECOVERY_SPEED = (0.7, 1.3)  # factor on the current speed


def recovery_steps(frames: int) -> list[int]:
    """The 10 Hz steps of a recovery log at which the ego is perturbed (token steps from 1.5 s on)."""
    every = int(round(RECOVERY_EVERY_S / FRAME_INTERVAL_S)) * STEPS_PER_FRAME
    return list(range(every // 2, frames * STEPS_PER_FRAME, every))


def perturb_ego(world: World, rng: np.random.Generator) -> tuple[float, float]:
    """Shift the ego across its heading and scale its speed; returns (lateral m, speed factor).

    The heading is left alone: the expert's kinematics follow its route coordinates (heading from the
    lateral rate), so a heading offset would vanish after one step instead of being driven back."""
    lateral = float(rng.uniform(*RECOVERY_LATERAL_M)) * (1 if rng.random() < 0.5 else -1)
    factor = float(rng.uniform(*RECOVERY_SPEED))
    ex = world.expert
    x, y, h = ex.pose
    pose = np.array([x - lateral * np.sin(h), y + lateral * np.cos(h), h])
    ex.set_pose(pose, ex.v * factor, ex.a)
    return lateral, factor


def simulate(world: World, frames: int, recovery_seed: int | None = None) -> list:
    """Snapshots of every 10 Hz step for ``frames`` tokens plus the 4.9 s future of the last one (the metric
    record's object horizon).

    ``recovery_seed``: perturb the ego at :func:`recovery_steps` (drawn from this seed)."""
    perturb = set(recovery_steps(frames)) if recovery_seed is not None else set()
    rng = np.random.default_rng(recovery_seed) if perturb else None
    snaps = [world.snapshot()]
    for k in range(1, (frames - 1) * STEPS_PER_FRAME + FUTURE_STEPS + 1):
        world.step(events=False)
        if k in perturb:
            perturb_ego(world, rng)
        snaps.append(world.snapshot())
    return snaps


# Mistake episodes (DAgger by forking): in a mistake log the ego is driven, every few seconds, by a
# short episode of the errors a learned planner makes in closed loop (braking for nothing, stopping
# and staying stopped, speeding up), and the expert drives between them.
# Every token's target (trajectory, boxes, metric record) is not the recorded drive but the expert's
# drive from that token's state, on a fork of the world (as ``World.expert_plan``), so a token inside
# an episode teaches the way back (pull away after a stop, brake back to the flow),
# while its history and status show the mistake: the ego-status feedback ("copycat") of
# docs/results.md, "Why LADY stops", is exactly that a planner continues its own braking. The episodes
# are longitudinal only: the expert's heading follows its route coordinates, so after a lateral drift
# it would snap back in one step (lateral offsets are what the recovery samples cover).
MISTAKE_KINDS = ("brake", "stop", "speed_up")
MISTAKE_FIRST_S = (1.0, 2.5)  # the first episode starts after this much normal driving
MISTAKE_GAP_S = (1.5, 3.5)  # expert driving between episodes
MISTAKE_DURATION_S = (1.0, 2.5)  # brake, speed_up; a stop brakes until standing, then holds
MISTAKE_HOLD_S = (0.5, 3.0)  # how long a stop stands still
MISTAKE_BRAKE = (-4.0, -1.0)  # m/s^2
MISTAKE_SPEED_UP = (1.0, 2.5)  # m/s^2
MISTAKE_MAX_SPEED = 16.0  # m/s: a speed-up ends here


class MistakeDriver:
    """The ego's control in a mistake log, step by step: ``None`` (the expert drives) or an
    :class:`EgoControl` of the current episode. Deterministic by ``seed``."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.next_start = self._steps(MISTAKE_FIRST_S)
        self.kind: str | None = None
        self.log: list[tuple[int, str]] = []  # (start step, kind) of every episode

    def _steps(self, span: tuple[float, float]) -> int:
        return max(1, int(round(self.rng.uniform(*span) / DT)))

    def control(self, k: int, world: World) -> EgoControl | None:
        ex = world.expert
        if self.kind is None and k >= self.next_start:
            self.kind = str(self.rng.choice(MISTAKE_KINDS))
            self.left = self._steps(MISTAKE_DURATION_S)
            self.hold = self._steps(MISTAKE_HOLD_S)
            lo, hi = MISTAKE_BRAKE if self.kind in ("brake", "stop") else MISTAKE_SPEED_UP
            self.accel = float(self.rng.uniform(lo, hi))
            self.log.append((k, self.kind))
        if self.kind is None:
            return None
        standing = ex.v < 0.05
        if self.kind == "stop":  # brake until standing, then stand `hold` steps
            done = standing and self.hold <= 0
            if standing:
                self.hold -= 1
        else:
            self.left -= 1
            done = self.left < 0 or (self.kind == "speed_up" and ex.v > MISTAKE_MAX_SPEED)
        # braking ends at a standstill: a standing ego reads no deceleration
        control = EgoControl(0.0 if standing and self.kind != "speed_up" else self.accel, 0.0)
        if done:
            self.kind = None
            self.next_start = k + self._steps(MISTAKE_GAP_S)
            return None
        return control


def simulate_mistakes(world: World, frames: int, seed: int) -> tuple[list, list[list], list]:
    """The drive of a mistake log and, per token, the expert's future from that token's state.

    Returns ``(drive, futures, episodes)``: ``drive`` the 10 Hz snapshots up to the last token,
    ``futures[f]`` the ``FUTURE_STEPS`` snapshots of a fork of the world at token ``f`` driven by the
    expert, so that ``drive[: k + 1] + futures[f]`` (``k = f * STEPS_PER_FRAME``) is the run
    ``token_builders`` reads for token ``f``, and ``episodes`` the (start step, kind) of every episode."""
    driver = MistakeDriver(seed)
    drive = [world.snapshot()]
    futures = []
    last = (frames - 1) * STEPS_PER_FRAME
    for k in range(last + 1):
        if k % STEPS_PER_FRAME == 0:
            fork = copy.deepcopy(world)
            future = []
            for _ in range(FUTURE_STEPS):
                fork.step(events=False)
                future.append(fork.snapshot())
            futures.append(future)
        if k == last:
            break
        world.step(driver.control(k, world), events=False)
        drive.append(world.snapshot())
    return drive, futures, driver.log


def log_done(out: Path, job: LogJob, builders: tuple[str, ...]) -> dict | None:
    """The manifest of a completely written log, else None."""
    path = out / job.name / LOG_MANIFEST
    if not path.is_file():
        return None
    try:
        man = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if len(man.get("tokens", [])) != job.frames:
        return None
    for tok in man["tokens"]:
        if not all(cache.builder_path(out, job.name, tok, b).is_file() for b in builders):
            return None
    return man


def packed_log_done(out: Path, job: LogJob, builders: tuple[str, ...]) -> dict | None:
    """The manifest of a completely written packed log, else None."""
    man = packed.read_log_manifest(out, job.name)
    if man is None or len(man["tokens"]) != job.frames or sorted(man["builders"]) != sorted(builders):
        return None
    return man


def run_log(args: tuple[str, LogJob, str, bool, str]) -> dict:
    """Simulate, render and write one log; returns its manifest (tokens, timestamps, scenario tags).

    format ``"packed"`` writes the log's packed directory (``lady.data.packed``) instead of token files.
    """
    out_s, job, profile, metric, fmt = args
    out = Path(out_s)
    builders = REQUIRED_BUILDERS + ((METRIC_BUILDER,) if metric else ())
    done = (packed_log_done if fmt == "packed" else log_done)(out, job, builders)
    if done is not None:
        return done
    world = build_world(job)
    futures = None
    if job.mistakes:
        snaps, futures, _ = simulate_mistakes(world, job.frames, seed=job.seed + 2)
    else:
        snaps = simulate(world, job.frames, recovery_seed=job.seed + 1 if job.recovery else None)
    extra = {}
    if len(job.families) > 1:  # a long route: its goal is where the expert is near the end of the log
        world.goal_s = goal_for_frames(np.array([sn.ego_s for sn in snaps]), job.frames, world.route.length)
        start = world.plan.ego_start_s
        k_done = next(k for k, sn in enumerate(snaps) if sn.ego_s >= world.goal_s)
        extra = {
            "route_length_m": round(world.goal_s - start, 3),
            "goal_s": world.goal_s,
            "completed_at_s": round(snaps[k_done].t, 3),
        }
    renderer = Renderer.get(profile)
    recording = Recording(snaps) if metric and futures is None else None
    tokens, stamps, tags = [], [], []
    # the synthetic camera is an exact 8-bit image: anything else is a bug, not a float32 fallback
    writer = (
        pack.PackedLogWriter(out, job.name, job.frames, get_profile(profile), require_uint8=True)
        if fmt == "packed"
        else None
    )
    for f in range(job.frames):
        k = f * STEPS_PER_FRAME
        tok = token_name(job.name, f)
        if futures is None:
            files = token_builders(snaps, k, renderer, world, with_metric=metric, recording=recording)
        else:  # the expert's drive from this token's state is its future
            files = token_builders(snaps[: k + 1] + futures[f], k, renderer, world, with_metric=metric)
        if writer is not None:
            writer.add(tok, files)
        else:
            # no fsync per file (three per token cost more than rendering it): os.sync() below flushes
            # them all before the manifest that declares the log complete
            cache.write_token(out, job.name, tok, files, fsync=False)
        tokens.append(tok)
        stamps.append(TIMESTAMP_BASE_US + int(round(snaps[k].t * 1e6)))
        tags.append(snaps[k].family)
    info = {
        "timestamps_us": stamps,
        "scenario": tags,
        "families": list(job.families),
        "seed": job.seed,
        "recovery": job.recovery,
        "mistakes": job.mistakes,
        **extra,
    }
    if writer is not None:
        return writer.commit(**info)  # atomic: the log's directory appears complete or not at all
    man = {"log": job.name, "tokens": tokens, **info}
    os.sync()  # the tokens are on disk before the manifest that declares the log complete
    atomic_write_json(out / job.name / LOG_MANIFEST, man)
    return man


def generate(
    out: str | os.PathLike,
    logs: int = 80,
    profile: str = "tiny",
    seed: int = 0,
    workers: int = 1,
    frames_per_log: int = 30,
    routes: int = 0,
    frames_per_route: int = 240,
    metric: bool = True,
    progress: bool = True,
    format: str = "gzip",
    recovery: float = 0.0,
    mistakes: float = 0.0,
) -> Path:
    """Write (or finish writing) a synthetic cache at ``out``; returns the path of its index.json.

    ``logs`` short logs of ``frames_per_log`` frames (one scenario family each, in equal shares) and
    ``routes`` long routes of ``frames_per_route`` frames (several families in sequence, tagged per
    token). The defaults make a ~2400-token ``tiny`` cache, about a minute on two cores.
    ``recovery``: the share of short logs recorded with recovery perturbations (:func:`simulate`);
    ``mistakes``: the share of the other short logs driven with mistake episodes (:func:`simulate_mistakes`).
    ``format="packed"`` writes the packed store that ``python -m lady.data.pack`` would make of it.
    """
    get_profile(profile)  # fail early on a bad name
    if format not in ("gzip", "packed"):
        raise ValueError(f"generate: format must be 'gzip' or 'packed', got {format!r}")
    if frames_per_log < 1 or frames_per_route < 1 or logs < 0 or routes < 0:
        raise ValueError(
            f"generate: logs={logs}, routes={routes}, frames_per_log={frames_per_log}, "
            f"frames_per_route={frames_per_route}; expected counts >= 0 and frame counts >= 1"
        )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = plan_jobs(seed, logs, frames_per_log, routes, frames_per_route, recovery, mistakes)
    args = [(str(out), job, profile, metric, format) for job in jobs]
    manifests: dict[str, dict] = {}
    bar = None
    if progress:
        from lady.utils.progress import progress_bar

        bar = progress_bar(total=len(jobs), desc=f"synth {profile}", unit="log")
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for man in pool.imap_unordered(run_log, args):
                manifests[man["log"]] = man
                if bar is not None:
                    bar.update(1)
    else:
        for a in args:
            man = run_log(a)
            manifests[man["log"]] = man
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    index = {
        name: {k: manifests[name][k] for k in ("tokens", "timestamps_us", "scenario")}
        for name in sorted(manifests)
    }
    cache.write_meta(
        out,
        profile,
        FRAME_INTERVAL_S,
        generator="lady.synth",
        world_version=WORLD_VERSION,
        seed=seed,
        frames_per_log=frames_per_log,
        frames_per_route=frames_per_route,
        recovery=recovery,
        mistakes=mistakes,
    )
    path = cache.write_index(out, index, FRAME_INTERVAL_S)
    if format == "packed":  # last: it declares the packed store complete
        builders = REQUIRED_BUILDERS + ((METRIC_BUILDER,) if metric else ())
        n = sum(len(e["tokens"]) for e in index.values())
        packed.write_packed_root(out, list(index), frames=n, builders=list(builders))
    return path
