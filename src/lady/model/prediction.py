"""Agent prediction: the paper's head forecasting the matched agents' future states.

Each agent query (the ones the detection head turns into boxes) also predicts where its agent will be
over the planning horizon: the displacement (dx, dy) of its centre from the current position at
0.5 s, 1 s, ... 4 s, in the ego frame of the current token. The targets come from the metric record's
10 Hz object boxes (``objects`` (64, 50, 5), the NAVSIM metric cache's equivalent where present):
every ground-truth agent box is paired with the metric object nearest its centre at t = 0 (within
``match_m``), and that object's boxes at steps 5, 10, ..., 40 give the future. A predicted agent is
supervised through the detection head's Hungarian matching, so prediction p's future is compared with
the future of the GT box it detects.

Velocities of other agents are only observable across frames; this is the most direct supervision
of the temporal fusion.

    head = AgentPredictionHead(d_model=64, hidden=256)
    future = head(agents)                                      # (N, 30, 8, 2)
    target, valid = prediction_targets(gt_states, gt_valid, metric)   # (N, 30, 8, 2), (N, 30, 8)
    l1, ade = prediction_loss(future, perm, target, valid)
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from lady.data.schema import NUM_POSES

# Indices of the 0.5 s poses among the metric record's 41 states at 10 Hz (t = 0, 0.1, ... 4 s).
PREDICTION_STEPS = tuple(range(5, 41, 5))
MATCH_M = 1.0  # a GT box and a metric object are the same agent when their centres are this close


class AgentPredictionHead(nn.Module):
    """MLP from each agent query to its future displacements. (N, A, D) -> (N, A, 8, 2) metres.

    The last layer is zero-initialised: the head starts by predicting a standing agent, the
    right answer for parked cars and a neutral one for the rest.
    """

    def __init__(self, d_model: int, hidden: int, scale_m: float = 10.0):
        super().__init__()
        self.scale_m = scale_m  # outputs are in units of 10 m so that the MLP works near unit scale
        self.net = nn.Sequential(
            nn.Linear(d_model, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, NUM_POSES * 2),
        )
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, agents: torch.Tensor) -> torch.Tensor:
        n, a = agents.shape[:2]
        return self.net(agents).view(n, a, NUM_POSES, 2) * self.scale_m  # (N, A, 8, 2)


@torch.no_grad()
def prediction_targets(
    gt_states: torch.Tensor,
    gt_valid: torch.Tensor,
    metric: Mapping[str, torch.Tensor],
    match_m: float = MATCH_M,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Future displacement of every GT agent box from the metric record's object boxes.

    gt_states (N, A, 5) boxes (x, y, heading, length, width), gt_valid (N, A) bool, metric with
    ``objects`` (N, O, S, 5) and ``objects_valid`` (N, O, S), S >= 41 states. Returns target (N, A, 8, 2)
    = the matched object's centre at 0.5 ... 4 s minus its centre at t = 0, and valid (N, A, 8): a valid
    GT box with a metric object within ``match_m`` at t = 0 that still exists at that step.
    """
    objects = metric["objects"].to(gt_states.device).float()  # (N, O, S, 5)
    exists = metric["objects_valid"].to(gt_states.device).bool()  # (N, O, S)
    dist = (gt_states[:, :, None, :2].float() - objects[:, None, :, 0, :2]).norm(dim=-1)  # (N, A, O)
    dist = dist.masked_fill(~exists[:, None, :, 0], float("inf"))
    nearest, idx = dist.min(dim=-1)  # (N, A)
    matched = gt_valid.bool() & (nearest < match_m)
    steps = torch.as_tensor(PREDICTION_STEPS, device=objects.device)
    rows = torch.arange(objects.shape[0], device=objects.device)[:, None]  # (N, 1)
    picked = objects[rows, idx]  # (N, A, S, 5)
    target = picked[:, :, steps, :2] - picked[:, :, :1, :2]  # (N, A, 8, 2)
    valid = exists[rows, idx][:, :, steps] & matched[..., None]  # (N, A, 8)
    return target, valid


