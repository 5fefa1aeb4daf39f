"""Segmentation heads on YOLOv5 features, and the multi-task YOLOv5 network of seed 003.

Every head reads the shared trunk's features (backbone stages at strides 4/8/16/32 and the
PAN outputs P3/P4/P5) and returns class logits at the input resolution:

- ``psp``: PSPNet pyramid pooling (bins 1, 2, 3, 6) on P3, auxiliary head on the stride-16 stage.
- ``deeplabv3p``: ASPP on P4 (output stride 16: dilations 6, 12, 18) or P3 (output stride 8:
  12, 24, 36) plus the stride-4 stage reduced to 48 channels by a 1x1 conv.
- ``bisenetv2``: a detail branch on the image (64, 64, 128 channels at strides 2, 4, 8) fused with
  the semantic features (P5 + context embedding) by bilateral guided aggregation (128 channels).

:class:`YoloV5MultiTask` combines them with the anchor-based Detect head; either part can be
switched off (segmentation-only, or the detection-only ``yolov5s``/``yolov5n`` rows).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.models.blocks import Conv
from vloc_train.models.yolov5 import YOLOV5_ANCHORS, YOLOV5_STRIDES, CSPDarknet, YoloV5Detect, YoloV5PAN

SEGMENTATION_HEADS = ("psp", "deeplabv3p", "bisenetv2")
DEEPLAB_DILATIONS = {8: (12, 24, 36), 16: (6, 12, 18)}


def _relu_conv(in_channels: int, out_channels: int, kernel: int = 1, dilation: int = 1, groups: int = 1) -> Conv:
    """Conv + BN + ReLU, the activation of the original segmentation heads (fusable like every Conv)."""
    return Conv(in_channels, out_channels, kernel, 1, groups=groups, dilation=dilation, activation=nn.ReLU(inplace=True))


def _averaging_matrix(size: int, bins: int, like: torch.Tensor) -> torch.Tensor:
    """(bins, size) rows averaging the bins of adaptive pooling: [floor(i*size/bins), ceil((i+1)*size/bins))."""
    index = torch.arange(size, device=like.device)
    starts = torch.tensor([(i * size) // bins for i in range(bins)], device=like.device)
    ends = torch.tensor([-((-(i + 1) * size) // bins) for i in range(bins)], device=like.device)
    inside = (index[None, :] >= starts[:, None]) & (index[None, :] < ends[:, None])
    weights = inside.to(like.dtype)
    return weights / weights.sum(dim=1, keepdim=True)


class AdaptiveAvgPool(nn.Module):
    """``adaptive_avg_pool2d`` written as two small matrix products.

    ONNX has no adaptive pooling for sizes that do not divide the input (bins 3 and 6 on a
    32 x 32 map); a product with fixed averaging matrices exports everywhere and gives the
    same numbers.
    """

    def __init__(self, bins: int):
        super().__init__()
        self.bins = bins

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bins == 1:
            return x.mean(dim=(2, 3), keepdim=True)
        height, width = int(x.shape[-2]), int(x.shape[-1])
        rows = _averaging_matrix(height, self.bins, x)
        cols = _averaging_matrix(width, self.bins, x)
        return rows @ x @ cols.transpose(0, 1)


def _upsample(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    return F.interpolate(x, size=(int(size[0]), int(size[1])), mode="bilinear", align_corners=False)


class ClassifierHead(nn.Module):
    """3x3 conv -> dropout -> 1x1 classifier (PSPNet's final and auxiliary heads)."""

    def __init__(self, in_channels: int, mid_channels: int, num_classes: int, dropout: float = 0.1):
        super().__init__()
        self.conv = _relu_conv(in_channels, mid_channels, 3)
        self.dropout = nn.Dropout2d(dropout)
        self.classifier = nn.Conv2d(mid_channels, num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.dropout(self.conv(x)))


class PyramidPooling(nn.Module):
    """PSPNet's pyramid pooling module: per bin AdaptiveAvgPool -> 1x1 conv -> upsample, concat with the input."""

    def __init__(self, in_channels: int, bins: Sequence[int] = (1, 2, 3, 6)):
        super().__init__()
        branch_channels = max(in_channels // len(bins), 8)
        self.branches = nn.ModuleList(
            nn.Sequential(AdaptiveAvgPool(int(b)), _relu_conv(in_channels, branch_channels)) for b in bins
        )
        self.out_channels = in_channels + branch_channels * len(bins)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        size = x.shape[-2:]
        return torch.cat([x] + [_upsample(branch(x), size) for branch in self.branches], dim=1)


class PSPHead(nn.Module):
    def __init__(self, in_channels: int, aux_channels: int, num_classes: int, mid_channels: int = 128,
                 bins: Sequence[int] = (1, 2, 3, 6), dropout: float = 0.1, auxiliary: bool = True):
        super().__init__()
        self.pyramid = PyramidPooling(in_channels, bins)
        self.classify = ClassifierHead(self.pyramid.out_channels, mid_channels, num_classes, dropout)
        self.auxiliary = ClassifierHead(aux_channels, max(aux_channels // 4, 32), num_classes, dropout) if auxiliary else None

    def forward(self, stages: Sequence[torch.Tensor], pan: Sequence[torch.Tensor], image: torch.Tensor):
        logits = _upsample(self.classify(self.pyramid(pan[0])), image.shape[-2:])
        aux = None
        if self.auxiliary is not None and self.training:
            aux = _upsample(self.auxiliary(stages[2]), image.shape[-2:])
        return logits, aux


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: 1x1, three dilated 3x3, image pooling; concat -> 1x1 -> dropout 0.5."""

    def __init__(self, in_channels: int, out_channels: int, dilations: Sequence[int]):
        super().__init__()
        self.branches = nn.ModuleList(
            [_relu_conv(in_channels, out_channels, 1)] + [_relu_conv(in_channels, out_channels, 3, int(d)) for d in dilations]
        )
        self.image_pool = _relu_conv(in_channels, out_channels, 1)
        self.project = _relu_conv(out_channels * (len(dilations) + 2), out_channels, 1)
        self.dropout = nn.Dropout(0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = self.image_pool(x.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, x.shape[-2], x.shape[-1])
        return self.dropout(self.project(torch.cat([branch(x) for branch in self.branches] + [pooled], dim=1)))


class DeepLabV3PlusHead(nn.Module):
    def __init__(self, high_channels: int, low_channels: int, num_classes: int, output_stride: int = 16,
                 aspp_channels: int = 256, low_level_channels: int = 48, decoder_channels: int = 256):
        super().__init__()
        if output_stride not in DEEPLAB_DILATIONS:
            raise ValueError(f"DeepLabV3+ output_stride must be 8 or 16, got {output_stride}")
        self.output_stride = output_stride
        self.aspp = ASPP(high_channels, aspp_channels, DEEPLAB_DILATIONS[output_stride])
        self.low_level = _relu_conv(low_channels, low_level_channels, 1)
        self.decoder = nn.Sequential(
            _relu_conv(aspp_channels + low_level_channels, decoder_channels, 3),
            _relu_conv(decoder_channels, decoder_channels, 3),
        )
        self.classifier = nn.Conv2d(decoder_channels, num_classes, 1)

    def forward(self, stages: Sequence[torch.Tensor], pan: Sequence[torch.Tensor], image: torch.Tensor):
        high = pan[0] if self.output_stride == 8 else pan[1]
        low = self.low_level(stages[0])
        context = _upsample(self.aspp(high), low.shape[-2:])
        logits = self.classifier(self.decoder(torch.cat((context, low), dim=1)))
        return _upsample(logits, image.shape[-2:]), None


class DetailBranch(nn.Module):
    """BiSeNetV2 detail branch: three stages of 3x3 convs (first stride 2), wide and shallow, stride 8."""

    def __init__(self, in_channels: int = 3, channels: Sequence[int] = (64, 64, 128)):
        super().__init__()
        layers: list[nn.Module] = []
        previous = in_channels
        for stage, width in enumerate(channels):
            repeats = 2 if stage == 0 else 3
            for index in range(repeats):
                layers.append(Conv(previous, width, 3, 2 if index == 0 else 1, activation=nn.ReLU(inplace=True)))
                previous = width
        self.layers = nn.Sequential(*layers)
        self.out_channels = previous

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


class BilateralGuidedAggregation(nn.Module):
    """BiSeNetV2's BGA: each branch gates the other at its own resolution, then the two are summed."""

    def __init__(self, channels: int = 128, semantic_scale: int = 4):
        super().__init__()
        self.semantic_scale = semantic_scale
        self.detail_keep = nn.Sequential(Conv(channels, channels, 3, groups=channels, activation=False),
                                         nn.Conv2d(channels, channels, 1))
        self.detail_down = nn.Sequential(Conv(channels, channels, 3, 2, activation=False),
                                         nn.AvgPool2d(3, 2, 1, ceil_mode=False))
        self.semantic_keep = nn.Sequential(Conv(channels, channels, 3, groups=channels, activation=False),
                                           nn.Conv2d(channels, channels, 1))
        self.semantic_up = Conv(channels, channels, 3, activation=False)
        self.merge = Conv(channels, channels, 3, activation=nn.ReLU(inplace=True))

    def forward(self, detail: torch.Tensor, semantic: torch.Tensor) -> torch.Tensor:
        size = detail.shape[-2:]
        semantic_gate = torch.sigmoid(_upsample(self.semantic_up(semantic), size))
        left = self.detail_keep(detail) * semantic_gate
        down = self.detail_down(detail)
        right = down * torch.sigmoid(_upsample(self.semantic_keep(semantic), down.shape[-2:]))
        return self.merge(left + _upsample(right, size))


class BiSeNetV2Head(nn.Module):
    def __init__(self, semantic_channels: int, num_classes: int, detail_channels: Sequence[int] = (64, 64, 128),
                 aggregation_channels: int = 128, mid_channels: int = 128):
        super().__init__()
        self.detail = DetailBranch(3, detail_channels)
        self.detail_project = (
            nn.Identity() if self.detail.out_channels == aggregation_channels
            else Conv(self.detail.out_channels, aggregation_channels, 1)
        )
        self.semantic_project = Conv(semantic_channels, aggregation_channels, 1, activation=nn.ReLU(inplace=True))
        # context embedding: global average -> BN -> 1x1, added back (BiSeNetV2's CE block)
        self.context = nn.Sequential(nn.BatchNorm2d(aggregation_channels), Conv(aggregation_channels, aggregation_channels, 1,
                                                                              activation=nn.ReLU(inplace=True)))
        self.aggregate = BilateralGuidedAggregation(aggregation_channels)
        self.classify = ClassifierHead(aggregation_channels, mid_channels, num_classes, dropout=0.1)

    def forward(self, stages: Sequence[torch.Tensor], pan: Sequence[torch.Tensor], image: torch.Tensor):
        semantic = self.semantic_project(pan[2])
        semantic = semantic + self.context(semantic.mean(dim=(2, 3), keepdim=True))
        detail = self.detail_project(self.detail(image))
        return _upsample(self.classify(self.aggregate(detail, semantic)), image.shape[-2:]), None


class YoloV5MultiTask(nn.Module):
    """YOLOv5 (backbone + PAN) with a Detect head and/or a segmentation head.

    ``forward`` returns a dict: ``detect`` (raw maps in training, decoded (N, A, 5 + nc) in eval),
    ``seg`` (logits (N, classes, H, W) at the input size) and, in training with PSPNet, ``aux``.
    """

    def __init__(self, seg_classes: int = 0, det_classes: int = 0, scale: str = "s", head: str = "psp",
                 head_channels: int = 128, aux_head: bool = True, output_stride: int = 16,
                 anchors: Sequence[Sequence[float]] = YOLOV5_ANCHORS):
        super().__init__()
        if seg_classes <= 0 and det_classes <= 0:
            raise ValueError("enable at least one task: seg_classes > 0 and/or det_classes > 0")
        self.seg_classes, self.det_classes, self.head_name = seg_classes, det_classes, head
        self.backbone = CSPDarknet(scale)
        self.neck = YoloV5PAN(scale)
        stage_channels, pan_channels = self.backbone.stage_channels, self.neck.out_channels
        self.detect = (
            YoloV5Detect(det_classes, pan_channels, tuple(tuple(a) for a in anchors), YOLOV5_STRIDES) if det_classes > 0 else None
        )
        self.segment: nn.Module | None = None
        if seg_classes > 0:
            if head == "psp":
                self.segment = PSPHead(pan_channels[0], stage_channels[2], seg_classes, head_channels, auxiliary=aux_head)
            elif head == "deeplabv3p":
                high = pan_channels[0] if output_stride == 8 else pan_channels[1]
                self.segment = DeepLabV3PlusHead(high, stage_channels[0], seg_classes, output_stride,
                                                 aspp_channels=head_channels * 2, decoder_channels=head_channels * 2)
            elif head == "bisenetv2":
                self.segment = BiSeNetV2Head(pan_channels[2], seg_classes, mid_channels=head_channels)
            else:
                raise ValueError(f"unknown segmentation head {head!r}; choose from {', '.join(SEGMENTATION_HEADS)}")

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        stages = self.backbone.forward_stages(image)
        pan = self.neck(*stages[1:])
        outputs: dict[str, torch.Tensor | list[torch.Tensor]] = {}
        if self.detect is not None:
            outputs["detect"] = self.detect(pan)
        if self.segment is not None:
            logits, aux = self.segment(stages, pan, image)
            outputs["seg"] = logits
            if aux is not None:
                outputs["aux"] = aux
        return outputs


class MultiTaskExport(nn.Module):
    """The export view: a tuple (detections, segmentation) for ONNX; segmentation as logits or class ids."""

    def __init__(self, model: YoloV5MultiTask, seg_output: str = "logits"):
        super().__init__()
        if seg_output not in ("logits", "class_ids"):
            raise ValueError(f"seg_output must be 'logits' or 'class_ids', got {seg_output!r}")
        self.model, self.seg_output = model.eval(), seg_output

    def output_names(self) -> list[str]:
        names = ["detections"] if self.model.detect is not None else []
        if self.model.segment is not None:
            names.append("seg_logits" if self.seg_output == "logits" else "seg_class_ids")
        return names

    def forward(self, image: torch.Tensor):
        outputs = self.model(image)
        result = []
        if "detect" in outputs:
            result.append(outputs["detect"])
        if "seg" in outputs:
            seg = outputs["seg"]
            result.append(seg if self.seg_output == "logits" else seg.argmax(dim=1).to(torch.int32))
        return tuple(result) if len(result) > 1 else result[0]
