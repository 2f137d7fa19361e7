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
