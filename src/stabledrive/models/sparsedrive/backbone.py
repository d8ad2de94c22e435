"""SparseDrive's image encoder: ResNet-50 (pytorch style, any width) and the 4-level FPN.

Parameter names equal mmdet's ``ResNet`` / ``FPN`` (``conv1``, ``bn1``, ``layer1.0.downsample.1``,
``lateral_convs.0.conv``, ``fpn_convs.0.conv``), which are also torchvision's for the ResNet.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Bottleneck blocks per stage of ResNet-50.
RESNET50_BLOCKS = (3, 4, 6, 3)
EXPANSION = 4


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (strided: the "pytorch" style) -> 1x1 with a residual, then ReLU."""

    def __init__(self, in_channels: int, planes: int, stride: int) -> None:
        super().__init__()
        out_channels = planes * EXPANSION
        self.conv1 = nn.Conv2d(in_channels, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


class ResNet(nn.Module):
    """ResNet-50 with stem width ``base_channels``: images -> the four stage outputs.

    Input (N, 3, H, W); outputs at strides 4, 8, 16, 32 with 4, 8, 16, 32 x ``base_channels``
    channels (base 64: 256, 512, 1024, 2048).
    """

    def __init__(self, base_channels: int = 64) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, base_channels, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(base_channels)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_channels = base_channels
        self.out_channels: list[int] = []
        for index, num_blocks in enumerate(RESNET50_BLOCKS):
            planes = base_channels * 2**index
            blocks = []
            for block in range(num_blocks):
                stride = 2 if block == 0 and index > 0 else 1
                blocks.append(Bottleneck(in_channels, planes, stride))
                in_channels = planes * EXPANSION
            self.add_module(f"layer{index + 1}", nn.Sequential(*blocks))
            self.out_channels.append(in_channels)

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        outputs = []
        for index in range(len(RESNET50_BLOCKS)):
            x = getattr(self, f"layer{index + 1}")(x)
            outputs.append(x)
        return outputs


class ConvWithBias(nn.Module):
    """A biased Conv2d under the attribute ``conv`` (mmcv's ConvModule without norm or act)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size,
                              padding=kernel_size // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class FPN(nn.Module):
    """Feature pyramid over all input levels, one output per input (no extra levels).

    Upstream asks for ``num_outs=4`` from 4 inputs with ``add_extra_convs="on_output"``: no
    extra convolution is built because no level beyond the inputs is requested.
    Lateral 1x1 convs, top-down nearest upsampling to the finer level's size and sum, then a
    3x3 conv per level. Inputs (N, C_l, H_l, W_l); outputs (N, out_channels, H_l, W_l).
    """

    def __init__(self, in_channels: list[int], out_channels: int) -> None:
        super().__init__()
        self.lateral_convs = nn.ModuleList(ConvWithBias(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(ConvWithBias(out_channels, out_channels, 3)
                                       for _ in in_channels)

    def forward(self, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, inputs)]
        for level in range(len(laterals) - 1, 0, -1):
            coarser = F.interpolate(laterals[level], size=laterals[level - 1].shape[2:],
                                    mode="nearest")
            laterals[level - 1] = laterals[level - 1] + coarser
        return [conv(x) for conv, x in zip(self.fpn_convs, laterals)]


class DenseDepthNet(nn.Module):
    """Training-only auxiliary depth: a 1x1 conv per FPN level, exp, scaled by focal / 100.

    Input levels (B, Ncam, D, H, W); output per level (B * Ncam, 1, H, W) depths [m].
    """

    def __init__(self, embed_dims: int, num_depth_layers: int, equal_focal: float = 100.0,
                 max_depth: float = 60.0) -> None:
        super().__init__()
        self.equal_focal = equal_focal
        self.max_depth = max_depth
        self.depth_layers = nn.ModuleList(nn.Conv2d(embed_dims, 1, 1)
                                          for _ in range(num_depth_layers))

    def forward(self, feature_maps: list[torch.Tensor],
                focal: torch.Tensor | None = None) -> list[torch.Tensor]:
        """``focal``: (B, Ncam) focal lengths [px] or None (then ``equal_focal``)."""
        depths = []
        for layer, feature in zip(self.depth_layers, feature_maps):
            depth = layer(feature.flatten(end_dim=1).float()).exp()  # (B * Ncam, 1, H, W)
            if focal is not None:
                depth = depth * (focal.reshape(-1, 1, 1, 1) / self.equal_focal)
            depths.append(depth)
        return depths
