"""CNN + FPN backbone: one-band image (or its structure channels) -> coarse (1/8) and fine (1/2) feature maps.

A small ResNet-style encoder (1/2, 1/4, 1/8) and a top-down FPN (1/8 -> 1/4 -> 1/2), as in LoFTR's
ResNetFPN-8-2, with the widths taken from :class:`~ufm_coreg.model.config.UFMConfig`.
Input [B, in_channels, H, W] (the image in [0, 1], or :class:`~ufm_coreg.model.structure.StructureInput`'s channels) with H, W multiples of 8; outputs ``coarse`` [B, d_model, H/8, W/8] and
``fine`` [B, fine_dim, H/2, W/2].
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Backbone"]


def conv_bn(cin: int, cout: int, k: int = 3, stride: int = 1, act: bool = True) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ResBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv_bn(cin, cout, 3, stride)
        self.conv2 = conv_bn(cout, cout, 3, 1, act=False)
        self.short = None if (cin == cout and stride == 1) else conv_bn(cin, cout, 1, stride, act=False)

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return F.relu(y + (x if self.short is None else self.short(x)))


class Backbone(nn.Module):
    """Encoder stem/layer1 at 1/2, layer2 at 1/4, layer3 at 1/8 (one residual block per stage,
    ``blocks_coarse`` at 1/8); FPN smoothing at 1/4 (``fpn_dim``) and 1/2 (the 1/2 channels), then a
    1×1 projection to ``fine_dim``. The 1/2-resolution convolutions use the narrow ``dims[0]``
    because they dominate the cost."""

    def __init__(self, dims=(16, 32, 64), fpn_dim: int = 32, d_model: int = 64, fine_dim: int = 32,
                 blocks_coarse: int = 1, in_channels: int = 1) -> None:
        super().__init__()
        c1, c2, c3 = dims
        self.stem = conv_bn(in_channels, c1, 3, 2)  # 1/2
        self.layer1 = conv_bn(c1, c1, 3)  # 1/2
        self.layer2 = ResBlock(c1, c2, 2)  # 1/4
        self.layer3 = nn.Sequential(ResBlock(c2, c3, 2), *[ResBlock(c3, c3) for _ in range(blocks_coarse - 1)])
        self.out_coarse = nn.Conv2d(c3, d_model, 1)
        # FPN
        self.lat2 = nn.Conv2d(c2, fpn_dim, 1, bias=False)
        self.top3 = nn.Conv2d(c3, fpn_dim, 1, bias=False)
        self.smooth2 = conv_bn(fpn_dim, fpn_dim, 3)
        self.lat1 = nn.Conv2d(c1, c1, 1, bias=False)
        self.top2 = nn.Conv2d(fpn_dim, c1, 1, bias=False)
        self.smooth1 = conv_bn(c1, c1, 3)
        self.out_fine = nn.Conv2d(c1, fine_dim, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x1 = self.layer1(self.stem(x))
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        coarse = self.out_coarse(x3)
        p2 = self.lat2(x2) + F.interpolate(self.top3(x3), scale_factor=2.0, mode="bilinear", align_corners=False)
        p2 = self.smooth2(p2)
        p1 = self.lat1(x1) + F.interpolate(self.top2(p2), scale_factor=2.0, mode="bilinear", align_corners=False)
        fine = self.out_fine(self.smooth1(p1))
        return coarse, fine