def prediction_loss(
    future: torch.Tensor, perm: torch.Tensor, target: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """L1 (summed over x, y, mean over valid steps) and ADE (mean L2 over valid steps, no grad).

    future (N, P, 8, 2) predictions, perm (N, A) the detection matching (prediction ``perm[n, i]``
    detects GT slot i), target (N, A, 8, 2), valid (N, A, 8). Both are 0 when nothing is valid.
    """
    paired = torch.gather(future, 1, perm[:, :, None, None].expand(-1, -1, *future.shape[2:]))  # (N, A, 8, 2)
    mask = valid.float()
    count = mask.sum().clamp(min=1)
    l1 = ((paired - target).abs().sum(-1) * mask).sum() / count
    with torch.no_grad():
        ade = ((paired - target).norm(dim=-1) * mask).sum() / count
    return l1, ade


# ---------------------------------------------------------------------------------------------
# Dense agent motion on the BEV grid
# ---------------------------------------------------------------------------------------------
# The agent queries learn boxes DETR-style, which at the reference recipe's 1,044 steps has not
# converged (docs/results.md: box L1 ~8.5, future ADE ~9 m), so their futures give the temporal fusion
# almost no signal. A dense target converges like the BEV semantics do: every BEV pixel covered by an
# agent's box regresses that agent's velocity, which one frame shows only through the layout.

# The velocity is the displacement from state 0 to the first predicted pose's state (5: 0.5 s at 10 Hz).
MOTION_STEP = PREDICTION_STEPS[0]
MOTION_DT_S = MOTION_STEP / 10


@torch.no_grad()
def motion_targets(
    metric: Mapping[str, torch.Tensor],
    bev_hw: tuple[int, int],
    pixel_m: float,
    ego_velocity: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocity (vx, vy) in m/s, ego frame, of the agent whose box covers each BEV pixel.

    With ``ego_velocity`` (N, 2) (the status's vx, vy) the velocity is relative to the ego's: how the agent
    moves in the ego's frame, what consecutive frames show directly (a standing car moves at minus the
    ego's speed, a car followed at the ego's speed stands still); without it, over the ground.

    metric with ``objects`` (N, O, S, 5) boxes (x, y, heading, length, width) in the current ego frame and
    ``objects_valid`` (N, O, S). The grid is the BEV semantic map's: pixel (r, c) has its centre at
    x = (r + 0.5) * pixel_m, y = (c + 0.5 - W / 2) * pixel_m. Returns target (N, 2, H, W) and occupied
    (N, H, W) bool: inside the t = 0 box of an object that still exists 0.5 s later (where boxes overlap,
    the one listed last).
    """
    objects = metric["objects"].float()
    exists = metric["objects_valid"].bool()
    h, w = bev_hw
    device = objects.device
    x = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) * pixel_m
    y = (torch.arange(w, device=device, dtype=torch.float32) + 0.5 - w / 2) * pixel_m
    now = objects[:, :, 0]  # (N, O, 5)
    dx = x[None, None, :, None] - now[..., 0, None, None]  # (N, O, H, 1)
    dy = y[None, None, None, :] - now[..., 1, None, None]  # (N, O, 1, W)
    cos, sin = now[..., 2].cos()[..., None, None], now[..., 2].sin()[..., None, None]
    along = dx * cos + dy * sin  # (N, O, H, W): the pixel in the box's frame
    across = -dx * sin + dy * cos
    moving = exists[:, :, 0] & exists[:, :, MOTION_STEP]  # (N, O)
    inside = (
        (along.abs() <= now[..., 3, None, None] / 2)
        & (across.abs() <= now[..., 4, None, None] / 2)
        & moving[..., None, None]
    )  # (N, O, H, W)
    occupied = inside.any(dim=1)
    o = objects.shape[1]
    order = torch.arange(1, o + 1, device=device).view(1, o, 1, 1)
    which = (inside * order).argmax(dim=1)  # (N, H, W): the last covering object (0 where none)
    velocity = (objects[:, :, MOTION_STEP, :2] - now[..., :2]) / MOTION_DT_S  # (N, O, 2)
    if ego_velocity is not None:
        velocity = velocity - ego_velocity.to(velocity)[:, None, :2]
    target = torch.gather(velocity, 1, which.flatten(1)[..., None].expand(-1, -1, 2))  # (N, H*W, 2)
    target = target.transpose(1, 2).reshape(-1, 2, h, w) * occupied[:, None]
    return target, occupied


def motion_loss(
    pred: torch.Tensor, target: torch.Tensor, occupied: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """L1 (m/s, summed over vx, vy) over the occupied pixels, and the same for a predictor of standing
    agents (no grad; the reference the first is read against). Both 0 when no pixel is occupied."""
    mask = occupied[:, None].float()
    count = occupied.sum().clamp(min=1)
    l1 = ((pred - target).abs() * mask).sum() / count
    with torch.no_grad():
        standing = (target.abs() * mask).sum() / count
    return l1, standing
