"""YOLOv7-tiny (seed 002 Table 4 baseline; Wang, Bochkovskiy and Liao 2022), deploy layout.

Backbone: two stride-2 convolutions, then four ELAN-tiny blocks separated by 2x2 max-pools
(strides 4, 8, 16, 32). Neck: SPPCSPC-tiny on the stride-32 features, a top-down path
(upsample + ELAN-tiny to strides 16 and 8) and a bottom-up path (3x3/2 convolutions + ELAN-tiny
back to strides 16 and 32), then one 3x3 convolution per level before the anchor-based head
(three anchors per level, YOLOv5's decoding). Every convolution is Conv2d + BatchNorm +
LeakyReLU(0.1).

Left out on purpose: the training graph's ``IDetect`` adds learned implicit vectors
(ImplicitA before, ImplicitM after each output convolution) which the deploy graph folds into
that convolution; we train the deploy head directly (1,661 parameters fewer at nc = 80, no
change at inference). Layer numbers in comments follow the reference graph (0-77).
"""

from __future__ import annotations

import torch
from torch import nn

from vloc_train.models.blocks import Concat, Conv, Upsample
from vloc_train.models.yolov5 import YOLOV5_ANCHORS, YOLOV5_STRIDES, AnchorDetectHead

LEAKY_SLOPE = 0.1


def leaky_conv(in_channels: int, out_channels: int, kernel: int = 1, stride: int = 1) -> Conv:
    """The YOLOv7-tiny convolution: Conv2d + BatchNorm + LeakyReLU(0.1)."""
    return Conv(in_channels, out_channels, kernel, stride, activation=nn.LeakyReLU(LEAKY_SLOPE, inplace=True))


class TinyELAN(nn.Module):
    """ELAN-tiny: two 1x1 branches, the second followed by two chained 3x3 convolutions; all four
    outputs (3x3 second, 3x3 first, 1x1 second, 1x1 first) are concatenated and merged by a 1x1."""

    def __init__(self, in_channels: int, hidden: int, out_channels: int):
        super().__init__()
        self.shortcut = leaky_conv(in_channels, hidden, 1)
        self.main = leaky_conv(in_channels, hidden, 1)
        self.conv1 = leaky_conv(hidden, hidden, 3)
        self.conv2 = leaky_conv(hidden, hidden, 3)
        self.merge = leaky_conv(4 * hidden, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        main = self.main(x)
        first = self.conv1(main)
        second = self.conv2(first)
        return self.merge(torch.cat((second, first, main, shortcut), dim=1))


class TinySPPCSPC(nn.Module):
    """SPPCSPC-tiny (layers 29-37): a 1x1 shortcut and a 1x1 main branch; the main branch's max-pools
    of 5, 9 and 13 (computed as three chained 5x5 pools, which is the same) are concatenated with it,
    merged by a 1x1, concatenated with the shortcut and merged again."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.shortcut = leaky_conv(in_channels, out_channels, 1)  # 29
        self.main = leaky_conv(in_channels, out_channels, 1)  # 30
        self.pool = nn.MaxPool2d(5, 1, 2)  # 31-33
        self.pooled_merge = leaky_conv(4 * out_channels, out_channels, 1)  # 35
        self.merge = leaky_conv(2 * out_channels, out_channels, 1)  # 37

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = self.shortcut(x)
        pyramid = [self.main(x)]
        for _ in range(3):
            pyramid.append(self.pool(pyramid[-1]))
        pooled = self.pooled_merge(
            torch.cat(pyramid[::-1], dim=1)
        )  # order of the reference: 13, 9, 5, identity
        return self.merge(torch.cat((pooled, shortcut), dim=1))


class YoloV7Tiny(nn.Module):
    """YOLOv7-tiny detector. ``forward`` gives the raw maps per level (P3, P4, P5); ``predict`` the decoded (N, 4 + nc, A)."""

    def __init__(
        self,
        num_classes: int = 80,
        in_channels: int = 3,
        anchors: tuple[tuple[float, ...], ...] = YOLOV5_ANCHORS,
    ):
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        # Backbone
        self.layer0 = leaky_conv(in_channels, 32, 3, 2)
        self.layer1 = leaky_conv(32, 64, 3, 2)
        self.layer7 = TinyELAN(64, 32, 64)  # layers 2-7, stride 4
        self.pool = nn.MaxPool2d(2, 2)  # layers 8, 15, 22 (parameter-free, shared)
        self.layer14 = TinyELAN(64, 64, 128)  # layers 9-14, stride 8
        self.layer21 = TinyELAN(128, 128, 256)  # layers 16-21, stride 16
        self.layer28 = TinyELAN(256, 256, 512)  # layers 23-28, stride 32
        # Neck: SPPCSPC-tiny, top-down path
        self.layer37 = TinySPPCSPC(512, 256)
        self.layer38 = leaky_conv(256, 128, 1)
        self.upsample = Upsample(2.0)  # layers 39, 49
        self.layer40 = leaky_conv(256, 128, 1)  # lateral from layer 21
        self.concat = Concat(1)  # layers 41, 51, 59, 67
        self.layer47 = TinyELAN(256, 64, 128)  # layers 42-47, stride 16
        self.layer48 = leaky_conv(128, 64, 1)
        self.layer50 = leaky_conv(128, 64, 1)  # lateral from layer 14
        self.layer57 = TinyELAN(128, 32, 64)  # layers 52-57, stride 8
        # Bottom-up path
        self.layer58 = leaky_conv(64, 128, 3, 2)
        self.layer65 = TinyELAN(256, 64, 128)  # layers 60-65, stride 16
        self.layer66 = leaky_conv(128, 256, 3, 2)
        self.layer73 = TinyELAN(512, 128, 256)  # layers 68-73, stride 32
        # One 3x3 convolution per level before the head
        self.layer74 = leaky_conv(64, 128, 3)
        self.layer75 = leaky_conv(128, 256, 3)
        self.layer76 = leaky_conv(256, 512, 3)
        self.head = AnchorDetectHead(num_classes, (128, 256, 512), anchors, YOLOV5_STRIDES)  # layer 77
        self.strides = YOLOV5_STRIDES

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every named stage output (``"layer14"``, ``"layer57"``...) for feature extraction and tests."""
        out: dict[str, torch.Tensor] = {}
        out["layer1"] = x = self.layer1(self.layer0(x))
        out["layer7"] = x = self.layer7(x)
        out["layer14"] = x = self.layer14(self.pool(x))
        out["layer21"] = x = self.layer21(self.pool(x))
        out["layer28"] = x = self.layer28(self.pool(x))
        out["layer37"] = x = self.layer37(x)
        top = self.upsample(self.layer38(x))
        out["layer47"] = x = self.layer47(self.concat([top, self.layer40(out["layer21"])]))
        top = self.upsample(self.layer48(x))
        out["layer57"] = x = self.layer57(self.concat([top, self.layer50(out["layer14"])]))
        out["layer65"] = x = self.layer65(self.concat([self.layer58(x), out["layer47"]]))
        out["layer73"] = self.layer73(self.concat([self.layer66(x), out["layer37"]]))
        out["layer74"] = self.layer74(out["layer57"])
        out["layer75"] = self.layer75(out["layer65"])
        out["layer76"] = self.layer76(out["layer73"])
        return out

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = self.forward_features(x)
        return self.head([features["layer74"], features["layer75"], features["layer76"]])

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.head.decode(self.forward(x))
