"""Closed-loop evaluation on synthetic routes with Bench2Drive's metrics: ``python -m lady.simulate``.

    python -m lady.simulate ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt sim.frames=[1,10,inf]
    python -m lady.simulate planner=expert sim.routes=10          # the privileged upper bound
    python -m lady.simulate planner=constant_velocity             # the baseline
    python -m lady.simulate ckpt_path=... sim.planners=[expert,constant_velocity,lady]   # one table

Every planner drives the same routes (fixed by ``sim.route_seed``): the world ticks at 10 Hz, the
planner sees that frame's sensors every 0.5 s and a tracking controller follows its plan in between.
The run directory gets ``closed_loop.json`` (driving score, success rate, efficiency, comfort, five
abilities per planner and history mode), ``closed_loop_routes.csv``, ``closed_loop.md`` and one
bird's-eye GIF per planner.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from lady.data.schema import PROFILES
from lady.eval.history import parse_history_lengths
from lady.lit.checkpoint import check_checkpoint, check_select, load_planner
from lady.sim.closed_loop import evaluate_planner, write_results
from lady.sim.interface import Planner
from lady.sim.runner import RunConfig
from lady.sim.synth_world import RouteSpec, SynthSimWorld, route_specs
from lady.utils import RankedLogger, register_resolvers
from lady.utils.allowlist import instantiate_allowed
from lady.utils.cli import one_line_errors
from lady.utils.config import CONF_DIR, check_device

log = RankedLogger(__name__)
register_resolvers()

PLANNER_DIR = Path(CONF_DIR) / "planner"


def closed_loop_planners() -> dict[str, Path]:
    """``{name: config file}`` of the planners of ``conf/planner`` that have a ``closed_loop`` block."""
    out = {}
    for path in sorted(PLANNER_DIR.glob("*.yaml")):
        if "closed_loop" in OmegaConf.load(path):
            out[path.stem] = path
    return out


def profile_for(model: torch.nn.Module | None, requested: str | None) -> str:
    """The sensor profile to render: ``requested``, else the one whose camera size the model expects."""
    if requested:
        if requested not in PROFILES:
            raise ValueError(f"sim.profile={requested!r} is unknown; expected one of {sorted(PROFILES)}")
        return requested
    if model is None:
        return "tiny"
    for name, prof in PROFILES.items():
        if tuple(prof.camera_hw) == tuple(model.camera_hw) and tuple(prof.lidar_hw) == tuple(model.lidar_hw):
            return name
    raise ValueError(
        f"no sensor profile has the checkpoint's camera {tuple(model.camera_hw)} / LiDAR "
        f"{tuple(model.lidar_hw)}; set sim.profile to one of {sorted(PROFILES)}"
    )


def planner_names(cfg: DictConfig) -> list[str]:
    """The planners of ``sim.planners`` (or ``planner``), checked; a LADY entry's checkpoint is checked
    too (before anything is built)."""
    names = list(cfg.sim.planners) if cfg.sim.get("planners") else [str(cfg.planner.name)]
    known = closed_loop_planners()
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(
            f"unknown planners {unknown} in sim.planners / planner; expected names from {sorted(known)} "
            f"(the files of conf/planner with a closed_loop block)"
        )
    if "lady" in names:
        if not cfg.get("ckpt_path"):
            raise ValueError(
                "planner lady needs ckpt_path=<run dir>/checkpoints/last.ckpt (a lady.train checkpoint); "
                "or run a baseline with planner=expert / planner=constant_velocity"
            )
        check_checkpoint(cfg.ckpt_path, planner=True)
    return names


def check_arguments(cfg: DictConfig) -> list[str]:
    """Everything that can be checked before a world or a model is built; returns the planner names."""
    names = planner_names(cfg)
    check_device(cfg.device)
    routes = cfg.sim.get("routes")
    if not isinstance(routes, int) or isinstance(routes, bool) or routes < 1:
        raise ValueError(f"sim.routes={routes!r}: expected an integer >= 1")
    plan_every = cfg.sim.get("plan_every")
    if not isinstance(plan_every, int) or plan_every < 1:
        raise ValueError(f"sim.plan_every={plan_every!r}: expected an integer >= 1")
    frames = cfg.sim.frames if OmegaConf.is_list(cfg.sim.frames) else [cfg.sim.frames]
    parse_history_lengths(list(frames))
    profile = cfg.sim.get("profile")
    if profile and profile not in PROFILES:
        raise ValueError(f"sim.profile={profile!r} is unknown; expected one of {sorted(PROFILES)}")
    check_select(cfg.sim.get("select"), "sim.select")
    return names


def build_planners(cfg: DictConfig) -> tuple[list[Planner], torch.nn.Module | None]:
    """The planners of ``sim.planners`` (or ``planner``), LADY once per ``sim.frames`` entry."""
    names = planner_names(cfg)
    files = closed_loop_planners()
    model = None
    planners: list[Planner] = []
    for name in names:
        # the composed `planner` group when it is the one named, else that planner's file of conf/planner
        composed = name == str(cfg.planner.name)
        spec = cfg.planner if composed else OmegaConf.load(files[name])
        source = f"planner={name}" if composed else files[name]
        build = instantiate_allowed(spec.closed_loop, source=source)
        if name == "lady":  # a partial: one planner per history mode, all on the checkpoint's model
            model = load_planner(cfg.ckpt_path, torch.device(cfg.device), select=cfg.sim.get("select"))
            frames = cfg.sim.frames if OmegaConf.is_list(cfg.sim.frames) else [cfg.sim.frames]
            planners += [build(model, f, seed=int(cfg.seed)) for f in frames]
        else:
            planners.append(build)
    return planners, model


def simulate(cfg: DictConfig, out_dir: str | Path) -> dict[str, Any]:
    """Drive every planner over the route set, write the result files into ``out_dir``; returns the
    per-planner summaries."""
    check_arguments(cfg)
    torch.manual_seed(int(cfg.seed))
    planners, model = build_planners(cfg)
    profile = profile_for(model, cfg.sim.get("profile"))
    specs = route_specs(int(cfg.sim.routes), int(cfg.sim.route_seed), list(cfg.sim.families),
                        int(cfg.sim.families_per_route))  # fmt: skip
    run = RunConfig(
        plan_every=int(cfg.sim.plan_every),
        blocked_s=float(cfg.sim.blocked_s),
        deviation_m=float(cfg.sim.deviation_m),
        min_route_speed=float(cfg.sim.min_route_speed),
        extra_time_s=float(cfg.sim.extra_time_s),
    )

    def make_world(spec: RouteSpec) -> SynthSimWorld:
        return SynthSimWorld(spec, profile)

    gif_route = int(cfg.sim.gif_route) if cfg.sim.gif else None
    if gif_route is not None and not 0 <= gif_route < len(specs):
        raise ValueError(f"sim.gif_route={gif_route} is not a route index; expected 0 ... {len(specs) - 1}")
    meta = {
        "ckpt_path": cfg.get("ckpt_path"),
        "profile": profile,
        "train_frames": None if model is None else int(model.history_frames),
        "run": run.__dict__,
    }
    results, out = {}, Path(out_dir)
    log.info(f"closed loop: {[p.name for p in planners]} on {len(specs)} routes, profile {profile}")
    for planner in planners:
        outcomes, trace, diagnostics = evaluate_planner(
            planner, specs, make_world, run, record_route=gif_route
        )
        results[planner.name] = (outcomes, diagnostics)
        # Rewrite the tables after every planner: a long run that is stopped keeps what it finished.
        paths = write_results(out, results, specs, meta)
        if trace is not None:
            from lady.sim.render import render_frames, save_gif

            world = make_world(specs[gif_route])
            frames = render_frames(trace, every=int(cfg.sim.gif_every), background=world.background(),
                                   title=planner.name)  # fmt: skip
            save_gif(frames, out / f"closed_loop_{re.sub(r'[^A-Za-z0-9]+', '_', planner.name)}.gif")
    log.info("closed-loop results\n" + paths["md"].read_text())
    written = [p.name for p in paths.values()] + sorted(p.name for p in out.glob("closed_loop_*.gif"))
    log.info(f"wrote {', '.join(written)} to {out.resolve()}")
    return {label: outcomes for label, (outcomes, _) in results.items()}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="simulate")
@one_line_errors
def main(cfg: DictConfig) -> float:
    from lady.sim.metrics import summarize

    results = simulate(cfg, HydraConfig.get().runtime.output_dir)
    first = next(iter(results.values()))
    return float(summarize(first)["driving_score"])


if __name__ == "__main__":
    main()
