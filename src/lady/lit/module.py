"""``LadyModule``: the LightningModule that trains, validates and tests a planner.

It receives everything already built (Hydra instantiates ``net``, the scorer and the metric factory
from ``conf/model``) and owns only the training logic:

- windows (batches without ``first_chunk``): one parallel call over the T frames of each sample;
- routes (batches with ``first_chunk``, one route per row, consecutive chunks in consecutive
  batches): truncated back-propagation through time. The state returned by one chunk is detached
  and carried into the next; rows whose route starts in this batch are reset to the model's warm
  initial state (``net.init_state``);
- AdamW (any ``_partial_`` optimizer) with a lower lr for the image encoder, warm-up + cosine per
  step or per epoch;
- the scorer's metrics on validation and test, logged as ``val/<name>`` and ``test/<name>``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import lightning as L
import torch
from torch import nn

from lady.lit.schedules import WarmupCosineLR
from lady.lit.state import detach_state, map_state, reset_rows, state_batch_size
from lady.utils.pylogger import RankedLogger
from lady.utils.tensors import flatten_metrics

log = RankedLogger(__name__)

# Keys of a batch that are not tensors (or not per-sample tensors) and never move or count.
_ROUTE_FLAG = "first_chunk"


def batch_size_of(batch: Mapping[str, Any]) -> int:
    for key in ("trajectory", "status", "camera"):
        if key in batch and isinstance(batch[key], torch.Tensor):
            return int(batch[key].shape[0])
    raise KeyError(
        f"cannot tell the batch size: none of trajectory/status/camera in batch keys {sorted(batch)}"
    )


class LadyModule(L.LightningModule):
    """Training logic around a planner ``net`` with ``forward(batch, state) -> (outputs, state)``.

    Args:
        net: the planner (e.g. ``lady.model.LADY``); must provide ``forward``, ``loss(outputs, batch,
            scorer=...) -> {"loss": ..., <term>: ...}`` and, for route data, ``init_state(batch_size)``.
        optimizer: a partial optimizer (``_partial_: true``), called with the parameter groups.
        scheduler: a partial scheduler called with the optimizer; for ``WarmupCosineLR`` a missing
            ``total`` is filled in from the trainer (steps or epochs, per ``scheduler_interval``).
        scheduler_interval: ``"step"`` or ``"epoch"``.
        scheduler_monitor: the logged metric a scheduler that needs one follows (``ReduceLROnPlateau``
            on ``val/pdms``); required for such a scheduler.
        image_encoder_lr_mult: lr factor for parameters whose name contains ``image_encoder_key``.
        scorer: the rule-based scorer handed to ``net.loss`` (teacher for the score head); its
            ``version`` must be the net's ``score_version`` where the net has one.
        metrics: a factory returning a torchmetrics ``Metric`` updated with ``(outputs, batch)``;
            one instance each for validation and test.
        compile: ``torch.compile`` the net at fit start (weights keep their names in checkpoints).
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer],
        scheduler: Callable[..., torch.optim.lr_scheduler.LRScheduler] | None = None,
        scheduler_interval: str = "step",
        scheduler_monitor: str | None = None,
        image_encoder_lr_mult: float = 0.5,
        image_encoder_key: str = "image_encoder",
        scorer: nn.Module | None = None,
        metrics: Callable[[], Any] | None = None,
        compile: bool = False,
    ):
        super().__init__()
        if scheduler_interval not in ("step", "epoch"):
            raise ValueError(f"scheduler_interval must be 'step' or 'epoch', got {scheduler_interval!r}")
        if image_encoder_lr_mult < 0:
            raise ValueError(f"image_encoder_lr_mult must be >= 0, got {image_encoder_lr_mult}")
        # Only plain values: checkpoints must load with weights_only=True (no pickled callables).
        self.save_hyperparameters(logger=False, ignore=["net", "scorer", "metrics", "optimizer", "scheduler"])
        self.net = net
        self.scorer = scorer
        head = getattr(net, "score_version", None)  # the NAVSIM version the net's score head distils
        if scorer is not None and head is not None and getattr(scorer, "version", "v1") != head:
            raise ValueError(
                f"the scorer is NAVSIM {getattr(scorer, 'version', 'v1')} but the net's score head is "
                f"{head} (score_version); set model.scorer.version, which sets both"
            )
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.val_metrics = metrics() if metrics is not None else None
        self.test_metrics = metrics() if metrics is not None else None
        # Carried route state per loop; cleared at every epoch start (routes restart from the top).
        self._states: dict[str, Any] = {}
        # The composed model config, stored in checkpoints so a planner can be rebuilt from one file.
        self.model_config: dict | None = None

    # ------------------------------------------------------------------ forward

    def forward(self, batch: Mapping[str, Any], state: Any = None) -> tuple[dict, Any]:
        return self.net(batch, state=state)

    def _state_for(self, batch: Mapping[str, Any], loop: str) -> Any:
        """The state to start this batch from: carried rows, reset where a route begins."""
        if _ROUTE_FLAG not in batch:
            return None
        first = batch[_ROUTE_FLAG].bool()  # (B,)
        b = first.shape[0]
        fresh = self.net.init_state(b)
        fresh = map_state(lambda t: t.to(self.device), fresh)
        carried = self._states.get(loop)
        if carried is None or state_batch_size(carried) != b:
            # A new loop, or the number of active routes changed: nothing valid to carry.
            return fresh
        return reset_rows(detach_state(carried), fresh, first)

    def _run(self, batch: Mapping[str, Any], loop: str) -> tuple[dict, Mapping[str, Any]]:
        """Forward one batch; returns the outputs and the batch their rows correspond to.

        Route chunks are run with ``all_frames=True`` and flattened to B*L rows; padding frames
        (``valid`` False, after a route's end) are dropped from both, so losses and metrics see
        real frames only.
        """
        if _ROUTE_FLAG not in batch:
            outputs, _ = self.net(batch)
            return outputs, batch
        state = self._state_for(batch, loop)
        outputs, new_state = self.net(batch, state=state, all_frames=True)
        # Truncated BPTT: the next chunk sees the values of this chunk's state, not its graph.
        self._states[loop] = detach_state(new_state)
        return flatten_route_rows(outputs, batch)

    # ------------------------------------------------------------------ steps

    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> torch.Tensor:
        outputs, targets = self._run(batch, "train")
        terms = self.net.loss(outputs, targets, scorer=self.scorer)
        if "loss" not in terms:
            raise KeyError(f"net.loss must return a dict with a 'loss' entry, got keys {sorted(terms)}")
        b = batch_size_of(targets)
        self.log("train/loss", terms["loss"], on_step=True, on_epoch=True, prog_bar=True, batch_size=b)
        others = {f"train/{k}": v.detach() for k, v in terms.items() if k != "loss"}
        self.log_dict(others, on_step=True, on_epoch=True, batch_size=b)
        return terms["loss"]

    def _eval_step(self, batch: Mapping[str, Any], loop: str, metrics: Any) -> dict:
        outputs, targets = self._run(batch, loop)
        if metrics is not None:
            update_metrics(metrics, outputs, targets)
        if "agent_future" in outputs and targets.get("metric") is not None:
            # The prediction head's ADE (m) on held-out logs (a loss term; no scorer needed).
            terms = self.net.loss(outputs, targets)
            b = batch_size_of(targets)
            self.log(f"{loop}/agent_ade", terms["agent_ade"], on_epoch=True, batch_size=b)
            if "bev_motion" in terms:  # the agents' velocity error (m/s) and a standing predictor's
                self.log(f"{loop}/bev_motion", terms["bev_motion"], on_epoch=True, batch_size=b)
                self.log(
                    f"{loop}/bev_motion_standing", terms["bev_motion_standing"], on_epoch=True, batch_size=b
                )
        return outputs

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "val", self.val_metrics)

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "test", self.test_metrics)

    def _log_metrics(self, metrics: Any, prefix: str) -> dict[str, float]:
        if metrics is None:
            return {}
        values = metrics.compute()
        metrics.reset()
        flat = {f"{prefix}/{k}": v for k, v in flatten_metrics(values).items()}
        main = f"{prefix}/epdms" if f"{prefix}/epdms" in flat else f"{prefix}/pdms"  # the scorer's version
        # sync_dist=False: torchmetrics already reduced across processes in compute().
        self.log_dict({k: v for k, v in flat.items() if k != main}, sync_dist=False)
        if main in flat:
            self.log(main, flat[main], prog_bar=True, sync_dist=False)
        return {k: float(v) for k, v in flat.items()}

    def on_train_epoch_start(self) -> None:
        self._states.pop("train", None)

    def on_validation_epoch_start(self) -> None:
        self._states.pop("val", None)

    def on_test_epoch_start(self) -> None:
        self._states.pop("test", None)

    def on_validation_epoch_end(self) -> None:
        self._log_metrics(self.val_metrics, "val")

    def on_test_epoch_end(self) -> None:
        self._log_metrics(self.test_metrics, "test")

    # ------------------------------------------------------------------ setup, optimisers, checkpoints

    def setup(self, stage: str) -> None:
        if self.hparams.compile and stage == "fit":
            # Compile the forward only: the parameters stay on self.net, so checkpoint keys carry
            # no ``_orig_mod.`` prefix.
            self.net.forward = torch.compile(self.net.forward)

    def configure_optimizers(self) -> dict:
        key, mult = self.hparams.image_encoder_key, self.hparams.image_encoder_lr_mult
        encoder, rest = [], []
        for name, p in self.net.named_parameters():
            if p.requires_grad:
                (encoder if key and key in name else rest).append(p)
        groups = [{"params": rest, "name": "main"}]
        if encoder:
            groups.append({"params": encoder, "name": key})
        optimizer = self.optimizer_factory(params=groups)
        if encoder:
            # The group lr is set after construction so the optimizer's own lr stays the one knob.
            optimizer.param_groups[1]["lr"] = optimizer.param_groups[0]["lr"] * mult
        if self.scheduler_factory is None:
            return {"optimizer": optimizer}
        kwargs = {}
        factory = self.scheduler_factory
        target = getattr(factory, "func", factory)
        if target is WarmupCosineLR and "total" not in getattr(factory, "keywords", {}):
            kwargs["total"] = self._schedule_length()
        scheduler = factory(optimizer, **kwargs)
        config = {"scheduler": scheduler, "interval": self.hparams.scheduler_interval, "frequency": 1}
        monitor = self.hparams.scheduler_monitor
        if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
            if not monitor:
                raise ValueError(
                    "ReduceLROnPlateau follows a logged metric: set model.scheduler_monitor (e.g. val/pdms) "
                    "and model.scheduler_interval=epoch"
                )
            config["monitor"] = monitor
        elif monitor:
            config["monitor"] = monitor
        return {"optimizer": optimizer, "lr_scheduler": config}

    def _schedule_length(self) -> int:
        if self.hparams.scheduler_interval == "step":
            return max(1, int(self.trainer.estimated_stepping_batches))
        return max(1, int(self.trainer.max_epochs or 1))

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if self.model_config is not None:
            checkpoint["lady_model_config"] = self.model_config


