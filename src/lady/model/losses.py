"""Training losses: DiffusionDrive's plus score and map distillation
from the rule-based PDM scorer (iPad-style)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
import torch.nn.functional as F

from lady.model.diffusion import MAP_NAMES, SCORE_NAMES, SCORE_TERMS

DEFAULT_LOSS_WEIGHTS = {
    "trajectory": 12.0,  # on the per-layer sum of the two terms below
    "trajectory_cls": 10.0,
    "trajectory_l1": 8.0,
    "agent_class": 10.0,
    "agent_box": 1.0,
    "agent_prediction": 1.0,  # L1 of the matched agents' future displacements (lady.model.prediction)
    "bev_semantic": 14.0,
    "score": 1.0,
    "map": 1.0,
    # Squared error of the ego's own velocity and acceleration (status entries 4-7 of the current frame, in
    # units of 5 m/s and 1 m/s²) read from the fused BEV tokens alone (EgoMotionHead). 0 = no head. With
    # status_kinematics=false the planner has to see these in its frames.
    "ego_motion": 0.0,
    # L1 (m/s) of the agents' velocity on the BEV grid (BEVMotionHead, lady.model.prediction.motion_targets),
    # over the pixels their boxes cover. 0 = no head. A dense target that only history answers beyond the
    # layout's prior; needs the metric record's object boxes.
    "bev_motion": 0.0,
}


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0):
    """Mean sigmoid focal loss (RetinaNet) over all elements."""
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (alpha_t * loss).mean()


def anchor_distances(anchors: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
    """Mean L2 (m) over the poses between every anchor (K, 8, 2) and the GT (N, 8, >=2) -> (N, K)."""
    return (anchors[None] - trajectory[:, None, :, :2]).norm(dim=-1).mean(-1)


def nearest_anchor(anchors: torch.Tensor, trajectory: torch.Tensor) -> torch.Tensor:
    """The positive mode: the anchor (K, 8, 2) with the smallest mean L2 to the GT (N, 8, >=2) -> (N,)."""
    return anchor_distances(anchors, trajectory).argmin(dim=1)


CLS_LOSSES = ("focal", "soft_ce")


def soft_mode_targets(anchors: torch.Tensor, trajectory: torch.Tensor, temperature: float) -> torch.Tensor:
    """Hydra-MDP's imitation target: softmax over the modes of -d² / temperature, d the mean L2 (m) between
    each anchor (K, 8, 2) and the GT (N, 8, >=2) -> (N, K), rows summing to one."""
    return _soft_targets(anchor_distances(anchors, trajectory), temperature)


def _soft_targets(dist: torch.Tensor, temperature: float) -> torch.Tensor:
    return torch.softmax(-(dist**2) / temperature, dim=1)


def trajectory_loss(
    layers: list[dict],
    trajectory: torch.Tensor,
    anchors: torch.Tensor,
    w: Mapping[str, float],
    cls_loss: str = "focal",
    cls_temperature: float = 1.0,
):
    """Classification of the modes + L1 on the positive mode's (8, 3) prediction, summed over layers.

    ``cls_loss="focal"`` (DiffusionDrive): a sigmoid focal loss against the positive mode's one-hot.
    ``"soft_ce"`` (Hydra-MDP): cross-entropy of the softmax over the modes against ``soft_mode_targets``,
    so the modes compete for the plan and a near miss costs less than a far one."""
    if cls_loss not in CLS_LOSSES:
        raise ValueError(f"cls_loss must be one of {CLS_LOSSES}, got {cls_loss!r}")
    dist = anchor_distances(anchors, trajectory)  # (N, K)
    pos = dist.argmin(dim=1)  # (N,) the positive mode, as nearest_anchor
    rows = torch.arange(trajectory.shape[0], device=trajectory.device)
    soft = _soft_targets(dist, cls_temperature) if cls_loss == "soft_ce" else None
    cls = l1 = trajectory.new_zeros(())
    for out in layers:
        if soft is None:
            onehot = F.one_hot(pos, out["confidence"].shape[1]).to(out["confidence"].dtype)
            cls = cls + sigmoid_focal_loss(out["confidence"], onehot)
        else:
            cls = cls + F.cross_entropy(out["confidence"], soft.to(out["confidence"].dtype))
        l1 = l1 + F.l1_loss(out["candidates"][rows, pos], trajectory)
    return cls, l1, w["trajectory_cls"] * cls + w["trajectory_l1"] * l1


@torch.no_grad()
def hungarian_match(
    pred_states: torch.Tensor,
    pred_logits: torch.Tensor,
    gt_states: torch.Tensor,
    gt_valid: torch.Tensor,
    class_weight: float,
    box_weight: float,
) -> torch.Tensor:
    """Transfuser's DETR matching. Returns (N, A) indices: prediction perm[i] pairs with GT slot i."""
    from scipy.optimize import linear_sum_assignment  # seconds to import; a planner that only plans skips it

    target = gt_valid.float()
    # ce[n, p, g]: BCE of prediction p's logit against GT slot g's label.
    logit = pred_logits[:, :, None].expand(-1, -1, target.shape[1])
    ce = F.binary_cross_entropy_with_logits(logit, target[:, None].expand_as(logit), reduction="none")
    l1 = (pred_states[:, :, None, :2] - gt_states[:, None, :, :2]).abs().sum(-1) * target[
        :, None
    ]  # (N, P, G)
    cost = (class_weight * ce + box_weight * l1).cpu().numpy()
    pred_idx = torch.empty(target.shape, dtype=torch.long)
    for n, c in enumerate(cost):
        rows, cols = linear_sum_assignment(c)
        pred_idx[n, torch.as_tensor(cols)] = torch.as_tensor(rows)
    return pred_idx.to(pred_states.device)


