"""YOLOv3-tiny (seed 002 Table 4 baseline) in the ultralytics/yolov3 v9 layout.

A Darknet-style stack of 3x3 convolutions and 2x2 max-pools (layers 0-12), a
stride-32 path of three convolutions (13-15, P5) and one upsampled branch joined with the
stride-16 backbone features (16-19, P4), then the anchor-based head on P4 and P5 (two
levels, three anchors each). Convolutions are ``Conv`` (Conv2d + BatchNorm + SiLU), as in the
ultralytics port whose figures the paper quotes (8.85M parameters, 13.2 GFLOPs at 640, nc 80);
the original Darknet model used LeakyReLU(0.1), which changes neither count.

Layer numbers in comments follow the reference graph.
"""

from __future__ import annotations

import torch
from torch import nn

from vloc_train.models.blocks import Concat, Conv, Upsample
from vloc_train.models.yolov5 import AnchorDetectHead

# Default anchors (pixels at the input resolution), one row per level P4, P5.
YOLOV3_TINY_ANCHORS: tuple[tuple[float, ...], ...] = (
    (10, 14, 23, 27, 37, 58),
    (81, 82, 135, 169, 344, 319),
)
YOLOV3_TINY_STRIDES: tuple[int, int] = (16, 32)


class YoloV3Tiny(nn.Module):
    """YOLOv3-tiny detector. ``forward`` gives the raw maps per level (P4, P5); ``predict`` the decoded (N, 4 + nc, A)."""

    def __init__(
        self,
        num_classes: int = 80,
        in_channels: int = 3,
        anchors: tuple[tuple[float, ...], ...] = YOLOV3_TINY_ANCHORS,
    ):
        super().__init__()
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = num_classes
        # Backbone: convolution then 2x2 max-pool, five times; the sixth pool keeps stride 32.
        self.layer0 = Conv(in_channels, 16, 3, 1)
        self.layer2 = Conv(16, 32, 3, 1)  # after pool 1 (stride 2)
        self.layer4 = Conv(32, 64, 3, 1)  # after pool 3 (stride 4)
        self.layer6 = Conv(64, 128, 3, 1)  # after pool 5 (stride 8)
        self.layer8 = Conv(128, 256, 3, 1)  # after pool 7: stride 16, routed to P4
        self.layer10 = Conv(256, 512, 3, 1)  # after pool 9: stride 32
        self.pool = nn.MaxPool2d(2, 2)  # layers 1, 3, 5, 7, 9 (parameter-free, shared)
        # Layers 11-12: pad right/bottom by one, then a 2x2 pool at stride 1 (size unchanged).
        self.pad_pool = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.MaxPool2d(2, 1))
        # Head
        self.layer13 = Conv(512, 1024, 3, 1)
        self.layer14 = Conv(1024, 256, 1, 1)
        self.layer15 = Conv(256, 512, 3, 1)  # P5, stride 32
        self.layer16 = Conv(256, 128, 1, 1)
        self.upsample = Upsample(2.0)  # layer 17
        self.concat = Concat(1)  # layer 18
        self.layer19 = Conv(128 + 256, 256, 3, 1)  # P4, stride 16
        self.head = AnchorDetectHead(num_classes, (256, 512), anchors, YOLOV3_TINY_STRIDES)  # layer 20
        self.strides = YOLOV3_TINY_STRIDES

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every named stage output (``"layer8"``, ``"layer15"``...) for feature extraction and tests."""
        out: dict[str, torch.Tensor] = {}
        out["layer0"] = x = self.layer0(x)
        out["layer2"] = x = self.layer2(self.pool(x))
        out["layer4"] = x = self.layer4(self.pool(x))
        out["layer6"] = x = self.layer6(self.pool(x))
        out["layer8"] = x = self.layer8(self.pool(x))
        out["layer10"] = x = self.layer10(self.pool(x))
        out["layer12"] = x = self.pad_pool(x)
        out["layer13"] = x = self.layer13(x)
        out["layer14"] = x = self.layer14(x)
        out["layer15"] = self.layer15(x)
        out["layer19"] = self.layer19(self.concat([self.upsample(self.layer16(x)), out["layer8"]]))
        return out

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = self.forward_features(x)
        return self.head([features["layer19"], features["layer15"]])

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.head.decode(self.forward(x))
