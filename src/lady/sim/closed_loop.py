"""Drive a set of routes with several planners and write Bench2Drive's table.

Files written into ``out_dir`` (each atomically):

* ``closed_loop.json``: per planner label (``expert``, ``constant_velocity``, ``lady/frames=1`` ...)
  the summary of :func:`lady.sim.metrics.summarize`, plus the route set and, for LADY, the largest
  state magnitude seen (a numerical-stability check);
* ``closed_loop_routes.csv``: one row per (planner, route);
* ``closed_loop.md``: the table as markdown.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from lady.eval.writers import markdown_table, write_csv, write_json
from lady.sim.interface import Planner, SimWorld
from lady.sim.metrics import ABILITIES, PENALTIES, RouteOutcome, summarize
from lady.sim.runner import RouteTrace, RunConfig, drive_route
from lady.sim.synth_world import RouteSpec
from lady.utils.io import atomic_write_text
from lady.utils.progress import progress_bar

ROUTE_COLUMNS = (
    "planner", "route", "seed", "tags", "status", "completion", "penalty", "driving_score", "success",
    "efficiency", "comfort", "outside_lane_pct", "frames", *PENALTIES,
)  # fmt: skip
TABLE_COLUMNS = (
    "planner",
    "DS",
    "DS interval",
    "SR",
    "RC",
    "efficiency",
    "comfort",
    *ABILITIES,
    "ability_mean",
)


def evaluate_planner(
    planner: Planner,
    specs: Sequence[RouteSpec],
    make_world: Callable[[RouteSpec], SimWorld],
    config: RunConfig | None = None,
    record_route: int | None = None,
    progress: bool = True,
) -> tuple[list[RouteOutcome], RouteTrace | None, dict[str, Any]]:
    """Drive every route of ``specs`` with ``planner``.

    Returns the outcomes, the recorded trace of route ``record_route`` (or None), and diagnostics
    (for planners that expose ``state_max_abs`` / ``outputs_finite``: their extremes over all routes).
    """
    config = config or RunConfig()
    outcomes, recorded = [], None
    state_max, finite = 0.0, True
    for spec in progress_bar(specs, desc=planner.name, enabled=progress, leave=False):
        cfg = RunConfig(**{**config.__dict__, "record": spec.index == record_route})
        outcome, trace = drive_route(
            make_world(spec), planner, route_id=spec.index, seed=spec.seed, config=cfg
        )
        outcomes.append(outcome)
        if cfg.record:
            recorded = trace
        state_max = max(state_max, max(getattr(planner, "state_max_abs", []) or [0.0]))
        finite = finite and all(getattr(planner, "outputs_finite", []) or [True])
    diagnostics = (
        {"state_max_abs": state_max, "outputs_finite": finite} if hasattr(planner, "state_max_abs") else {}
    )
    return outcomes, recorded, diagnostics


def table_row(label: str, summary: dict) -> dict:
    """One row of the closed-loop table (numbers rounded for reading; None -> '-')."""

    def fmt(x: float | None) -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"

    row = {
        "planner": label,
        "DS": fmt(summary["driving_score"]),
        "DS interval": "[{}, {}]".format(
            fmt(summary.get("ci_lo/driving_score")), fmt(summary.get("ci_hi/driving_score"))
        ),
        "SR": fmt(summary["success_rate"]),
        "RC": fmt(summary["route_completion"]),
        "efficiency": fmt(summary["efficiency"]),
        "comfort": fmt(summary["comfort"]),
        "ability_mean": fmt(summary["ability_mean"]),
    }
    row.update({a: fmt(summary["abilities"][a]) for a in ABILITIES})
    return row


def write_results(
    out_dir: str | os.PathLike,
    results: dict[str, tuple[list[RouteOutcome], dict[str, Any]]],
    specs: Sequence[RouteSpec],
    meta: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write closed_loop.json, closed_loop_routes.csv and closed_loop.md for ``results`` (label ->
    (outcomes, diagnostics))."""
    out = Path(out_dir)
    summaries = {label: {**summarize(o), **diag} for label, (o, diag) in results.items()}
    payload = {
        **(meta or {}),
        "routes": [{"index": s.index, "seed": s.seed, "families": list(s.families)} for s in specs],
        "results": summaries,
    }
    rows = [{"planner": label, **o.to_row()} for label, (outs, _) in results.items() for o in outs]
    table = markdown_table([table_row(k, v) for k, v in summaries.items()], TABLE_COLUMNS)
    return {
        "json": write_json(out / "closed_loop.json", payload),
        "csv": write_csv(out / "closed_loop_routes.csv", rows, ROUTE_COLUMNS),
        "md": atomic_write_text(out / "closed_loop.md", table),
    }
