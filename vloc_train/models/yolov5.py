"""YOLOv5 (v6.0 layout): the CSPDarknet backbone, shared by the Siamese and segmentation families.

Scales follow the reference depth/width multipliers. The backbone exposes its stages so
necks and segmentation heads can take features at strides 4, 8, 16 and 32.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from vloc_train.models.blocks import C3, SPPF, Conv, scale_channels, scale_depth


@dataclass(frozen=True)
class YoloScale:
    depth: float
    width: float
    max_channels: int = 1024


YOLOV5_SCALES: dict[str, YoloScale] = {
    "n": YoloScale(0.33, 0.25),
    "s": YoloScale(0.33, 0.50),
    "m": YoloScale(0.67, 0.75),
    "l": YoloScale(1.00, 1.00),
}


class CSPDarknet(nn.Module):
    """YOLOv5 backbone, layers 0-9: stem Conv 6x6/2, four Conv/2 + C3 stages, SPPF.

    ``forward`` returns the stride-32 map (512 x 7 x 7 at 224 x 224 for scale s);
    ``forward_stages`` returns the outputs at strides 4, 8, 16 and 32.
    """

    def __init__(self, scale: str = "s", in_channels: int = 3):
        super().__init__()
        if scale not in YOLOV5_SCALES:
            raise ValueError(f"unknown YOLOv5 scale {scale!r}; choose from {', '.join(YOLOV5_SCALES)}")
        s = YOLOV5_SCALES[scale]

        def ch(channels: int) -> int:
            return scale_channels(channels, s.width, s.max_channels)

        def reps(repeats: int) -> int:
            return scale_depth(repeats, s.depth)

        self.stem = Conv(in_channels, ch(64), 6, 2, 2)  # layer 0
        self.stage2 = nn.Sequential(Conv(ch(64), ch(128), 3, 2), C3(ch(128), ch(128), reps(3)))  # layers 1-2, stride 4
        self.stage3 = nn.Sequential(Conv(ch(128), ch(256), 3, 2), C3(ch(256), ch(256), reps(6)))  # layers 3-4, stride 8
        self.stage4 = nn.Sequential(Conv(ch(256), ch(512), 3, 2), C3(ch(512), ch(512), reps(9)))  # layers 5-6, stride 16
        self.stage5 = nn.Sequential(
            Conv(ch(512), ch(1024), 3, 2), C3(ch(1024), ch(1024), reps(3)), SPPF(ch(1024), ch(1024), 5)
        )  # layers 7-9, stride 32
        self.stage_channels = (ch(128), ch(256), ch(512), ch(1024))
        self.stage_strides = (4, 8, 16, 32)
        self.out_channels = ch(1024)

    def forward_stages(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        stride4 = self.stage2(self.stem(x))
        stride8 = self.stage3(stride4)
        stride16 = self.stage4(stride8)
        stride32 = self.stage5(stride16)
        return stride4, stride8, stride16, stride32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_stages(x)[-1]
