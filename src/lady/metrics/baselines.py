"""Floor planners every report compares against, scored with the same PDMScorer as LADY.

    plan = ConstantVelocityPlanner()(batch["status"][:, -1])        # (B, 8) -> (B, 8, 3)
    mlp = EgoStatusMLP(); mlp.fit(status, trajectories, epochs=50)   # NAVSIM's ego-status MLP
    plan = mlp(status)

Both read only the status vector [cmd_left, cmd_straight, cmd_right, cmd_unknown, vx, vy, ax, ay]
(schema.NUM_STATUS). NAVSIM's ego-status MLP scores 65.6 PDMS on navtest.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lady.data.schema import FRAME_INTERVAL_S, NUM_POSES, NUM_STATUS


def _check_status(status: Tensor) -> None:
    if status.ndim != 2 or status.shape[-1] != NUM_STATUS:
        raise ValueError(
            f"status must be (B, {NUM_STATUS}) = [command one-hot (4), vx, vy, ax, ay], "
            f"got {tuple(status.shape)}; "
            "for a history (B, T, 8) pass status[:, -1]"
        )


class ConstantVelocityPlanner(nn.Module):
    """NAVSIM's ConstantVelocityAgent: drive straight ahead at the current speed |(vx, vy)|.

    forward(status (B, 8)) -> (B, 8, 3) poses (x, y, heading) at t = 0.5 ... 4 s in the ego frame.
    """

    def __init__(self, num_poses: int = NUM_POSES, interval_s: float = FRAME_INTERVAL_S) -> None:
        super().__init__()
        self.register_buffer("times", torch.arange(1, num_poses + 1) * interval_s, persistent=False)

    def forward(self, status: Tensor) -> Tensor:
        _check_status(status)
        speed = torch.linalg.vector_norm(status[:, 4:6], dim=-1)  # (B,)
        x = speed[:, None] * self.times.to(status)  # (B, P)
        zeros = torch.zeros_like(x)
        return torch.stack([x, zeros, zeros], dim=-1)


class EgoStatusMLP(nn.Module):
    """NAVSIM's ego-status MLP: status (B, 8) -> (B, 8, 3) through two hidden layers of 512 with ReLU."""

    def __init__(self, hidden: int = 512, num_poses: int = NUM_POSES) -> None:
        super().__init__()
        self.num_poses = num_poses
        self.net = nn.Sequential(
            nn.Linear(NUM_STATUS, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, num_poses * 3),
        )

    def forward(self, status: Tensor) -> Tensor:
        _check_status(status)
        return self.net(status).view(-1, self.num_poses, 3)

    def fit(
        self,
        status: Tensor,
        trajectories: Tensor,
        epochs: int = 50,
        lr: float = 1e-3,
        batch_size: int = 256,
        seed: int = 0,
    ) -> list[float]:
        """Train with NAVSIM's L1 loss on all 24 values and Adam; returns the mean loss of each epoch.

        status (N, 8), trajectories (N, 8, 3). Deterministic for a given seed.
        """
        _check_status(status)
        if trajectories.shape != (status.shape[0], self.num_poses, 3):
            raise ValueError(
                f"trajectories must be ({status.shape[0]}, {self.num_poses}, 3) to match status, "
                f"got {tuple(trajectories.shape)}"
            )
        generator = torch.Generator().manual_seed(seed)
        optimiser = torch.optim.Adam(self.parameters(), lr=lr)
        device = next(self.parameters()).device
        status, trajectories = status.float().to(device), trajectories.float().to(device)
        history = []
        self.train()
        for _ in range(epochs):
            order = torch.randperm(status.shape[0], generator=generator).to(device)
            total = 0.0
            for start in range(0, len(order), batch_size):
                idx = order[start : start + batch_size]
                loss = nn.functional.l1_loss(self(status[idx]), trajectories[idx])
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                total += loss.item() * len(idx)
            history.append(total / len(order))
        self.eval()
        return history
