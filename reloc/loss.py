"""PoseNet loss (Kendall et al. 2015, eq. 2) with fixed beta or learned weights (Kendall & Cipolla 2017)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

HEAD_WEIGHTS = (0.3, 0.3, 1.0)  # aux1, aux2, final (Kendall et al. 2015, sec. 3)
INIT_S_X = 0.0  # Kendall & Cipolla 2017, sec. 3.3: s_x = 0, s_q = -3
INIT_S_Q = -3.0


def position_error(xyz_pred: Tensor, xyz_true: Tensor) -> Tensor:
    """Mean over the batch of ||x^ - x||_2 (inputs (B,3))."""
    return torch.linalg.vector_norm(xyz_pred - xyz_true, dim=1).mean()


def quaternion_error(q_pred: Tensor, q_true: Tensor) -> Tensor:
    """Mean over the batch of min(||q^/||q^|| - q||_2, ||q^/||q^|| + q||_2) with ``q_true`` unit (inputs
    (B,4)): q and -q are the same rotation, and a label kept on the w >= 0 hemisphere flips sign where
    the camera's rotation angle passes 180° (a heading of -90° for a level camera), so the plain
    distance would ask the network for a jump there."""
    q_unit = q_pred / torch.linalg.vector_norm(q_pred, dim=1, keepdim=True).clamp_min(1e-8)
    return torch.minimum(torch.linalg.vector_norm(q_unit - q_true, dim=1),
                         torch.linalg.vector_norm(q_unit + q_true, dim=1)).mean()


class PoseLoss(nn.Module):
    """Sum over heads of weight_h * L_h.

    Fixed: L = L_x + beta * L_q (PoseNet eq. 2). Learned (``learn_weights``):
    L = exp(-s_x) L_x + s_x + exp(-s_q) L_q + s_q with trainable ``s_x``, ``s_q`` shared by the heads.
    """

    def __init__(self, beta: float = 500.0, learn_weights: bool = False,
                 head_weights: tuple[float, ...] = HEAD_WEIGHTS) -> None:
        super().__init__()
        self.beta = float(beta)
        self.learn_weights = learn_weights
        self.head_weights = tuple(head_weights)
        if learn_weights:
            self.s_x = nn.Parameter(torch.tensor(INIT_S_X))
            self.s_q = nn.Parameter(torch.tensor(INIT_S_Q))

    def head_loss(self, xyz_pred: Tensor, q_pred: Tensor, xyz_true: Tensor, q_true: Tensor) -> Tensor:
        l_x = position_error(xyz_pred, xyz_true)
        l_q = quaternion_error(q_pred, q_true)
        if self.learn_weights:
            return torch.exp(-self.s_x) * l_x + self.s_x + torch.exp(-self.s_q) * l_q + self.s_q
        return l_x + self.beta * l_q

    def forward(self, outputs: list[tuple[Tensor, Tensor]], xyz_true: Tensor,
                q_true: Tensor) -> tuple[Tensor, list[Tensor]]:
        """(total loss, per-head losses) for the heads' ``(xyz, q)`` outputs."""
        if len(outputs) != len(self.head_weights):
            raise ValueError(f"outputs: expected {len(self.head_weights)} heads, got {len(outputs)}")
        per_head = [self.head_loss(xyz, q, xyz_true, q_true) for xyz, q in outputs]
        total = per_head[0] * self.head_weights[0]
        for w, h in zip(self.head_weights[1:], per_head[1:], strict=True):
            total = total + w * h
        return total, per_head
