"""GoogLeNet names/shapes against torchvision's, PoseNet heads, and loading torchvision weights."""

from __future__ import annotations

import pytest
import torch

from fusionloc.errors import TrainingError
from fusionloc.reloc.googlenet import GoogLeNet, load_torchvision_weights, read_state_dict
from fusionloc.reloc.posenet import PoseNet

# torchvision.models.googlenet(aux_logits=True, num_classes=1000).state_dict(): (name, shape) in order,
# written out from torchvision's architecture definition (BasicConv2d = conv without bias + bn).
TORCHVISION_GOOGLENET_SPEC = [
    ('conv1.conv.weight', (64, 3, 7, 7)),
    ('conv1.bn.weight', (64,)),
    ('conv1.bn.bias', (64,)),
    ('conv1.bn.running_mean', (64,)),
    ('conv1.bn.running_var', (64,)),
    ('conv1.bn.num_batches_tracked', ()),
    ('conv2.conv.weight', (64, 64, 1, 1)),
    ('conv2.bn.weight', (64,)),
    ('conv2.bn.bias', (64,)),
    ('conv2.bn.running_mean', (64,)),
    ('conv2.bn.running_var', (64,)),
    ('conv2.bn.num_batches_tracked', ()),
    ('conv3.conv.weight', (192, 64, 3, 3)),
    ('conv3.bn.weight', (192,)),
    ('conv3.bn.bias', (192,)),
    ('conv3.bn.running_mean', (192,)),
    ('conv3.bn.running_var', (192,)),
    ('conv3.bn.num_batches_tracked', ()),
    ('inception3a.branch1.conv.weight', (64, 192, 1, 1)),
    ('inception3a.branch1.bn.weight', (64,)),
    ('inception3a.branch1.bn.bias', (64,)),
    ('inception3a.branch1.bn.running_mean', (64,)),
    ('inception3a.branch1.bn.running_var', (64,)),
    ('inception3a.branch1.bn.num_batches_tracked', ()),
    ('inception3a.branch2.0.conv.weight', (96, 192, 1, 1)),
    ('inception3a.branch2.0.bn.weight', (96,)),
    ('inception3a.branch2.0.bn.bias', (96,)),
    ('inception3a.branch2.0.bn.running_mean', (96,)),
    ('inception3a.branch2.0.bn.running_var', (96,)),
    ('inception3a.branch2.0.bn.num_batches_tracked', ()),
    ('inception3a.branch2.1.conv.weight', (128, 96, 3, 3)),
    ('inception3a.branch2.1.bn.weight', (128,)),
    ('inception3a.branch2.1.bn.bias', (128,)),
    ('inception3a.branch2.1.bn.running_mean', (128,)),
    ('inception3a.branch2.1.bn.running_var', (128,)),
    ('inception3a.branch2.1.bn.num_batches_tracked', ()),
    ('inception3a.branch3.0.conv.weight', (16, 192, 1, 1)),
    ('inception3a.branch3.0.bn.weight', (16,)),
    ('inception3a.branch3.0.bn.bias', (16,)),
    ('inception3a.branch3.0.bn.running_mean', (16,)),
    ('inception3a.branch3.0.bn.running_var', (16,)),
    ('inception3a.branch3.0.bn.num_batches_tracked', ()),
    ('inception3a.branch3.1.conv.weight', (32, 16, 3, 3)),
    ('inception3a.branch3.1.bn.weight', (32,)),
    ('inception3a.branch3.1.bn.bias', (32,)),
    ('inception3a.branch3.1.bn.running_mean', (32,)),
    ('inception3a.branch3.1.bn.running_var', (32,)),
    ('inception3a.branch3.1.bn.num_batches_tracked', ()),
    ('inception3a.branch4.1.conv.weight', (32, 192, 1, 1)),
    ('inception3a.branch4.1.bn.weight', (32,)),
    ('inception3a.branch4.1.bn.bias', (32,)),
    ('inception3a.branch4.1.bn.running_mean', (32,)),
    ('inception3a.branch4.1.bn.running_var', (32,)),
    ('inception3a.branch4.1.bn.num_batches_tracked', ()),
    ('inception3b.branch1.conv.weight', (128, 256, 1, 1)),
    ('inception3b.branch1.bn.weight', (128,)),
    ('inception3b.branch1.bn.bias', (128,)),
    ('inception3b.branch1.bn.running_mean', (128,)),
    ('inception3b.branch1.bn.running_var', (128,)),
    ('inception3b.branch1.bn.num_batches_tracked', ()),
    ('inception3b.branch2.0.conv.weight', (128, 256, 1, 1)),
    ('inception3b.branch2.0.bn.weight', (128,)),
    ('inception3b.branch2.0.bn.bias', (128,)),
    ('inception3b.branch2.0.bn.running_mean', (128,)),
    ('inception3b.branch2.0.bn.running_var', (128,)),
    ('inception3b.branch2.0.bn.num_batches_tracked', ()),
    ('inception3b.branch2.1.conv.weight', (192, 128, 3, 3)),
    ('inception3b.branch2.1.bn.weight', (192,)),
    ('inception3b.branch2.1.bn.bias', (192,)),
    ('inception3b.branch2.1.bn.running_mean', (192,)),
    ('inception3b.branch2.1.bn.running_var', (192,)),
    ('inception3b.branch2.1.bn.num_batches_tracked', ()),
    ('inception3b.branch3.0.conv.weight', (32, 256, 1, 1)),
    ('inception3b.branch3.0.bn.weight', (32,)),
    ('inception3b.branch3.0.bn.bias', (32,)),
    ('inception3b.branch3.0.bn.running_mean', (32,)),
    ('inception3b.branch3.0.bn.running_var', (32,)),
    ('inception3b.branch3.0.bn.num_batches_tracked', ()),
    ('inception3b.branch3.1.conv.weight', (96, 32, 3, 3)),
    ('inception3b.branch3.1.bn.weight', (96,)),
    ('inception3b.branch3.1.bn.bias', (96,)),
    ('inception3b.branch3.1.bn.running_mean', (96,)),
    ('inception3b.branch3.1.bn.running_var', (96,)),
    ('inception3b.branch3.1.bn.num_batches_tracked', ()),
    ('inception3b.branch4.1.conv.weight', (64, 256, 1, 1)),
    ('inception3b.branch4.1.bn.weight', (64,)),
    ('inception3b.branch4.1.bn.bias', (64,)),
    ('inception3b.branch4.1.bn.running_mean', (64,)),
    ('inception3b.branch4.1.bn.running_var', (64,)),
    ('inception3b.branch4.1.bn.num_batches_tracked', ()),
    ('inception4a.branch1.conv.weight', (192, 480, 1, 1)),
    ('inception4a.branch1.bn.weight', (192,)),
    ('inception4a.branch1.bn.bias', (192,)),
    ('inception4a.branch1.bn.running_mean', (192,)),
    ('inception4a.branch1.bn.running_var', (192,)),
    ('inception4a.branch1.bn.num_batches_tracked', ()),
    ('inception4a.branch2.0.conv.weight', (96, 480, 1, 1)),
    ('inception4a.branch2.0.bn.weight', (96,)),
    ('inception4a.branch2.0.bn.bias', (96,)),
    ('inception4a.branch2.0.bn.running_mean', (96,)),
    ('inception4a.branch2.0.bn.running_var', (96,)),
    ('inception4a.branch2.0.bn.num_batches_tracked', ()),
    ('inception4a.branch2.1.conv.weight', (208, 96, 3, 3)),
    ('inception4a.branch2.1.bn.weight', (208,)),
    ('inception4a.branch2.1.bn.bias', (208,)),
    ('inception4a.branch2.1.bn.running_mean', (208,)),
    ('inception4a.branch2.1.bn.running_var', (208,)),
    ('inception4a.branch2.1.bn.num_batches_tracked', ()),
    ('inception4a.branch3.0.conv.weight', (16, 480, 1, 1)),
    ('inception4a.branch3.0.bn.weight', (16,)),
    ('inception4a.branch3.0.bn.bias', (16,)),
    ('inception4a.branch3.0.bn.running_mean', (16,)),
    ('inception4a.branch3.0.bn.running_var', (16,)),
    ('inception4a.branch3.0.bn.num_batches_tracked', ()),
    ('inception4a.branch3.1.conv.weight', (48, 16, 3, 3)),
    ('inception4a.branch3.1.bn.weight', (48,)),
    ('inception4a.branch3.1.bn.bias', (48,)),
    ('inception4a.branch3.1.bn.running_mean', (48,)),
    ('inception4a.branch3.1.bn.running_var', (48,)),
    ('inception4a.branch3.1.bn.num_batches_tracked', ()),
    ('inception4a.branch4.1.conv.weight', (64, 480, 1, 1)),
    ('inception4a.branch4.1.bn.weight', (64,)),
    ('inception4a.branch4.1.bn.bias', (64,)),
    ('inception4a.branch4.1.bn.running_mean', (64,)),
    ('inception4a.branch4.1.bn.running_var', (64,)),
    ('inception4a.branch4.1.bn.num_batches_tracked', ()),
    ('inception4b.branch1.conv.weight', (160, 512, 1, 1)),
    ('inception4b.branch1.bn.weight', (160,)),
    ('inception4b.branch1.bn.bias', (160,)),
    ('inception4b.branch1.bn.running_mean', (160,)),
    ('inception4b.branch1.bn.running_var', (160,)),
    ('inception4b.branch1.bn.num_batches_tracked', ()),
    ('inception4b.branch2.0.conv.weight', (112, 512, 1, 1)),
    ('inception4b.branch2.0.bn.weight', (112,)),
    ('inception4b.branch2.0.bn.bias', (112,)),
    ('inception4b.branch2.0.bn.running_mean', (112,)),
    ('inception4b.branch2.0.bn.running_var', (112,)),
    ('inception4b.branch2.0.bn.num_batches_tracked', ()),
    ('inception4b.branch2.1.conv.weight', (224, 112, 3, 3)),
    ('inception4b.branch2.1.bn.weight', (224,)),
    ('inception4b.branch2.1.bn.bias', (224,)),
    ('inception4b.branch2.1.bn.running_mean', (224,)),
    ('inception4b.branch2.1.bn.running_var', (224,)),
    ('inception4b.branch2.1.bn.num_batches_tracked', ()),
    ('inception4b.branch3.0.conv.weight', (24, 512, 1, 1)),
    ('inception4b.branch3.0.bn.weight', (24,)),
    ('inception4b.branch3.0.bn.bias', (24,)),
    ('inception4b.branch3.0.bn.running_mean', (24,)),
    ('inception4b.branch3.0.bn.running_var', (24,)),
    ('inception4b.branch3.0.bn.num_batches_tracked', ()),
    ('inception4b.branch3.1.conv.weight', (64, 24, 3, 3)),
    ('inception4b.branch3.1.bn.weight', (64,)),
    ('inception4b.branch3.1.bn.bias', (64,)),
    ('inception4b.branch3.1.bn.running_mean', (64,)),
    ('inception4b.branch3.1.bn.running_var', (64,)),
    ('inception4b.branch3.1.bn.num_batches_tracked', ()),
    ('inception4b.branch4.1.conv.weight', (64, 512, 1, 1)),
    ('inception4b.branch4.1.bn.weight', (64,)),
    ('inception4b.branch4.1.bn.bias', (64,)),
    ('inception4b.branch4.1.bn.running_mean', (64,)),
    ('inception4b.branch4.1.bn.running_var', (64,)),
    ('inception4b.branch4.1.bn.num_batches_tracked', ()),
    ('inception4c.branch1.conv.weight', (128, 512, 1, 1)),
    ('inception4c.branch1.bn.weight', (128,)),
    ('inception4c.branch1.bn.bias', (128,)),
    ('inception4c.branch1.bn.running_mean', (128,)),
    ('inception4c.branch1.bn.running_var', (128,)),
    ('inception4c.branch1.bn.num_batches_tracked', ()),
    ('inception4c.branch2.0.conv.weight', (128, 512, 1, 1)),
    ('inception4c.branch2.0.bn.weight', (128,)),
    ('inception4c.branch2.0.bn.bias', (128,)),
    ('inception4c.branch2.0.bn.running_mean', (128,)),
    ('inception4c.branch2.0.bn.running_var', (128,)),
    ('inception4c.branch2.0.bn.num_batches_tracked', ()),
    ('inception4c.branch2.1.conv.weight', (256, 128, 3, 3)),
    ('inception4c.branch2.1.bn.weight', (256,)),
    ('inception4c.branch2.1.bn.bias', (256,)),
    ('inception4c.branch2.1.bn.running_mean', (256,)),
    ('inception4c.branch2.1.bn.running_var', (256,)),
    ('inception4c.branch2.1.bn.num_batches_tracked', ()),
    ('inception4c.branch3.0.conv.weight', (24, 512, 1, 1)),
    ('inception4c.branch3.0.bn.weight', (24,)),
    ('inception4c.branch3.0.bn.bias', (24,)),
    ('inception4c.branch3.0.bn.running_mean', (24,)),
    ('inception4c.branch3.0.bn.running_var', (24,)),
    ('inception4c.branch3.0.bn.num_batches_tracked', ()),
    ('inception4c.branch3.1.conv.weight', (64, 24, 3, 3)),
    ('inception4c.branch3.1.bn.weight', (64,)),
    ('inception4c.branch3.1.bn.bias', (64,)),
    ('inception4c.branch3.1.bn.running_mean', (64,)),
    ('inception4c.branch3.1.bn.running_var', (64,)),
    ('inception4c.branch3.1.bn.num_batches_tracked', ()),
    ('inception4c.branch4.1.conv.weight', (64, 512, 1, 1)),
    ('inception4c.branch4.1.bn.weight', (64,)),
    ('inception4c.branch4.1.bn.bias', (64,)),
    ('inception4c.branch4.1.bn.running_mean', (64,)),
    ('inception4c.branch4.1.bn.running_var', (64,)),
    ('inception4c.branch4.1.bn.num_batches_tracked', ()),
    ('inception4d.branch1.conv.weight', (112, 512, 1, 1)),
    ('inception4d.branch1.bn.weight', (112,)),
    ('inception4d.branch1.bn.bias', (112,)),
    ('inception4d.branch1.bn.running_mean', (112,)),
    ('inception4d.branch1.bn.running_var', (112,)),
    ('inception4d.branch1.bn.num_batches_tracked', ()),
    ('inception4d.branch2.0.conv.weight', (144, 512, 1, 1)),
    ('inception4d.branch2.0.bn.weight', (144,)),
    ('inception4d.branch2.0.bn.bias', (144,)),
    ('inception4d.branch2.0.bn.running_mean', (144,)),
    ('inception4d.branch2.0.bn.running_var', (144,)),
    ('inception4d.branch2.0.bn.num_batches_tracked', ()),
    ('inception4d.branch2.1.conv.weight', (288, 144, 3, 3)),
    ('inception4d.branch2.1.bn.weight', (288,)),
    ('inception4d.branch2.1.bn.bias', (288,)),
    ('inception4d.branch2.1.bn.running_mean', (288,)),
    ('inception4d.branch2.1.bn.running_var', (288,)),
    ('inception4d.branch2.1.bn.num_batches_tracked', ()),
    ('inception4d.branch3.0.conv.weight', (32, 512, 1, 1)),
    ('inception4d.branch3.0.bn.weight', (32,)),
    ('inception4d.branch3.0.bn.bias', (32,)),
    ('inception4d.branch3.0.bn.running_mean', (32,)),
    ('inception4d.branch3.0.bn.running_var', (32,)),
    ('inception4d.branch3.0.bn.num_batches_tracked', ()),
    ('inception4d.branch3.1.conv.weight', (64, 32, 3, 3)),
    ('inception4d.branch3.1.bn.weight', (64,)),
    ('inception4d.branch3.1.bn.bias', (64,)),
    ('inception4d.branch3.1.bn.running_mean', (64,)),
    ('inception4d.branch3.1.bn.running_var', (64,)),
    ('inception4d.branch3.1.bn.num_batches_tracked', ()),
    ('inception4d.branch4.1.conv.weight', (64, 512, 1, 1)),
    ('inception4d.branch4.1.bn.weight', (64,)),
    ('inception4d.branch4.1.bn.bias', (64,)),
    ('inception4d.branch4.1.bn.running_mean', (64,)),
    ('inception4d.branch4.1.bn.running_var', (64,)),
    ('inception4d.branch4.1.bn.num_batches_tracked', ()),
    ('inception4e.branch1.conv.weight', (256, 528, 1, 1)),
    ('inception4e.branch1.bn.weight', (256,)),
    ('inception4e.branch1.bn.bias', (256,)),
    ('inception4e.branch1.bn.running_mean', (256,)),
    ('inception4e.branch1.bn.running_var', (256,)),
    ('inception4e.branch1.bn.num_batches_tracked', ()),
    ('inception4e.branch2.0.conv.weight', (160, 528, 1, 1)),
    ('inception4e.branch2.0.bn.weight', (160,)),
    ('inception4e.branch2.0.bn.bias', (160,)),
    ('inception4e.branch2.0.bn.running_mean', (160,)),
    ('inception4e.branch2.0.bn.running_var', (160,)),
    ('inception4e.branch2.0.bn.num_batches_tracked', ()),
    ('inception4e.branch2.1.conv.weight', (320, 160, 3, 3)),
    ('inception4e.branch2.1.bn.weight', (320,)),
    ('inception4e.branch2.1.bn.bias', (320,)),
    ('inception4e.branch2.1.bn.running_mean', (320,)),
    ('inception4e.branch2.1.bn.running_var', (320,)),
    ('inception4e.branch2.1.bn.num_batches_tracked', ()),
    ('inception4e.branch3.0.conv.weight', (32, 528, 1, 1)),
    ('inception4e.branch3.0.bn.weight', (32,)),
    ('inception4e.branch3.0.bn.bias', (32,)),
    ('inception4e.branch3.0.bn.running_mean', (32,)),
    ('inception4e.branch3.0.bn.running_var', (32,)),
    ('inception4e.branch3.0.bn.num_batches_tracked', ()),
    ('inception4e.branch3.1.conv.weight', (128, 32, 3, 3)),
    ('inception4e.branch3.1.bn.weight', (128,)),
    ('inception4e.branch3.1.bn.bias', (128,)),
    ('inception4e.branch3.1.bn.running_mean', (128,)),
    ('inception4e.branch3.1.bn.running_var', (128,)),
    ('inception4e.branch3.1.bn.num_batches_tracked', ()),
    ('inception4e.branch4.1.conv.weight', (128, 528, 1, 1)),
    ('inception4e.branch4.1.bn.weight', (128,)),
    ('inception4e.branch4.1.bn.bias', (128,)),
    ('inception4e.branch4.1.bn.running_mean', (128,)),
    ('inception4e.branch4.1.bn.running_var', (128,)),
    ('inception4e.branch4.1.bn.num_batches_tracked', ()),
    ('inception5a.branch1.conv.weight', (256, 832, 1, 1)),
    ('inception5a.branch1.bn.weight', (256,)),
    ('inception5a.branch1.bn.bias', (256,)),
    ('inception5a.branch1.bn.running_mean', (256,)),
    ('inception5a.branch1.bn.running_var', (256,)),
    ('inception5a.branch1.bn.num_batches_tracked', ()),
    ('inception5a.branch2.0.conv.weight', (160, 832, 1, 1)),
    ('inception5a.branch2.0.bn.weight', (160,)),
    ('inception5a.branch2.0.bn.bias', (160,)),
    ('inception5a.branch2.0.bn.running_mean', (160,)),
    ('inception5a.branch2.0.bn.running_var', (160,)),
    ('inception5a.branch2.0.bn.num_batches_tracked', ()),
    ('inception5a.branch2.1.conv.weight', (320, 160, 3, 3)),
    ('inception5a.branch2.1.bn.weight', (320,)),
    ('inception5a.branch2.1.bn.bias', (320,)),
    ('inception5a.branch2.1.bn.running_mean', (320,)),
    ('inception5a.branch2.1.bn.running_var', (320,)),
    ('inception5a.branch2.1.bn.num_batches_tracked', ()),
    ('inception5a.branch3.0.conv.weight', (32, 832, 1, 1)),
    ('inception5a.branch3.0.bn.weight', (32,)),
    ('inception5a.branch3.0.bn.bias', (32,)),
    ('inception5a.branch3.0.bn.running_mean', (32,)),
    ('inception5a.branch3.0.bn.running_var', (32,)),
    ('inception5a.branch3.0.bn.num_batches_tracked', ()),
    ('inception5a.branch3.1.conv.weight', (128, 32, 3, 3)),
    ('inception5a.branch3.1.bn.weight', (128,)),
    ('inception5a.branch3.1.bn.bias', (128,)),
    ('inception5a.branch3.1.bn.running_mean', (128,)),
    ('inception5a.branch3.1.bn.running_var', (128,)),
    ('inception5a.branch3.1.bn.num_batches_tracked', ()),
    ('inception5a.branch4.1.conv.weight', (128, 832, 1, 1)),
    ('inception5a.branch4.1.bn.weight', (128,)),
    ('inception5a.branch4.1.bn.bias', (128,)),
    ('inception5a.branch4.1.bn.running_mean', (128,)),
    ('inception5a.branch4.1.bn.running_var', (128,)),
    ('inception5a.branch4.1.bn.num_batches_tracked', ()),
    ('inception5b.branch1.conv.weight', (384, 832, 1, 1)),
    ('inception5b.branch1.bn.weight', (384,)),
    ('inception5b.branch1.bn.bias', (384,)),
    ('inception5b.branch1.bn.running_mean', (384,)),
    ('inception5b.branch1.bn.running_var', (384,)),
    ('inception5b.branch1.bn.num_batches_tracked', ()),
    ('inception5b.branch2.0.conv.weight', (192, 832, 1, 1)),
    ('inception5b.branch2.0.bn.weight', (192,)),
    ('inception5b.branch2.0.bn.bias', (192,)),
    ('inception5b.branch2.0.bn.running_mean', (192,)),
    ('inception5b.branch2.0.bn.running_var', (192,)),
    ('inception5b.branch2.0.bn.num_batches_tracked', ()),
    ('inception5b.branch2.1.conv.weight', (384, 192, 3, 3)),
    ('inception5b.branch2.1.bn.weight', (384,)),
    ('inception5b.branch2.1.bn.bias', (384,)),
    ('inception5b.branch2.1.bn.running_mean', (384,)),
    ('inception5b.branch2.1.bn.running_var', (384,)),
    ('inception5b.branch2.1.bn.num_batches_tracked', ()),
    ('inception5b.branch3.0.conv.weight', (48, 832, 1, 1)),
    ('inception5b.branch3.0.bn.weight', (48,)),
    ('inception5b.branch3.0.bn.bias', (48,)),
    ('inception5b.branch3.0.bn.running_mean', (48,)),
    ('inception5b.branch3.0.bn.running_var', (48,)),
    ('inception5b.branch3.0.bn.num_batches_tracked', ()),
    ('inception5b.branch3.1.conv.weight', (128, 48, 3, 3)),
    ('inception5b.branch3.1.bn.weight', (128,)),
    ('inception5b.branch3.1.bn.bias', (128,)),
    ('inception5b.branch3.1.bn.running_mean', (128,)),
    ('inception5b.branch3.1.bn.running_var', (128,)),
    ('inception5b.branch3.1.bn.num_batches_tracked', ()),
    ('inception5b.branch4.1.conv.weight', (128, 832, 1, 1)),
    ('inception5b.branch4.1.bn.weight', (128,)),
    ('inception5b.branch4.1.bn.bias', (128,)),
    ('inception5b.branch4.1.bn.running_mean', (128,)),
    ('inception5b.branch4.1.bn.running_var', (128,)),
    ('inception5b.branch4.1.bn.num_batches_tracked', ()),
    ('aux1.conv.conv.weight', (128, 512, 1, 1)),
    ('aux1.conv.bn.weight', (128,)),
    ('aux1.conv.bn.bias', (128,)),
    ('aux1.conv.bn.running_mean', (128,)),
    ('aux1.conv.bn.running_var', (128,)),
    ('aux1.conv.bn.num_batches_tracked', ()),
    ('aux1.fc1.weight', (1024, 2048)),
    ('aux1.fc1.bias', (1024,)),
    ('aux1.fc2.weight', (1000, 1024)),
    ('aux1.fc2.bias', (1000,)),
    ('aux2.conv.conv.weight', (128, 528, 1, 1)),
    ('aux2.conv.bn.weight', (128,)),
    ('aux2.conv.bn.bias', (128,)),
    ('aux2.conv.bn.running_mean', (128,)),
    ('aux2.conv.bn.running_var', (128,)),
    ('aux2.conv.bn.num_batches_tracked', ()),
    ('aux2.fc1.weight', (1024, 2048)),
    ('aux2.fc1.bias', (1024,)),
    ('aux2.fc2.weight', (1000, 1024)),
    ('aux2.fc2.bias', (1000,)),
    ('fc.weight', (1000, 1024)),
    ('fc.bias', (1000,)),
]


