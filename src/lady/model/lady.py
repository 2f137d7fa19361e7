"""LADY: multi-frame camera + LiDAR planner built from linear attention (Contract 4 in docs/design.md:
forward, plan, init_state).

    model = build_lady("tiny", backbone="rwkv7", cross="lica")
    outputs, state = model(batch)                  # parallel over the batch's T frames
    losses = model.loss(outputs, batch, scorer)    # dict of every term, "loss" the total
    state = model.init_state(batch_size=1)         # warm state: history_frames - 1 zero frames
    trajectory, outputs, state = model.plan(frame, state)   # one frame at a time, constant cost

Pipeline: MultiFrameEncoder (two four-stage branches, TemporalFusion after each stage, LiDAR FPN)
-> ContextEncoder (BEV tokens + ego-status token, feature state dropout) -> QueryDecoder (1 ego +
30 agent queries) -> AgentHead, AgentPredictionHead (agents' futures), BEVSemanticHead and
TruncatedDiffusionDecoder (scored candidates).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lady.metrics.epdms import epdms
from lady.model.diffusion import SCORE_NAMES, SCORE_TERMS, TruncatedDiffusionDecoder, load_anchors
from lady.model.encoder import MultiFrameEncoder
from lady.model.heads import (
    AgentHead,
    BEVMotionHead,
    BEVSemanticHead,
    ContextEncoder,
    EgoMotionHead,
    QueryDecoder,
)
from lady.model.losses import (
    CLS_LOSSES,
    DEFAULT_LOSS_WEIGHTS,
    agent_loss,
    distillation_loss,
    trajectory_loss,
)
from lady.model.prediction import (
    AgentPredictionHead,
    motion_loss,
    motion_targets,
    prediction_loss,
    prediction_targets,
)
from lady.model.state import LADYState, map_state, state_tensors, zip_state

SELECTIONS = ("score", "confidence", "hybrid")
TARGET_KEYS = ("trajectory", "agent_states", "agent_labels", "bev_semantic_map")


def predicted_pdms(score_logits: torch.Tensor, version: str = "v1") -> torch.Tensor:
    """iPad-style score from the score head's logits (..., S) -> (...): PDMS of v1.1's five terms ordered
    NC, DAC, TTC, EP, C (``version="v1"``), or EPDMS without EC (``lady.metrics.epdms.epdms``, /14) of
    v2's eight ``SCORE_TERMS["v2"]`` (``"v2"``)."""
    names = _score_terms(version)
    if score_logits.shape[-1] != len(names):
        raise ValueError(
            f"predicted_pdms: a {version} score head has {len(names)} outputs {names}, got logits "
            f"{tuple(score_logits.shape)}"
        )
    if version == "v2":
        return epdms(dict(zip(names, score_logits.sigmoid().unbind(-1), strict=True)))
    nc, dac, ttc, ep, c = score_logits.sigmoid().unbind(-1)
    return nc * dac * (5 * ttc + 5 * ep + 2 * c) / 12


def candidate_ranking(
    select: str, confidence: torch.Tensor, pdms: torch.Tensor, softmax: bool = False
) -> torch.Tensor:
    """What the plan's candidate maximises, (N, M): the predicted PDMS (``"score"``), the classification
    head's logit (``"confidence"``), or (``"hybrid"``, Hydra-MDP's rule) the sum of the log imitation
    probability and the log predicted PDMS, so that a likely mode wins unless the score head predicts it
    to fail (a collision or leaving the road). The imitation probability is the logit's sigmoid (a head
    trained with ``cls_loss="focal"``) or, with ``softmax``, the softmax over the modes (``"soft_ce"``)."""
    if select == "score":
        return pdms
    if select == "confidence":
        return confidence
    if select == "hybrid":
        log_p = F.log_softmax(confidence, dim=-1) if softmax else F.logsigmoid(confidence)
        return log_p + pdms.clamp_min(1e-6).log()
    raise ValueError(f"select must be one of {SELECTIONS}, got {select!r}")


def _score_terms(version: str) -> tuple[str, ...]:
    if version not in SCORE_TERMS:
        raise ValueError(f"unknown score_version {version!r}; expected one of {tuple(SCORE_TERMS)}")
    return SCORE_TERMS[version]


