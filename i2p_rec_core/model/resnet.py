"""ResNet-34 backbone with torchvision's module and parameter names, truncatable after any stage.

Written here because torchvision does not install beside the CPU torch wheel this project pins.
The names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0``, ``fc``, ...) and
shapes are torchvision's, so a torchvision ResNet-34 state dict loads into the full model with
``strict=True``, and :meth:`ResNet.load_torchvision` loads one into a truncated / 1-channel model.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import ModelError

__all__ = ['STAGES', 'BasicBlock', 'ResNet', 'resnet34']

#: stage name -> output channels of a ResNet-34 (BasicBlock, expansion 1)
STAGES: dict[str, int] = {'layer1': 64, 'layer2': 128, 'layer3': 256, 'layer4': 512}
_RESNET34_BLOCKS = (3, 4, 6, 3)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (a 1x1 strided projection when the shape changes)."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet (BasicBlock) from the stem through stage ``truncate``; ``truncate=None`` keeps avgpool + fc.

    forward: float32 [B, in_channels, H, W] -> [B, C, H/s, W/s] local features (C, s: 64/4, 128/8,
    256/16, 512/32 after layer1..layer4), or [B, num_classes] logits when not truncated.
    """

    def __init__(
        self,
        blocks: tuple[int, ...] = _RESNET34_BLOCKS,
        in_channels: int = 1,
        truncate: str | None = 'layer2',
        num_classes: int = 1000,
    ) -> None:
        super().__init__()
        if truncate is not None and truncate not in STAGES:
            msg = f'ResNet truncation must be one of {list(STAGES)} or None, got {truncate!r}'
            raise ModelError(msg)
        if in_channels < 1:
            msg = f'ResNet input channels must be >= 1, got {in_channels}'
            raise ModelError(msg)
        self.in_channels = in_channels
        self.truncate = truncate
        self.conv1 = nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        planes_in = 64
        self.stages: list[str] = []
        for s, ((name, planes), count) in enumerate(zip(STAGES.items(), blocks)):
            stride = 1 if s == 0 else 2
            layers = [BasicBlock(planes_in, planes, stride)] + [BasicBlock(planes, planes) for _ in range(count - 1)]
            self.add_module(name, nn.Sequential(*layers))
            self.stages.append(name)
            planes_in = planes
            if name == truncate:
                break
        self.out_channels = planes_in
        if truncate is None:
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(planes_in, num_classes)
        for m in self.modules():
            # torchvision's initialisation: He (fan-out) for convolutions, BN as identity.
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu')
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for name in self.stages:
            x = getattr(self, name)(x)
        if self.truncate is None:
            x = self.fc(torch.flatten(self.avgpool(x), 1))
        return x

    def load_torchvision(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Load a torchvision ResNet state dict (strict on every parameter this model has).

        Stages past the truncation and ``fc`` are dropped; an RGB ``conv1`` goes into a 1-channel
        model as the sum over its colour filters (a grey input then gives the responses RGB
        input with equal channels would), into an N-channel one repeated / N.
        """
        own = self.state_dict()
        sd = {k: v for k, v in state_dict.items() if k in own}
        w = sd.get('conv1.weight')
        if w is not None and w.shape[1] != self.in_channels:
            if w.shape[1] != 3:
                msg = f'conv1.weight has {w.shape[1]} input channels; can only adapt a 3-channel one'
                raise ModelError(msg)
            summed = w.sum(dim=1, keepdim=True)
            sd['conv1.weight'] = summed.repeat(1, self.in_channels, 1, 1) / self.in_channels
        try:
            result = self.load_state_dict(sd, strict=False)
        except RuntimeError as err:
            msg = f'torchvision state dict does not fit this ResNet: {str(err).splitlines()[-1].strip()}'
            raise ModelError(msg) from None
        if result.missing_keys:
            msg = f'torchvision state dict lacks {len(result.missing_keys)} keys, e.g. {result.missing_keys[:3]}'
            raise ModelError(msg)


def resnet34(in_channels: int = 1, truncate: str | None = 'layer2', num_classes: int = 1000) -> ResNet:
    """ResNet-34 (blocks 3, 4, 6, 3) with ``in_channels`` input planes, cut after stage ``truncate``."""
    return ResNet(_RESNET34_BLOCKS, in_channels, truncate, num_classes)
