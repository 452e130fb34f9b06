"""The BEV decoder: LSS's BevEncode, a ResNet-18 trunk on the BEV grid with one skip.

conv1 7x7/2 -> layer1 (1/2) -> layer2 (1/4) -> layer3 (1/8); up1: layer3 x4 to 1/2, concatenated
with layer1, two 3x3 conv+BN+ReLU; up2: x2 to full size, 3x3 conv+BN+ReLU, 1x1 conv to the
classes. There is no max-pool, so the grid needs H and W divisible by 8 (200 x 200 is).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from laptnet_cli.model.encoder import ModelError, Up, init_convs, resnet_layer


class BevDecoder(nn.Module):
    """(B, in_channels, H, W) -> logits (B, n_classes, H, W); ``width`` is the ResNet base width
    (64 as LSS; 16 or 32 for CPU demos). An NCHW decoder makes a channels_last input NCHW first
    (``follow_weights_layout``; bench/bench_model.py turns it off to measure the view itself)."""

    follow_weights_layout = True

    def __init__(self, in_channels: int, n_classes: int, width: int = 64):
        super().__init__()
        if width < 1 or n_classes < 1:
            raise ModelError(f"decoder: need width >= 1 and n_classes >= 1, got {width} and {n_classes}")
        w = width
        self.conv1 = nn.Conv2d(in_channels, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.layer1 = resnet_layer(w, w, 1)
        self.layer2 = resnet_layer(w, 2 * w, 2)
        self.layer3 = resnet_layer(2 * w, 4 * w, 2)
        self.up1 = Up(w + 4 * w, 4 * w)
        self.up2 = nn.Sequential(
            nn.Conv2d(4 * w, 2 * w, 3, 1, 1, bias=False),
            nn.BatchNorm2d(2 * w),
            nn.ReLU(inplace=True),
            nn.Conv2d(2 * w, n_classes, 1),
        )
        init_convs(self, zero_init_residual=True)

    def forward(self, bev: Tensor) -> Tensor:
        H, W = bev.shape[-2:]
        if H % 8 or W % 8:
            raise ValueError(f"bev: grid {H}x{W} must have H and W divisible by 8")
        if self.follow_weights_layout and self.conv1.weight.is_contiguous() and not bev.is_contiguous():
            # An NCHW model (fp32 on a CPU without native bf16: laptnet_cli.device.channels_last_pays)
            # takes an NCHW map: the channels_last view that pooling gives would run the whole
            # decoder channels_last, slower there (docs/train.md, "Why the device defaults").
            bev = bev.contiguous()
        x = F.relu(self.bn1(self.conv1(bev)), inplace=True)  # (B, w, H/2, W/2)
        x1 = self.layer1(x)  # (B, w, H/2, W/2)
        x = self.layer3(self.layer2(x1))  # (B, 4w, H/8, W/8)
        x = self.up1(x, x1)  # (B, 4w, H/2, W/2)
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)  # (B, 4w, H, W)
        return self.up2(x)  # (B, n_classes, H, W)
