"""Open-loop evaluation by inference history length: ``python -m lady.evaluate [overrides]``.

    python -m lady.evaluate ckpt_path=outputs/train/runs/<stamp>/checkpoints/last.ckpt
    python -m lady.evaluate ckpt_path=... eval.frames=[1,4,6,8,10,12,15,20,inf]
    python -m lady.evaluate ckpt_path=... data=navsim data.cache_dir=/data/navsim_cache
    python -m lady.evaluate planner=constant_velocity
    python -m lady.evaluate ckpt_path=... metric=epdms      # NAVSIM v2's EPDMS instead of PDMS

Every frame of every test log is scored at each history length N (rule in ``lady.eval.history``:
zero-padded up to the training window, a streamed sliding window beyond it, the whole log for
``inf``) with the project's metrics (PDMS and sub-scores, Best-of-N oracle, ADE/FDE, per scenario
family). The Hydra run dir receives ``metrics.json``, ``metrics.csv`` (one row per N),
``metrics.md`` and ``pdms_vs_history.png``.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from lady.eval.engine import HistoryEvaluator
from lady.eval.history import parse_history_lengths
from lady.eval.planners import OutputsPlanner, checkpoint_run_config, fit_ego_mlp
from lady.eval.report import write_results
from lady.eval.sequences import contiguous_pieces, iter_sequences
from lady.lit.checkpoint import check_checkpoint, check_select, load_planner
from lady.utils.allowlist import check_targets
from lady.utils.cli import one_line_errors
from lady.utils.config import CONF_DIR, check_device, register_resolvers
from lady.utils.pylogger import RankedLogger

log = RankedLogger(__name__)
register_resolvers()

_DATA_OVERRIDE = re.compile(r"^[+~]*data([.@=]|$)")
SCORER_VERSIONS = {"pdms": "v1", "epdms": "v2"}  # metric= -> PDMScorer(version=)


def data_overridden(overrides: list[str]) -> bool:
    """Whether the command line chose the data (``data=...`` or any ``data.*`` key)."""
    return any(_DATA_OVERRIDE.match(o) for o in overrides)


def data_config(cfg: DictConfig, overrides: list[str]) -> tuple[dict[str, Any], str]:
    """The data config to evaluate on, and where it came from.

    The checkpoint's training run config is used unless the command line overrides ``data``. That
    file is data, not the user's command: its targets must pass the allow-list
    (:func:`lady.utils.allowlist.check_targets`).
    """
    ckpt = cfg.get("ckpt_path")
    run_cfg = checkpoint_run_config(ckpt) if ckpt and not data_overridden(overrides) else None
    if run_cfg is not None:
        train_cfg = OmegaConf.load(run_cfg)
        if "data" not in train_cfg:
            raise ValueError(f"{run_cfg} has no 'data' section; pass data=... on the command line")
        # Checked before resolving: an interpolated target is refused too.
        check_targets(train_cfg.data, source=run_cfg)
        # Resolve inside the training config so its own ${paths...} / ${seed} are used.
        data = OmegaConf.to_container(train_cfg.data, resolve=True)
        check_targets(data, source=run_cfg)
        return data, str(run_cfg)
    return OmegaConf.to_container(cfg.data, resolve=True), "eval config"


def check_arguments(cfg: DictConfig) -> None:
    """Everything that can be checked before data or models are built (a typo costs seconds)."""
    if str(cfg.get("metric", "pdms")) not in SCORER_VERSIONS:
        raise ValueError(f"metric={cfg.get('metric')!r}; expected one of {sorted(SCORER_VERSIONS)}")
    name = str(cfg.planner.name)
    if name == "lady":
        if not cfg.get("ckpt_path"):
            raise ValueError(
                "planner=lady needs ckpt_path=<run dir>/checkpoints/last.ckpt (a lady.train checkpoint); "
                "or evaluate a baseline with planner=constant_velocity"
            )
        check_checkpoint(cfg.ckpt_path, planner=True)
    elif cfg.planner.get("baseline") is None:
        raise ValueError(f"planner={name} has no 'baseline' to instantiate; see conf/planner/")
    parse_history_lengths(OmegaConf.to_container(cfg.eval.frames, resolve=True))
    check_device(cfg.device)
    for key in ("batch_size", "stream_chunk"):
        value = cfg.eval.get(key)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"eval.{key}={value!r}: expected an integer >= 1")
    max_logs = cfg.eval.get("max_logs")
    if max_logs is not None and (not isinstance(max_logs, int) or max_logs < 1):
        raise ValueError(f"eval.max_logs={max_logs!r}: expected null or an integer >= 1")
    check_select(cfg.eval.get("select"), "eval.select")


def build_planner(
    cfg: DictConfig, device: torch.device, datamodule: Any
) -> tuple[torch.nn.Module, dict[str, Any]]:
    name = str(cfg.planner.name)
    if name == "lady":
        net = load_planner(cfg.ckpt_path, device, select=cfg.eval.get("select"))
        info = {
            "backbone": net.backbone,
            "cross": net.cross,
            "select": net.select,
            "ckpt_path": str(cfg.ckpt_path),
        }
        return net, info
    baseline = hydra.utils.instantiate(cfg.planner.baseline)
    info: dict[str, Any] = {}
    if cfg.planner.get("fit") is not None:
        losses = fit_ego_mlp(baseline, datamodule, **OmegaConf.to_container(cfg.planner.fit, resolve=True))
        info["fit_final_l1"] = round(float(losses[-1]), 5)
    return OutputsPlanner(baseline.to(device).eval()), info


def metrics_for(cfg: DictConfig, has_metric: bool) -> tuple[Any, Any]:
    """The metric factory and its update function.

    Without metric records (``lady_metric.gz``, e.g. a plain NAVSIM cache) nothing can be scored by
    the PDM scorer: displacement metrics (ADE / FDE / L2, per family) are reported instead.
    """
    if has_metric:
        from lady.lit.module import update_metrics

        def update_scored(metric: Any, outputs: dict, batch: dict) -> None:
            if hasattr(metric, "set_logs"):  # the bootstrap over logs needs each row's log
                metric.set_logs(batch["log"])
            update_metrics(metric, outputs, batch)

        version = SCORER_VERSIONS[str(cfg.get("metric", "pdms"))]
        metrics_cfg = OmegaConf.to_container(cfg.metrics, resolve=True)
        metrics_cfg["scorer"]["version"] = version
        return hydra.utils.instantiate(metrics_cfg), update_scored
    from lady.metrics import DisplacementMetric

    log.warning(
        "the cache has no lady_metric.gz records: PDMS cannot be computed, reporting ADE / FDE / L2 only "
        "(the PDM scorer needs a lady_metric.gz record per token, Contract 3 in docs/design.md)"
    )

    def update(metric: Any, outputs: dict, batch: dict) -> None:
        metric.update(outputs["trajectory"], batch["trajectory"], batch.get("scenario"))

    return DisplacementMetric, update


def add_paired_differences(
    metrics: dict[str, Any], results: dict[str, dict[str, float]], labels: list
) -> None:
    """Each history length's main score minus the first length's, with its paired bootstrap-over-logs
    interval (``diff/<key>``, ``diff_lo/<key>``, ``diff_hi/<key>``; zero for the first length): whether N
    changes the score, measured on the same frames. Nothing without per-log bootstrap metrics."""
    from lady.eval.bootstrap import LogBootstrapMetrics, paired_difference

    ref = metrics[labels[0]]
    if len(labels) < 2 or not isinstance(ref, LogBootstrapMetrics):
        return
    key = ref.main
    results[labels[0]].update({f"diff/{key}": 0.0, f"diff_lo/{key}": 0.0, f"diff_hi/{key}": 0.0})
    for label in labels[1:]:
        d, lo, hi = paired_difference(metrics[label], ref, key, ref.resamples, ref.level, ref.seed)
        results[label].update({f"diff/{key}": d, f"diff_lo/{key}": lo, f"diff_hi/{key}": hi})


def evaluate(cfg: DictConfig, out_dir: str | Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """Score the planner at every ``eval.frames`` history length and write the result files."""
    start = time.monotonic()
    check_arguments(cfg)
    device = torch.device(cfg.device)
    lengths = parse_history_lengths(OmegaConf.to_container(cfg.eval.frames, resolve=True))
    data_cfg, data_source = data_config(cfg, overrides or [])
    datamodule = hydra.utils.instantiate(data_cfg)
    datamodule.prepare_data()
    datamodule.setup("test")
    planner, planner_info = build_planner(cfg, device, datamodule)
    split = str(cfg.eval.split)
    if split not in datamodule.split_logs:
        raise ValueError(
            f"eval.split={split!r} is not a split; expected one of {sorted(datamodule.split_logs)}"
        )
    logs = list(datamodule.split_logs[split])
    if cfg.eval.get("max_logs"):
        logs = logs[: int(cfg.eval.max_logs)]
    if not logs:
        raise ValueError(
            f"the {split} split of {datamodule.cache_dir} has no logs; check data.split / test_logs"
        )
    n_pieces = sum(len(contiguous_pieces(datamodule.index, lg)) for lg in logs)

    metric_factory, update_fn = metrics_for(cfg, has_metric=bool(datamodule.reader.has_metric))
    evaluator = HistoryEvaluator(
        planner,
        lengths,
        metric_factory,
        device=device,
        batch_size=int(cfg.eval.batch_size),
        stream_chunk=int(cfg.eval.stream_chunk),
        seed=int(cfg.eval.seed),
        update_fn=update_fn,
    )
    uses_history = bool(getattr(planner, "uses_history", True))
    trained = f"trained on {evaluator.train_frames} frames" if uses_history else "no history"
    log.info(
        f"evaluating {cfg.planner.name} ({trained}) on {len(logs)} "
        f"{split} logs of {datamodule.cache_dir} at N = {[h.label for h in lengths]}"
    )
    result = evaluator.run(iter_sequences(datamodule.reader, datamodule.index, logs), total=n_pieces)
    add_paired_differences(evaluator.metrics, result.metrics, [h.label for h in lengths])
    info = {
        "planner": str(cfg.planner.name),
        **planner_info,
        "cache_dir": str(datamodule.cache_dir),
        "data_config_from": data_source,
        "split": split,
        "logs": len(logs),
        "sequences": n_pieces,
        "frames_scored": sum(len(datamodule.index.logs[lg]) for lg in logs),
        "modes": {h.label: h.mode(evaluator.train_frames) if uses_history else "none" for h in lengths},
        "time_s": round(time.monotonic() - start, 2),
    }
    paths = write_results(out_dir, result.metrics, lengths, evaluator.train_frames, info, uses_history)
    log.info("\n" + Path(paths["md"]).read_text())
    log.info(f"wrote {', '.join(Path(p).name for p in paths.values())} to {Path(out_dir).resolve()}")
    return {"info": info, "metrics": result.metrics, "paths": {k: str(v) for k, v in paths.items()}}


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="eval")
@one_line_errors
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    evaluate(cfg, hc.runtime.output_dir, list(hc.overrides.task))


__all__ = ["evaluate", "check_arguments", "data_config", "data_overridden", "main"]

if __name__ == "__main__":
    main()
