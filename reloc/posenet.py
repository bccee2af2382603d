"""PoseNet (Kendall et al. 2015): GoogLeNet whose three classifiers become pose regressors.

Heads (each regresses a position ``xyz`` (3) and a quaternion ``q`` (4, w x y z)):

* ``aux1`` on inception4a and ``aux2`` on inception4d: adaptive avgpool 4x4 -> 1x1 conv 128 ->
  FC 1024 -> dropout 0.7 -> xyz, q (same ``conv``/``fc1`` names as torchvision's aux heads);
* ``head`` on inception5b: adaptive avgpool 1x1 -> FC 2048 -> dropout 0.5 -> xyz, q.

At evaluation only ``head`` runs. Pooling is adaptive, so crops of 64 px and up work.

Every head's position is ``xyz_m = position_scale_m * fc_xyz(x)`` with a fixed per-axis scale (a
buffer saved with the weights, set by training to the spread of the training positions): the
loss stays in metres while the layer regresses values of order one, which Adam's per-parameter
steps of about ``lr`` reach in a few hundred steps even on a drive hundreds of metres long.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fusionloc.reloc.googlenet import BasicConv2d, GoogLeNetTrunk

HEAD_NAMES = ("aux1", "aux2", "final")
MIN_CROP_PX = 64


class PoseAux(nn.Module):
    """Auxiliary pose regressor: avgpool 4x4 -> 1x1 conv 128 -> FC 1024 -> dropout -> xyz, q."""

    def __init__(self, in_channels: int, dropout: float = 0.7) -> None:
        super().__init__()
        self.conv = BasicConv2d(in_channels, 128, kernel_size=1)
        self.fc1 = nn.Linear(2048, 1024)
        self.dropout = nn.Dropout(p=dropout)
        self.fc_xyz = nn.Linear(1024, 3)
        self.fc_q = nn.Linear(1024, 4)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.flatten(self.conv(nn.functional.adaptive_avg_pool2d(x, (4, 4))), 1)
        x = self.dropout(nn.functional.relu(self.fc1(x), inplace=True))
        return self.fc_xyz(x), self.fc_q(x)


class PoseFinal(nn.Module):
    """Final pose regressor: global avgpool -> FC 2048 -> dropout -> xyz, q."""

    def __init__(self, in_channels: int = 1024, dropout: float = 0.5) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_channels, 2048)
        self.dropout = nn.Dropout(p=dropout)
        self.fc_xyz = nn.Linear(2048, 3)
        self.fc_q = nn.Linear(2048, 4)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.flatten(nn.functional.adaptive_avg_pool2d(x, (1, 1)), 1)
        x = self.dropout(nn.functional.relu(self.fc1(x), inplace=True))
        return self.fc_xyz(x), self.fc_q(x)


class PoseNet(GoogLeNetTrunk):
    """GoogLeNet trunk (3 or 4 input channels) with two auxiliary and one final pose head.

    ``forward(images (B,C,H,W))`` returns, in training, a list of ``(xyz (B,3), q (B,4))`` for
    ``HEAD_NAMES``; in eval mode only the final ``(xyz, q)``.
    """

    def __init__(self, in_channels: int = 4, dropout_aux: float = 0.7, dropout: float = 0.5) -> None:
        super().__init__(in_channels)
        self.aux1 = PoseAux(512, dropout_aux)
        self.aux2 = PoseAux(528, dropout_aux)
        self.head = PoseFinal(1024, dropout)
        self.position_scale_m: Tensor
        self.register_buffer("position_scale_m", torch.ones(3))

    def set_position_scale(self, scale_m: Tensor) -> None:
        """Set the per-axis position scale (3,) in metres; values must be positive."""
        scale_m = torch.as_tensor(scale_m, dtype=self.position_scale_m.dtype).reshape(3)
        if not bool((scale_m > 0).all()):
            raise ValueError(f"position scale must be positive, got {scale_m.tolist()}")
        self.position_scale_m.copy_(scale_m)

    def _scaled(self, pose: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        return pose[0] * self.position_scale_m, pose[1]

    def forward(self, x: Tensor) -> list[tuple[Tensor, Tensor]] | tuple[Tensor, Tensor]:
        x4a, x4d, x5b = self.trunk(x)
        final = self._scaled(self.head(x5b))
        if not self.training:
            return final
        return [self._scaled(self.aux1(x4a)), self._scaled(self.aux2(x4d)), final]