# Per-frame batch entries of a route chunk, (B, L, ...) -> (B*L, ...) rows.
_ROUTE_TARGETS = ("trajectory", "agent_states", "agent_labels", "bev_semantic_map", "status")


def _select_rows(tree: Any, idx: torch.Tensor, n: int) -> Any:
    """Index every tensor with ``n`` leading rows in a nested outputs dict/list by ``idx``."""
    if isinstance(tree, torch.Tensor):
        return tree[idx] if tree.dim() > 0 and tree.shape[0] == n else tree
    if isinstance(tree, Mapping):
        return {k: _select_rows(v, idx, n) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return type(tree)(_select_rows(v, idx, n) for v in tree)
    return tree


def flatten_route_rows(outputs: dict, batch: Mapping[str, Any]) -> tuple[dict, dict]:
    """Route-chunk outputs (B*L rows) and targets (B, L, ...) as window-shaped rows of real frames.

    Returns (outputs, targets) with N' = number of valid frames rows each; the targets carry the
    per-frame keys flattened (``trajectory`` (N', 8, 3), ``metric[k]`` (N', ...), ``token``, ``log``).
    """
    b, l = batch["trajectory"].shape[:2]
    n = b * l
    valid = batch["valid"].reshape(n).bool() if "valid" in batch else torch.ones(n, dtype=torch.bool)
    idx = torch.nonzero(valid.to(batch["trajectory"].device)).flatten()  # (N',)
    targets: dict[str, Any] = {}
    for key in _ROUTE_TARGETS:
        if key in batch:
            targets[key] = batch[key].flatten(0, 1)[idx]
    if batch.get("metric") is not None:
        targets["metric"] = {
            k: v.flatten(0, 1)[idx] if torch.is_tensor(v) else v for k, v in batch["metric"].items()
        }
    keep = valid.tolist()
    for key in ("token", "scenario"):
        if key in batch:
            flat = [x for row in batch[key] for x in (row if isinstance(row, list | tuple) else [row] * l)]
            targets[key] = [x for x, k in zip(flat, keep, strict=True) if k]
    if "log" in batch:
        targets["log"] = [lg for lg in batch["log"] for _ in range(l)]
        targets["log"] = [x for x, k in zip(targets["log"], keep, strict=True) if k]
    return _select_rows(outputs, idx, n), targets


def update_metrics(metrics: Any, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> None:
    """Feed one batch of planner outputs to a ``lady.metrics.DrivingMetrics``.

    outputs: trajectory (B, 8, 3) and optionally candidates (B, M, 8, 3); batch: trajectory (B, 8, 3),
    metric (the scorer's record) and optionally scenario tags.
    """
    if batch.get("metric") is None:
        raise KeyError(
            "validation and test score plans with the PDM scorer, which needs the metric record "
            "(lady_metric.gz per token); use a cache that has it, or set data.load_metric=true"
        )
    metrics.update(
        outputs["trajectory"],
        outputs.get("candidates"),
        batch["trajectory"],
        batch["metric"],
        batch.get("scenario"),
    )