def _shapes(model: torch.nn.Module) -> list[tuple[str, tuple[int, ...]]]:
    return [(k, tuple(v.shape)) for k, v in model.state_dict().items()]


def test_state_dict_matches_torchvision_spec() -> None:
    assert _shapes(GoogLeNet(in_channels=3, num_classes=1000, aux_logits=True)) == TORCHVISION_GOOGLENET_SPEC


def test_classifier_forward_shapes() -> None:
    model = GoogLeNet(3, num_classes=10)
    logits, aux2, aux1 = model(torch.randn(2, 3, 64, 64))
    assert logits.shape == aux1.shape == aux2.shape == (2, 10)
    assert model.eval()(torch.randn(1, 3, 64, 64)).shape == (1, 10)


def test_posenet_heads_train_and_eval() -> None:
    net = PoseNet(in_channels=4)
    outputs = net(torch.randn(2, 4, 64, 64))
    assert [(tuple(x.shape), tuple(q.shape)) for x, q in outputs] == [((2, 3), (2, 4))] * 3
    xyz, q = net.eval()(torch.randn(1, 4, 80, 72))
    assert xyz.shape == (1, 3) and q.shape == (1, 4)
    spec = dict(TORCHVISION_GOOGLENET_SPEC)
    own = dict(_shapes(net))
    trunk = {k: v for k, v in own.items() if not k.startswith(("aux1.", "aux2.", "head.", "position_scale_m"))}
    assert all(spec[k] == v or k == "conv1.conv.weight" for k, v in trunk.items())
    assert own["conv1.conv.weight"] == (64, 4, 7, 7)
    assert own["aux1.fc1.weight"] == spec["aux1.fc1.weight"] and own["head.fc1.weight"] == (2048, 1024)
    assert own["aux2.fc_q.weight"] == (4, 1024) and own["head.fc_xyz.weight"] == (3, 2048)


