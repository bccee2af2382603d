"""GoogLeNet (Inception v1, Szegedy et al. 2015) in plain torch, named as torchvision's ``googlenet``.

Module and parameter names and shapes follow ``torchvision.models.googlenet(aux_logits=True)``,
so a torchvision-format state dict (e.g. ImageNet weights) loads with
:func:`load_torchvision_weights`. As in torchvision, the "5x5" branch of every inception
module uses a 3x3 convolution (``branch3``), and every convolution is followed by batch norm
(eps 0.001) and ReLU. ``in_channels`` is 3 (RGB) or 4 (RGB + range).
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import Tensor, nn

from fusionloc.errors import TrainingError

# (in, 1x1, 3x3 reduce, 3x3, "5x5" reduce, "5x5", pool proj) -- Szegedy et al. 2015, Table 1.
INCEPTION_CONFIG = {
    "inception3a": (192, 64, 96, 128, 16, 32, 32),
    "inception3b": (256, 128, 128, 192, 32, 96, 64),
    "inception4a": (480, 192, 96, 208, 16, 48, 64),
    "inception4b": (512, 160, 112, 224, 24, 64, 64),
    "inception4c": (512, 128, 128, 256, 24, 64, 64),
    "inception4d": (512, 112, 144, 288, 32, 64, 64),
    "inception4e": (528, 256, 160, 320, 32, 128, 128),
    "inception5a": (832, 256, 160, 320, 32, 128, 128),
    "inception5b": (832, 384, 192, 384, 48, 128, 128),
}
CLASSIFIER_PREFIXES = ("fc.", "aux1.fc2.", "aux2.fc2.")


class BasicConv2d(nn.Module):
    """Conv (no bias) -> BatchNorm (eps 0.001) -> ReLU."""

    def __init__(self, in_channels: int, out_channels: int, **kwargs: Any) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, bias=False, **kwargs)
        self.bn = nn.BatchNorm2d(out_channels, eps=0.001)

    def forward(self, x: Tensor) -> Tensor:
        return nn.functional.relu(self.bn(self.conv(x)), inplace=True)


class Inception(nn.Module):
    """Four parallel branches concatenated along channels."""

    def __init__(self, in_channels: int, ch1x1: int, ch3x3red: int, ch3x3: int, ch5x5red: int, ch5x5: int,
                 pool_proj: int) -> None:
        super().__init__()
        self.branch1 = BasicConv2d(in_channels, ch1x1, kernel_size=1)
        self.branch2 = nn.Sequential(BasicConv2d(in_channels, ch3x3red, kernel_size=1),
                                     BasicConv2d(ch3x3red, ch3x3, kernel_size=3, padding=1))
        # torchvision uses a 3x3 kernel here (not the paper's 5x5); kept so its weights load.
        self.branch3 = nn.Sequential(BasicConv2d(in_channels, ch5x5red, kernel_size=1),
                                     BasicConv2d(ch5x5red, ch5x5, kernel_size=3, padding=1))
        self.branch4 = nn.Sequential(nn.MaxPool2d(kernel_size=3, stride=1, padding=1, ceil_mode=True),
                                     BasicConv2d(in_channels, pool_proj, kernel_size=1))

    def forward(self, x: Tensor) -> Tensor:
        return torch.cat([self.branch1(x), self.branch2(x), self.branch3(x), self.branch4(x)], 1)


class InceptionAux(nn.Module):
    """torchvision's auxiliary classifier: adaptive avgpool 4x4 -> 1x1 conv 128 -> FC 1024 -> FC classes."""

    def __init__(self, in_channels: int, num_classes: int, dropout: float = 0.7) -> None:
        super().__init__()
        self.conv = BasicConv2d(in_channels, 128, kernel_size=1)
        self.fc1 = nn.Linear(2048, 1024)
        self.fc2 = nn.Linear(1024, num_classes)
        self.dropout = nn.Dropout(p=dropout)

    def forward(self, x: Tensor) -> Tensor:
        x = torch.flatten(self.conv(nn.functional.adaptive_avg_pool2d(x, (4, 4))), 1)
        return self.fc2(self.dropout(nn.functional.relu(self.fc1(x), inplace=True)))