class LADY(nn.Module):
    def __init__(
        self,
        backbone: str = "rwkv7",
        cross: str = "lica",
        image_backbone: str = "resnet34",
        d_model: int = 256,
        n_heads: int = 4,
        fusion_layers: int = 2,
        query_layers: int = 3,
        decoder_layers: int = 2,
        camera_hw: tuple[int, int] = (256, 1024),
        lidar_hw: tuple[int, int] = (256, 256),
        bev_hw: tuple[int, int] = (128, 256),
        camera_tokens: tuple[int, int] = (8, 32),
        lidar_tokens: tuple[int, int] = (8, 8),
        bev_tokens: tuple[int, int] = (8, 8),
        cnn_widths: tuple[int, int, int, int] | None = None,
        camera_weights: str | None = None,
        lidar_weights: str | None = None,
        bev_channels: int = 64,
        bev_feature_hw: tuple[int, int] = (64, 64),
        agent_hidden: int = 1024,
        anchors: torch.Tensor | np.ndarray | str | Path | int | None = 20,
        history_frames: int = 10,
        fused_dropout: float = 0.1,
        status_dropout: float = 0.5,
        train_t_max: int = 50,
        infer_t: int = 8,
        infer_steps: tuple[int, ...] = (10, 0),
        select: str = "score",
        score_version: str = "v1",
        loss_weights: Mapping[str, float] | None = None,
        mixer_kwargs: dict[str, Any] | None = None,
        frame_shift: bool = False,
        status_kinematics: bool = True,
        lidar_sweeps: int = 1,
        fusion_zero_init: bool = True,
        bev_range_m: float = 32.0,
        bev_motion_relative: bool = False,
        camera_context: bool = False,
        cls_loss: str = "focal",
        cls_temperature: float = 1.0,
    ):
        super().__init__()
        if select not in SELECTIONS:
            raise ValueError(f"select must be one of {SELECTIONS}, got {select!r}")
        unknown = set(loss_weights or {}) - set(DEFAULT_LOSS_WEIGHTS)
        if unknown:
            raise ValueError(
                f"unknown loss weights {sorted(unknown)}; expected keys of {sorted(DEFAULT_LOSS_WEIGHTS)}"
            )
        if cls_loss not in CLS_LOSSES:
            raise ValueError(f"cls_loss must be one of {CLS_LOSSES}, got {cls_loss!r}")
        self.backbone, self.cross, self.select = backbone, cross, select
        self.cls_loss, self.cls_temperature = cls_loss, float(cls_temperature)  # the mode classifier's loss
        # The NAVSIM version the score head distils (its outputs follow it) and ranks candidates by
        self.score_version, score_terms = score_version, _score_terms(score_version)
        self.camera_hw, self.lidar_hw, self.bev_hw = tuple(camera_hw), tuple(lidar_hw), tuple(bev_hw)
        self.history_frames = history_frames
        self.loss_weights = {**DEFAULT_LOSS_WEIGHTS, **dict(loss_weights or {})}
        self.encoder = MultiFrameEncoder(
            backbone, image_backbone, d_model, n_heads, fusion_layers, camera_tokens, lidar_tokens,
            cnn_widths, camera_weights, lidar_weights, bev_channels, bev_feature_hw, mixer_kwargs,
            frame_shift, lidar_sweeps, fusion_zero_init,
        )  # fmt: skip
        self.context = ContextEncoder(
            self.encoder.lidar_channels, d_model, bev_tokens, fused_dropout, status_dropout,
            status_kinematics, self.encoder.camera_channels if camera_context else None, camera_tokens,
        )  # fmt: skip
        self.queries = QueryDecoder(d_model, n_heads, query_layers, cross, backbone, mixer_kwargs)
        self.agent_head = AgentHead(d_model, agent_hidden)
        self.prediction_head = AgentPredictionHead(d_model, agent_hidden)
        self.bev_head = BEVSemanticHead(bev_channels, bev_hw)
        # Only built when trained (a zero weight leaves the model and its checkpoints as before).
        self.ego_motion_head = EgoMotionHead(d_model) if self.loss_weights["ego_motion"] > 0 else None
        self.bev_pixel_m = bev_range_m / self.bev_hw[0]  # the BEV map spans bev_range_m ahead of the ego
        self.bev_motion_relative = bev_motion_relative  # the motion target relative to the ego's velocity
        self.motion_head = (
            BEVMotionHead(bev_channels, bev_hw) if self.loss_weights["bev_motion"] > 0 else None
        )
        self.decoder = TruncatedDiffusionDecoder(
            load_anchors(anchors), d_model, n_heads, decoder_layers, cross, backbone,
            train_t_max, infer_t, infer_steps, mixer_kwargs, score_terms,
        )  # fmt: skip
        self._warm_cache: dict[Any, tuple[Any, LADYState]] = {}

    # -----------------------------------------------------------------------------------------
    # Forward
    # -----------------------------------------------------------------------------------------

    def _check_frames(self, batch: Mapping[str, torch.Tensor]) -> None:
        for key, chans, hw in (("camera", 3, self.camera_hw), ("lidar", 1, self.lidar_hw)):
            x = batch.get(key)
            if x is None or x.ndim != 5 or x.shape[2] != chans or tuple(x.shape[-2:]) != hw:
                got = None if x is None else tuple(x.shape)
                raise ValueError(
                    f"batch[{key!r}] must have shape (B, T, {chans}, {hw[0]}, {hw[1]}) for this model, "
                    f"got {got}; check that the data profile matches the model size"
                )

    def forward(
        self,
        batch: Mapping[str, torch.Tensor],
        state: LADYState | None = None,
        *,
        all_frames: bool = False,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        judge: str = "all",
        aux: bool = True,
    ) -> tuple[dict[str, Any], LADYState]:
        """Plan for the batch's frames.

        batch: camera (B, T, 3, Hc, Wc), lidar (B, T, 1, Hl, Wl), status (B, T, 8), frames in time
        order. ``state=None`` starts from an empty history (training windows carry their zero-filled
        history inside T); with a state the frames are appended to it. ``all_frames`` returns outputs
        for every frame, flattened to N = B*T rows (route training); otherwise N = B (current frame).
        ``generator`` fixes the diffusion noise; ``noise`` (N, M, 8, 2), standard normal, replaces it.
        ``judge="last"`` runs the candidate heads (confidence, scores, maps) on the last decoder layer
        only: the outputs are the same, ``layers`` holds candidates only below the last (inference).
        ``aux=False`` skips what planning never reads: the agent, agent-prediction and BEV-semantic
        heads and the LiDAR FPN that feeds the last (their keys are then absent).

        Returns outputs with N rows and M = number of anchors: trajectory (N, 8, 3), candidates
        (N, M, 8, 3), confidence (N, M) logits, scores (N, M, S) logits of ``SCORE_TERMS[score_version]``
        (NC, DAC, TTC, EP, C; v2: NC, DAC, DDC, TLC, TTC, EP, LK, HC), predicted_pdms (N, M) (the
        predicted PDMS, EPDMS for v2: the ranking of ``select="score"``), on_road / on_route (N, M)
        logits, agent_states (N, 30, 5), agent_logits (N, 30), agent_future (N, 30, 8, 2) displacements
        at 0.5 ... 4 s, bev_semantic_map (N, 7, Hb, Wb) logits, bev_motion (N, 2, Hb, Wb) m/s (with the BEV
        motion head: loss_weights.bev_motion > 0), layers (per-layer dicts of the candidate
        outputs), and the new state.
        """
        self._check_frames(batch)
        t = batch["camera"].shape[1]
        prev = state if state is not None else LADYState()
        lidar_map, bev_feature, fusion, *camera_map = self.encoder(
            batch["camera"], batch["lidar"], prev.fusion, keep="all" if all_frames else "last", bev=aux,
            with_camera=self.camera_context,
        )  # fmt: skip
        status = batch["status"].flatten(0, 1) if all_frames else batch["status"][:, -1]  # (N, 8)
        context = self.context(lidar_map, status, *camera_map)  # (N, n_ctx, D)
        ego, agents = self.queries(context)  # (N, 1, D), (N, 30, D)
        layers = self.decoder(
            torch.cat([context, agents, ego], dim=1), generator, ego=ego, noise=noise, judge=judge
        )
        last = layers[-1]
        pdms = predicted_pdms(last["scores"], self.score_version)  # (N, M)
        ranking = candidate_ranking(self.select, last["confidence"], pdms, softmax=self.cls_loss == "soft_ce")
        best = ranking.argmax(dim=1)  # (N,)
        rows = torch.arange(best.shape[0], device=best.device)
        outputs = {
            **last,
            "trajectory": last["candidates"][rows, best],  # (N, 8, 3)
            "selected": best,
            "predicted_pdms": pdms,
            "layers": layers,
        }
        if aux:
            outputs["agent_states"], outputs["agent_logits"] = self.agent_head(agents)
            outputs["agent_future"] = self.prediction_head(agents)
            outputs["bev_semantic_map"] = self.bev_head(bev_feature)
            if self.ego_motion_head is not None:
                # the BEV (and camera) tokens, not the status
                outputs["ego_motion"] = self.ego_motion_head(context[:, :-1])
            if self.motion_head is not None:
                outputs["bev_motion"] = self.motion_head(bev_feature)
        return outputs, LADYState(fusion=fusion, frames=prev.frames + t)

    @property
    def camera_context(self) -> bool:
        """Whether the camera branch's last map is in the planner's context (built with camera tokens)."""
        return self.context.camera_tokens is not None

    @property
    def noise_shape(self) -> tuple[int, int, int]:
        """Shape of one row's diffusion noise: (M anchors, 8, 2)."""
        return tuple(self.decoder.anchors.shape)

    # -----------------------------------------------------------------------------------------
    # Streaming
    # -----------------------------------------------------------------------------------------

    def _param_version(self) -> tuple:
        # In-place optimiser updates bump each tensor's version, which invalidates the cache.
        return tuple(p._version for p in self.parameters())

    def init_state(self, batch_size: int = 1, device: torch.device | str | None = None) -> LADYState:
        """The warm state: an empty history after absorbing ``history_frames - 1`` zero frames, as the
        zero-filled training windows start. Computed once in eval mode and cached until the weights
        change; rows are copies of one batch row."""
        device = torch.device(device) if device is not None else next(self.parameters()).device
        key = (device, self.history_frames)
        cached = self._warm_cache.get(key)
        if cached is None or cached[0] != self._param_version():
            warm = LADYState()
            if self.history_frames > 1:
                t = self.history_frames - 1
                zeros = {
                    "camera": torch.zeros(1, t, 3, *self.camera_hw, device=device),
                    "lidar": torch.zeros(1, t, 1, *self.lidar_hw, device=device),
                }
                was_training = self.training
                self.eval()
                with torch.no_grad():
                    _, _, fusion = self.encoder(zeros["camera"], zeros["lidar"], None, keep="last", bev=False)
                self.train(was_training)
                warm = LADYState(fusion=fusion, frames=t)
            elif self.encoder.lidar_sweeps > 1:
                # One frame of history: only the sweep buffer (zeros) is state.
                sweeps = torch.zeros(1, self.encoder.lidar_sweeps - 1, 1, *self.lidar_hw, device=device)
                warm = LADYState(fusion=[None] * 4 + [sweeps])
            cached = (self._param_version(), warm)
            self._warm_cache[key] = cached
        return map_state(lambda x: x.expand(batch_size, *x.shape[1:]).clone(), cached[1])

    def reset_state_rows(self, state: LADYState, mask: torch.Tensor) -> LADYState:
        """Rows where ``mask`` (B,) is true restart from the warm state (a new route or log begins)."""
        warm = self.init_state(mask.shape[0], mask.device)
        if any(
            a.shape != b.shape
            for a, b in zip(state_tensors(state.fusion), state_tensors(warm.fusion), strict=True)
        ):
            raise ValueError(
                f"cannot reset rows of a {self.backbone!r} state whose size grows with history; "
                "start a new state with init_state instead"
            )

        def pick(cur: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
            m = mask.view(-1, *([1] * (cur.ndim - 1))).to(cur.device)
            return torch.where(m, w.to(cur.dtype), cur)

        return LADYState(fusion=zip_state(pick, state.fusion, warm.fusion), frames=state.frames)

    @torch.no_grad()
    def plan(
        self,
        frame: Mapping[str, torch.Tensor],
        state: LADYState | None = None,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        aux: bool = False,
    ) -> tuple[torch.Tensor, dict[str, Any], LADYState]:
        """One-frame inference. frame: camera (B, 3, Hc, Wc) or (B, 1, 3, Hc, Wc), same for lidar,
        status (B, 8) or (B, 1, 8). ``state=None`` starts from ``init_state``. ``noise``
        (B, n_candidates, 8, 2), standard normal, is the diffusion noise when given (else it is drawn,
        from ``generator`` when given). Only the last decoder layer runs the candidate heads, and the
        auxiliary heads (agents, agent futures, BEV semantics; see ``forward``) run only with ``aux``.
        Returns trajectory (B, 8, 3), the outputs and the new state."""
        batch = {k: frame[k] for k in ("camera", "lidar", "status")}
        if batch["camera"].ndim == 4:
            batch = {k: v[:, None] for k, v in batch.items()}
        if state is None:
            state = self.init_state(batch["camera"].shape[0], batch["camera"].device)
        outputs, state = self(batch, state, generator=generator, noise=noise, judge="last", aux=aux)
        return outputs["trajectory"], outputs, state

    # -----------------------------------------------------------------------------------------
    # Loss
    # -----------------------------------------------------------------------------------------

    def loss(
        self, outputs: Mapping[str, Any], batch: Mapping[str, Any], scorer: Callable | None = None
    ) -> dict[str, torch.Tensor]:
        """Every loss term separately and ``loss``, their weighted total.

        Targets are (B, ...) for the current frame, or (B, L, ...) for route chunks run with
        ``all_frames=True``. ``scorer(candidates (N, M, 8, 3), metric) -> dict of (N, M)`` (the PDM
        scorer, of the head's ``score_version``) adds the score and map distillation terms when ``metric``
        is in the batch.
        """
        n = outputs["trajectory"].shape[0]
        targets = _flatten_targets(batch, n)
        w = self.loss_weights
        cls, l1, traj = trajectory_loss(
            outputs["layers"], targets["trajectory"].float(), self.decoder.anchors, w,
            self.cls_loss, self.cls_temperature,
        )  # fmt: skip
        box, agent_cls, perm = agent_loss(
            outputs["agent_states"], outputs["agent_logits"], targets["agent_states"].float(),
            targets["agent_labels"].bool(), w,
        )  # fmt: skip
        bev = F.cross_entropy(outputs["bev_semantic_map"], targets["bev_semantic_map"].long())
        terms = {"trajectory_cls": cls, "trajectory_l1": l1, "agent_box": box, "agent_class": agent_cls}
        terms["bev_semantic"] = bev
        total = w["trajectory"] * traj + w["agent_class"] * agent_cls + w["agent_box"] * box
        total = total + w["bev_semantic"] * bev
        # The current frame's status (N, 8): the ego-motion target and bev_motion_relative's ego velocity.
        status = batch["status"].flatten(0, 1) if targets["route"] else batch["status"][:, -1]
        if targets["metric"] is not None and "objects" in targets["metric"]:
            future, valid = prediction_targets(
                targets["agent_states"].float(), targets["agent_labels"].bool(), targets["metric"]
            )
            terms["agent_prediction"], terms["agent_ade"] = prediction_loss(
                outputs["agent_future"], perm, future, valid
            )
            total = total + w["agent_prediction"] * terms["agent_prediction"]
            if self.motion_head is not None:
                ego_v = status[:, 4:6].float() if self.bev_motion_relative else None
                target, occupied = motion_targets(targets["metric"], self.bev_hw, self.bev_pixel_m, ego_v)
                terms["bev_motion"], terms["bev_motion_standing"] = motion_loss(
                    outputs["bev_motion"], target, occupied
                )
                total = total + w["bev_motion"] * terms["bev_motion"]
        if self.ego_motion_head is not None:
            head = self.ego_motion_head
            terms["ego_motion"], terms["ego_speed_l1"] = head.loss(outputs["ego_motion"], status)
            total = total + w["ego_motion"] * terms["ego_motion"]
        if scorer is not None and batch.get("metric") is not None:
            score, map_ = distillation_loss(
                outputs["layers"], targets["metric"], scorer, self.decoder.score_terms, targets["trajectory"]
            )
            terms["score"], terms["map"] = score, map_
            total = total + w["score"] * score + w["map"] * map_
        with torch.no_grad():
            terms["trajectory_l2"] = (
                (outputs["trajectory"][..., :2] - targets["trajectory"][..., :2].float()).norm(dim=-1).mean()
            )
        return {"loss": total, **terms}


def _flatten_targets(batch: Mapping[str, Any], n: int) -> dict[str, Any]:
    """Targets with N rows: (B, ...) as they are, route targets (B, L, ...) flattened to (B*L, ...)."""
    traj = batch["trajectory"]
    route = traj.ndim == 4
    rows = traj.shape[0] * traj.shape[1] if route else traj.shape[0]
    if rows != n:
        raise ValueError(
            f"outputs have {n} rows but the targets give {rows} (trajectory {tuple(traj.shape)}); run "
            "all_frames=True only with route targets (B, L, ...) and the default mode with (B, ...)"
        )
    out = {k: batch[k].flatten(0, 1) if route else batch[k] for k in TARGET_KEYS}
    metric = batch.get("metric")
    if metric is not None and route:
        metric = {k: v.flatten(0, 1) if torch.is_tensor(v) else v for k, v in metric.items()}
    out["metric"] = metric
    out["route"] = route
    return out


__all__ = ["LADY", "LADYState", "SCORE_NAMES", "SCORE_TERMS", "predicted_pdms"]
