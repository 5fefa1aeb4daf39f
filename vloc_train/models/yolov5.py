"""YOLOv5 (v6.0 layout): CSPDarknet backbone (shared by the Siamese and segmentation families), PAN neck, Detect head.

Scales follow the reference depth/width multipliers. The backbone exposes its stages so
necks and segmentation heads can take features at strides 4, 8, 16 and 32.
"""

from __future__ import annotations

import math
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


# Default anchors of YOLOv5 v6.0 (pixels at the input resolution), one row per level P3, P4, P5.
YOLOV5_ANCHORS: tuple[tuple[float, ...], ...] = (
    (10, 13, 16, 30, 33, 23),
    (30, 61, 62, 45, 59, 119),
    (116, 90, 156, 198, 373, 326),
)
YOLOV5_STRIDES: tuple[int, int, int] = (8, 16, 32)


class YoloV5PAN(nn.Module):
    """YOLOv5 v6.0 neck, layers 10-23: a top-down FPN path then a bottom-up PAN path.

    Takes the backbone's stride 8/16/32 features and returns P3, P4, P5 (strides 8/16/32;
    128/256/512 channels at scale s).
    """

    def __init__(self, scale: str = "s"):
        super().__init__()
        s = YOLOV5_SCALES[scale]

        def ch(channels: int) -> int:
            return scale_channels(channels, s.width, s.max_channels)

        repeats = scale_depth(3, s.depth)
        self.lateral5 = Conv(ch(1024), ch(512), 1, 1)  # layer 10
        self.up = nn.Upsample(scale_factor=2.0, mode="nearest")  # layers 11, 15
        self.top_down4 = C3(ch(512) + ch(512), ch(512), repeats, shortcut=False)  # layer 13
        self.lateral4 = Conv(ch(512), ch(256), 1, 1)  # layer 14
        self.out3 = C3(ch(256) + ch(256), ch(256), repeats, shortcut=False)  # layer 17, P3
        self.down3 = Conv(ch(256), ch(256), 3, 2)  # layer 18
        self.out4 = C3(ch(256) + ch(256), ch(512), repeats, shortcut=False)  # layer 20, P4
        self.down4 = Conv(ch(512), ch(512), 3, 2)  # layer 21
        self.out5 = C3(ch(512) + ch(512), ch(1024), repeats, shortcut=False)  # layer 23, P5
        self.out_channels = (ch(256), ch(512), ch(1024))

    def forward(
        self, stride8: torch.Tensor, stride16: torch.Tensor, stride32: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        lateral5 = self.lateral5(stride32)
        lateral4 = self.lateral4(self.top_down4(torch.cat((self.up(lateral5), stride16), dim=1)))
        p3 = self.out3(torch.cat((self.up(lateral4), stride8), dim=1))
        p4 = self.out4(torch.cat((self.down3(p3), lateral4), dim=1))
        p5 = self.out5(torch.cat((self.down4(p4), lateral5), dim=1))
        return p3, p4, p5


class YoloV5Detect(nn.Module):
    """Anchor-based YOLOv5 head: a 1x1 conv per level predicting (x, y, w, h, obj, classes) per anchor.

    Training mode returns the raw maps, one per level, shaped (N, anchors, H, W, 5 + nc).
    Eval mode (and ONNX export) returns decoded detections (N, sum(anchors*H*W), 5 + nc):
    centre x, y, width, height in input pixels, then sigmoid objectness and class scores.
    """

    def __init__(
        self,
        num_classes: int,
        in_channels: tuple[int, ...],
        anchors: tuple[tuple[float, ...], ...] = YOLOV5_ANCHORS,
        strides: tuple[int, ...] = YOLOV5_STRIDES,
    ):
        super().__init__()
        if len(anchors) != len(in_channels) or len(strides) != len(in_channels):
            raise ValueError(f"need one anchor set and stride per level: {len(in_channels)} levels, "
                             f"{len(anchors)} anchor sets, {len(strides)} strides")
        self.num_classes = num_classes
        self.num_outputs = num_classes + 5
        self.num_levels = len(in_channels)
        self.num_anchors = len(anchors[0]) // 2
        self.strides = tuple(int(stride) for stride in strides)
        # Anchors in pixels, (levels, anchors, 2); a buffer so it follows .to() and lands in checkpoints.
        self.register_buffer("anchors", torch.tensor(anchors, dtype=torch.float32).view(self.num_levels, -1, 2))
        self.predictors = nn.ModuleList(nn.Conv2d(c, self.num_outputs * self.num_anchors, 1) for c in in_channels)
        self.initialise_biases()

    @torch.no_grad()
    def initialise_biases(self, image_size: int = 640) -> None:
        """Start objectness near 8 objects per 640 image and class scores near 0.6 / nc (YOLOv5's prior)."""
        for predictor, stride in zip(self.predictors, self.strides):
            bias = predictor.bias.view(self.num_anchors, -1)
            bias[:, 4] += math.log(8 / (image_size / stride) ** 2)
            bias[:, 5:] += math.log(0.6 / (self.num_classes - 0.99)) if self.num_classes > 1 else 0.0

    def raw_maps(self, features: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        maps = []
        for predictor, feature in zip(self.predictors, features):
            batch, _, height, width = feature.shape
            out = predictor(feature).view(batch, self.num_anchors, self.num_outputs, height, width)
            maps.append(out.permute(0, 1, 3, 4, 2).contiguous())
        return maps

    def decode(self, maps: list[torch.Tensor]) -> torch.Tensor:
        decoded = []
        for level, raw in enumerate(maps):
            batch, anchors, height, width, outputs = raw.shape
            ys = torch.arange(height, device=raw.device, dtype=raw.dtype)
            xs = torch.arange(width, device=raw.device, dtype=raw.dtype)
            grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
            grid = torch.stack((grid_x, grid_y), dim=-1).view(1, 1, height, width, 2)
            anchor_wh = self.anchors[level].to(raw.dtype).view(1, anchors, 1, 1, 2)
            y = raw.sigmoid()
            xy = (y[..., :2] * 2 - 0.5 + grid) * self.strides[level]
            wh = (y[..., 2:4] * 2) ** 2 * anchor_wh
            decoded.append(torch.cat((xy, wh, y[..., 4:]), dim=-1).view(batch, -1, outputs))
        return torch.cat(decoded, dim=1)

    def forward(self, features: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> list[torch.Tensor] | torch.Tensor:
        maps = self.raw_maps(features)
        return maps if self.training else self.decode(maps)


class YoloV5(nn.Module):
    """The full YOLOv5 v6.0 detector: CSPDarknet backbone, PAN neck, anchor-based Detect head."""

    def __init__(self, num_classes: int = 80, scale: str = "s", in_channels: int = 3,
                 anchors: tuple[tuple[float, ...], ...] = YOLOV5_ANCHORS):
        super().__init__()
        self.backbone = CSPDarknet(scale, in_channels)
        self.neck = YoloV5PAN(scale)
        self.detect = YoloV5Detect(num_classes, self.neck.out_channels, anchors, YOLOV5_STRIDES)

    def features(self, x: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
        """Backbone stages (strides 4/8/16/32) and neck outputs (P3, P4, P5): what the seg heads consume."""
        stages = self.backbone.forward_stages(x)
        return stages, self.neck(*stages[1:])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor] | torch.Tensor:
        return self.detect(self.features(x)[1])


class AnchorDetectHead(YoloV5Detect):
    """The anchor-based head with the detection family's interface (YOLOv3-tiny, YOLOv5, YOLOv7-tiny).

    ``forward`` always returns the raw maps (N, anchors, H, W, 5 + nc) per level, in training
    and eval alike (the loss and the decoding both start from them); ``decode`` turns them into
    the family's export format (N, 4 + nc, A): cx, cy, w, h in input pixels, then the class
    scores multiplied by the objectness, so the runtime's anchor-free post-processing serves
    anchor-based networks unchanged.
    """

    def forward(self, features: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        return self.raw_maps(features)

    def decode(self, maps: list[torch.Tensor]) -> torch.Tensor:
        decoded = super().decode(maps)  # (N, A, 5 + nc): xywh, objectness, class scores
        scores = decoded[..., 5:] * decoded[..., 4:5]
        return torch.cat((decoded[..., :4], scores), dim=-1).transpose(1, 2)


class YoloV5Detector(nn.Module):
    """YOLOv5 (v6.0) as a member of the detection family (``DetectionModule(architecture="yolov5")``).

    Same backbone, neck and head weights as :class:`YoloV5` (1,872,157 parameters for scale n
    at nc = 80), with the family's interface: ``forward`` gives the raw maps, ``head.decode``
    the (N, 4 + nc, A) predictions, ``strides`` the levels' strides.
    """

    def __init__(self, num_classes: int = 80, scale: str = "n", in_channels: int = 3,
                 anchors: tuple[tuple[float, ...], ...] = YOLOV5_ANCHORS):
        super().__init__()
        self.backbone = CSPDarknet(scale, in_channels)
        self.neck = YoloV5PAN(scale)
        self.head = AnchorDetectHead(num_classes, self.neck.out_channels, anchors, YOLOV5_STRIDES)
        self.strides = YOLOV5_STRIDES

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backbone stages at strides 4/8/16/32 and the neck outputs P3, P4, P5."""
        stages = self.backbone.forward_stages(x)
        p3, p4, p5 = self.neck(*stages[1:])
        return {"stride4": stages[0], "stride8": stages[1], "stride16": stages[2], "stride32": stages[3], "p3": p3, "p4": p4, "p5": p5}

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = self.forward_features(x)
        return self.head([features["p3"], features["p4"], features["p5"]])

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.head.decode(self.forward(x))