def test_position_scale_multiplies_every_head_and_is_saved() -> None:
    torch.manual_seed(0)
    net = PoseNet(in_channels=3).eval()
    images = torch.randn(2, 3, 64, 64)
    xyz, q = net(images)
    net.set_position_scale(torch.tensor([40.0, 2.0, 1.0]))
    xyz_scaled, q_scaled = net(images)
    torch.testing.assert_close(xyz_scaled, xyz * torch.tensor([40.0, 2.0, 1.0]))
    torch.testing.assert_close(q_scaled, q)
    net.train()
    torch.manual_seed(1)
    heads = net(images)
    net.set_position_scale(torch.ones(3))
    torch.manual_seed(1)
    unscaled = net(images)
    for (x_s, _), (x_u, _) in zip(heads, unscaled, strict=True):
        torch.testing.assert_close(x_s, x_u * torch.tensor([40.0, 2.0, 1.0]))
    assert "position_scale_m" in net.state_dict()
    with pytest.raises(ValueError, match="positive"):
        net.set_position_scale(torch.tensor([1.0, 0.0, 1.0]))


@pytest.fixture(scope="module")
def torchvision_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, torch.Tensor], str]:
    torch.manual_seed(1)
    reference = GoogLeNet(3, num_classes=1000)
    for p in reference.parameters():
        p.data.normal_()
    state = reference.state_dict()
    path = tmp_path_factory.mktemp("weights") / "googlenet-imagenet.pth"
    torch.save(state, path)
    return state, str(path)