class GoogLeNetTrunk(nn.Module):
    """Inception v1 without heads (torchvision's layer names); subclasses add their heads on
    :meth:`trunk` outputs."""

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()
        if in_channels not in (3, 4):
            raise TrainingError(f"in_channels: expected 3 (rgb) or 4 (rgbd), got {in_channels}")
        self.in_channels = in_channels
        self.conv1 = BasicConv2d(in_channels, 64, kernel_size=7, stride=2, padding=3)
        self.maxpool1 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.conv2 = BasicConv2d(64, 64, kernel_size=1)
        self.conv3 = BasicConv2d(64, 192, kernel_size=3, padding=1)
        self.maxpool2 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        cfg = INCEPTION_CONFIG
        self.inception3a = Inception(*cfg["inception3a"])
        self.inception3b = Inception(*cfg["inception3b"])
        self.maxpool3 = nn.MaxPool2d(3, stride=2, ceil_mode=True)
        self.inception4a = Inception(*cfg["inception4a"])
        self.inception4b = Inception(*cfg["inception4b"])
        self.inception4c = Inception(*cfg["inception4c"])
        self.inception4d = Inception(*cfg["inception4d"])
        self.inception4e = Inception(*cfg["inception4e"])
        self.maxpool4 = nn.MaxPool2d(2, stride=2, ceil_mode=True)
        self.inception5a = Inception(*cfg["inception5a"])
        self.inception5b = Inception(*cfg["inception5b"])

    def trunk(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Feature maps after inception4a (512 ch), inception4d (528 ch) and inception5b (1024 ch)."""
        x = self.maxpool1(self.conv1(x))
        x = self.maxpool2(self.conv3(self.conv2(x)))
        x = self.maxpool3(self.inception3b(self.inception3a(x)))
        x4a = self.inception4a(x)
        x4d = self.inception4d(self.inception4c(self.inception4b(x4a)))
        x = self.maxpool4(self.inception4e(x4d))
        return x4a, x4d, self.inception5b(self.inception5a(x))



class GoogLeNet(GoogLeNetTrunk):
    """The trunk with torchvision's three classifiers (``aux1``, ``aux2`` when ``aux_logits``, ``fc``)."""

    def __init__(self, in_channels: int = 3, num_classes: int = 1000, aux_logits: bool = True,
                 dropout: float = 0.2, dropout_aux: float = 0.7) -> None:
        super().__init__(in_channels)
        if aux_logits:
            self.aux1 = InceptionAux(512, num_classes, dropout=dropout_aux)
            self.aux2 = InceptionAux(528, num_classes, dropout=dropout_aux)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.dropout = nn.Dropout(p=dropout)
        self.fc = nn.Linear(1024, num_classes)
        self.aux_logits = aux_logits

    def forward(self, x: Tensor) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """Class logits; in training with aux logits ``(logits, aux2, aux1)`` as torchvision."""
        x4a, x4d, x = self.trunk(x)
        logits = self.fc(self.dropout(torch.flatten(self.avgpool(x), 1)))
        if self.training and self.aux_logits:
            return logits, self.aux2(x4d), self.aux1(x4a)
        return logits


def read_state_dict(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Load a state dict file with ``weights_only=True`` (a file from elsewhere never runs code)."""
    from fusionloc.reloc.checkpoint import load_weights_only

    data = load_weights_only(path, "pretrained weights file")
    if isinstance(data, dict) and isinstance(data.get("state_dict"), dict):
        data = data["state_dict"]
    if not isinstance(data, dict) or not all(isinstance(v, Tensor) for v in data.values()):
        raise TrainingError(f"{path}: expected a mapping of parameter names to tensors")
    return data


def _adapt_conv1(weight: Tensor, in_channels: int) -> Tensor:
    """3 -> 4 channels: the range filter starts as the mean of the RGB filters."""
    if weight.shape[1] == 3 and in_channels == 4:
        return torch.cat([weight, weight.mean(dim=1, keepdim=True)], dim=1)
    return weight


def load_torchvision_weights(model: nn.Module, state_dict: dict[str, Tensor], source: str = "pretrained",
                             skip_prefixes: tuple[str, ...] = CLASSIFIER_PREFIXES) -> list[str]:
    """Copy a torchvision-format GoogLeNet state dict into ``model``; return the keys left at init.

    Keys starting with ``skip_prefixes`` (the classifiers) are ignored. A 3-channel ``conv1`` is
    adapted to a 4-channel model (range filter = mean of the RGB filters). Keys of the file that
    the model lacks, trunk keys the file lacks, and shape mismatches raise :class:`TrainingError`
    naming the keys.
    """
    own = model.state_dict()
    in_channels = getattr(model, "in_channels", 3)
    incoming = {k: v for k, v in state_dict.items() if not k.startswith(skip_prefixes)}
    if "conv1.conv.weight" in incoming:
        incoming["conv1.conv.weight"] = _adapt_conv1(incoming["conv1.conv.weight"], in_channels)
    unexpected = sorted(k for k in incoming if k not in own)
    mismatched = [f"{k} {tuple(state_dict[k].shape)} vs model {tuple(own[k].shape)}"
                  for k, v in incoming.items() if k in own and v.shape != own[k].shape]
    trunk_keys = [k for k in own if not k.startswith(("aux1.", "aux2.", "head.", "fc.", "position_scale_m"))]
    missing = [k for k in trunk_keys if k not in incoming]
    problems = []
    if mismatched:
        problems.append(f"shape mismatch in {len(mismatched)} keys: " + "; ".join(mismatched[:5]))
    if unexpected:
        problems.append(f"{len(unexpected)} unknown keys: " + ", ".join(unexpected[:5]))
    if missing:
        problems.append(f"{len(missing)} trunk keys missing: " + ", ".join(missing[:5]))
    if problems:
        raise TrainingError(f"{source}: not torchvision GoogLeNet weights for this model ({' | '.join(problems)})")
    model.load_state_dict(incoming, strict=False)
    return sorted(k for k in own if k not in incoming)