def agent_loss(
    pred_states: torch.Tensor,
    pred_logits: torch.Tensor,
    gt_states: torch.Tensor,
    gt_valid: torch.Tensor,
    w: Mapping[str, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Box L1 (sum over 5 dims, valid GT, / number of GT boxes), class BCE (mean) and the matching
    perm (N, A) they used (prediction ``perm[n, i]`` pairs with GT slot i)."""
    perm = hungarian_match(pred_states, pred_logits, gt_states, gt_valid, w["agent_class"], w["agent_box"])
    states = torch.gather(pred_states, 1, perm[..., None].expand(-1, -1, pred_states.shape[-1]))  # (N, A, 5)
    logits = torch.gather(pred_logits, 1, perm)  # (N, A)
    valid = gt_valid.float()
    box = (F.l1_loss(states, gt_states, reduction="none").sum(-1) * valid).sum() / valid.sum().clamp(min=1)
    cls = F.binary_cross_entropy_with_logits(logits, valid)
    return box, cls, perm


def check_scorer(scorer: Callable, score_terms: tuple[str, ...]) -> str:
    """The NAVSIM version of ``scorer`` (its ``version``, v1 when it has none); raises unless it is the one
    whose terms the score head predicts."""
    version = getattr(scorer, "version", "v1")
    head = next((v for v, names in SCORE_TERMS.items() if tuple(score_terms) == names), None)
    if version != head:
        raise ValueError(
            f"distillation: the scorer is NAVSIM {version} but the score head predicts {head}'s terms "
            f"{tuple(score_terms)}; set model.scorer.version (it sets the head, the teacher and the "
            "validation metric) or build the model with score_version matching PDMScorer(version=...)"
        )
    return version


def distillation_loss(
    layers: list[dict],
    metric: Mapping,
    scorer: Callable,
    score_terms: tuple[str, ...] = SCORE_NAMES,
    human: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """BCE of each layer's predicted sub-scores (``score_terms``, the head's outputs in order) and on-road /
    on-route logits against the scorer's values for that layer's (detached) candidates.

    A v2 scorer's teacher applies the human filter against ``human`` (N, 8, 3), the logged plan, when
    given, as EPDMS is evaluated (a term the logged drive fails counts as passed)."""
    version = check_scorer(scorer, score_terms)
    m = layers[0]["candidates"].shape[1]
    candidates = torch.cat([out["candidates"].detach() for out in layers], dim=1)  # (N, layers*M, 8, 3)
    with torch.no_grad():
        if version == "v2" and human is not None:
            target = scorer(candidates, metric, human=human.float())
        else:
            target = scorer(candidates, metric)
    score = map_ = candidates.new_zeros(())
    for i, out in enumerate(layers):
        sl = slice(i * m, (i + 1) * m)
        teacher = torch.stack([target[k][:, sl].float() for k in score_terms], dim=-1)  # (N, M, S)
        score = score + F.binary_cross_entropy_with_logits(out["scores"], teacher.clamp(0, 1))
        for k in MAP_NAMES:
            map_ = map_ + F.binary_cross_entropy_with_logits(out[k], target[k][:, sl].float().clamp(0, 1))
    return score, map_