def test_pretrained_3_to_4_channels(torchvision_file: tuple[dict[str, torch.Tensor], str]) -> None:
    state, path = torchvision_file
    net = PoseNet(in_channels=4)
    head_before = net.head.fc1.weight.clone()
    left = load_torchvision_weights(net, read_state_dict(path), source=path)
    w = net.conv1.conv.weight
    assert torch.equal(w[:, :3], state["conv1.conv.weight"])
    assert torch.allclose(w[:, 3], state["conv1.conv.weight"].mean(dim=1))
    assert torch.equal(net.inception5b.branch3[1].conv.weight, state["inception5b.branch3.1.conv.weight"])
    assert torch.equal(net.aux2.fc1.weight, state["aux2.fc1.weight"])
    assert torch.equal(net.head.fc1.weight, head_before)
    assert "head.fc1.weight" in left and "aux1.fc_q.bias" in left and not any(k.startswith("inception") for k in left)
    rgb = PoseNet(in_channels=3)
    load_torchvision_weights(rgb, read_state_dict(path), source=path)
    assert torch.equal(rgb.conv1.conv.weight, state["conv1.conv.weight"])


def test_pretrained_other_shapes_name_keys(torchvision_file: tuple[dict[str, torch.Tensor], str]) -> None:
    state, path = torchvision_file
    bad = dict(state)
    bad["inception4a.branch1.conv.weight"] = torch.zeros(10, 480, 1, 1)
    with pytest.raises(TrainingError, match=r"inception4a\.branch1\.conv\.weight \(10, 480, 1, 1\)"):
        load_torchvision_weights(PoseNet(4), bad, source=path)
    missing = {k: v for k, v in state.items() if not k.startswith("inception5b.")}
    with pytest.raises(TrainingError, match=r"trunk keys missing: inception5b\."):
        load_torchvision_weights(PoseNet(4), missing, source=path)


def test_pretrained_file_not_weights(tmp_path) -> None:
    path = tmp_path / "weights.pth"
    path.write_bytes(b"not a torch file")
    with pytest.raises(TrainingError, match="weights.pth"):
        read_state_dict(path)
    with pytest.raises(TrainingError, match="not found"):
        read_state_dict(tmp_path / "absent.pth")
