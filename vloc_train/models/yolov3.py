"""YOLOv3 (seed 001's detector): the Darknet-53 backbone and the three-scale FPN head.

Darknet-53 (Redmon & Farhadi 2018, Table 1) is 52 convolutions: a 3x3 stem, then five
stride-2 3x3 convolutions, each followed by residual blocks (1x1 halving, 3x3 restoring,
added to the input) repeated 1, 2, 8, 8 and 4 times. Its stride-8, 16 and 32 outputs (256,
512 and 1024 channels) feed the head.

The head (23 convolutions, as darknet's ``yolov3.cfg``): on each scale five alternating 1x1 /
3x3 convolutions (``neck``), whose last 1x1 output is routed two ways: a 3x3 convolution into
the anchor-based detection layer (three anchors per level), and a 1x1 convolution, 2x upsampled
and concatenated with the next finer backbone output. Convolutions are ``Conv`` (Conv2d +
BatchNorm + SiLU) as in the rest of the family; darknet used LeakyReLU(0.1), which changes no
parameter count. 75 convolutions, 61,949,149 parameters at nc 80 (61,922,845 with BatchNorm
folded): the published 61.9 M.

Layer names follow the roles, not darknet's layer indices; ``forward_features`` returns each
stage for feature extraction.
"""

from __future__ import annotations

import torch
from torch import nn

from vloc_train.models.blocks import Concat, Conv, Upsample
from vloc_train.models.yolov5 import AnchorDetectHead

# COCO anchors (pixels at the input resolution), one row per level P3, P4, P5.
YOLOV3_ANCHORS: tuple[tuple[float, ...], ...] = (
    (10, 13, 16, 30, 33, 23),
    (30, 61, 62, 45, 59, 119),
    (116, 90, 156, 198, 373, 326),
)
YOLOV3_STRIDES: tuple[int, int, int] = (8, 16, 32)
DARKNET53_BLOCKS: tuple[int, ...] = (1, 2, 8, 8, 4)


class DarknetResidual(nn.Module):
    """1x1 convolution to half the channels, 3x3 back, added to the input."""

    def __init__(self, channels: int):
        super().__init__()
        self.reduce = Conv(channels, channels // 2, 1, 1)
        self.expand = Conv(channels // 2, channels, 3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.expand(self.reduce(x))


class Darknet53(nn.Module):
    """The 52-convolution backbone; ``forward`` returns the stride-8, 16 and 32 features (256, 512, 1024 channels)."""

    def __init__(self, in_channels: int = 3, blocks: tuple[int, ...] = DARKNET53_BLOCKS):
        super().__init__()
        self.stem = Conv(in_channels, 32, 3, 1)
        stages = []
        channels = 32
        for repeats in blocks:
            stages.append(nn.Sequential(Conv(channels, channels * 2, 3, 2),
                                        *(DarknetResidual(channels * 2) for _ in range(repeats))))
            channels *= 2
        self.stages = nn.ModuleList(stages)
        self.out_channels = (channels // 4, channels // 2, channels)

    def forward_stages(self, x: torch.Tensor) -> list[torch.Tensor]:
        """The stem's and every stage's output, stride 1 to 32."""
        outputs = [self.stem(x)]
        for stage in self.stages:
            outputs.append(stage(outputs[-1]))
        return outputs

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        stages = self.forward_stages(x)
        return stages[-3], stages[-2], stages[-1]


def _neck(in_channels: int, width: int) -> nn.Sequential:
    """Five alternating 1x1 (``width``) / 3x3 (2 x ``width``) convolutions, ending on a 1x1."""
    return nn.Sequential(
        Conv(in_channels, width, 1, 1), Conv(width, width * 2, 3, 1),
        Conv(width * 2, width, 1, 1), Conv(width, width * 2, 3, 1),
        Conv(width * 2, width, 1, 1),
    )  # fmt: skip


class YoloV3(nn.Module):
    """YOLOv3. ``forward`` gives the raw maps per level (P3, P4, P5); ``predict`` the decoded (N, 4 + nc, A)."""

    def __init__(
        self,
        num_classes: int = 80,
        in_channels: int = 3,
        anchors: tuple[tuple[float, ...], ...] = YOLOV3_ANCHORS,
    ):
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        self.backbone = Darknet53(in_channels)
        p3_channels, p4_channels, p5_channels = self.backbone.out_channels
        self.neck_p5 = _neck(p5_channels, 512)
        self.lateral_p5 = Conv(512, 256, 1, 1)
        self.neck_p4 = _neck(256 + p4_channels, 256)
        self.lateral_p4 = Conv(256, 128, 1, 1)
        self.neck_p3 = _neck(128 + p3_channels, 128)
        self.out_p5 = Conv(512, 1024, 3, 1)
        self.out_p4 = Conv(256, 512, 3, 1)
        self.out_p3 = Conv(128, 256, 3, 1)
        self.upsample = Upsample(2.0)
        self.concat = Concat(1)
        self.head = AnchorDetectHead(num_classes, (256, 512, 1024), anchors, YOLOV3_STRIDES)
        self.strides = YOLOV3_STRIDES

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Named stage outputs: backbone ``c3``/``c4``/``c5`` and the head inputs ``p3``/``p4``/``p5``."""
        c3, c4, c5 = self.backbone(x)
        route_p5 = self.neck_p5(c5)
        route_p4 = self.neck_p4(self.concat([self.upsample(self.lateral_p5(route_p5)), c4]))
        route_p3 = self.neck_p3(self.concat([self.upsample(self.lateral_p4(route_p4)), c3]))
        return {"c3": c3, "c4": c4, "c5": c5,
                "p3": self.out_p3(route_p3), "p4": self.out_p4(route_p4), "p5": self.out_p5(route_p5)}

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = self.forward_features(x)
        return self.head([features["p3"], features["p4"], features["p5"]])

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.head.decode(self.forward(x))
