"""Segmentation heads on YOLOv5 features, and the multi-task YOLOv5 network of seed 003.

The trunk gives backbone stages at strides 4/8/16/32 and the PAN outputs P3/P4/P5. Every head
returns class logits at the input resolution and a dict of training-only auxiliary logits
(empty in eval mode, so neither the export nor the runtime sees them):

- ``psp``: PSPNet (Zhao et al. 2017) on P3 (stride 8): pyramid pooling bins 1, 2, 3, 6 (each
  AdaptiveAvgPool -> 1x1 Conv-BN-ReLU to 1/4 of the input width -> bilinear upsampling), concat
  with P3 -> 3x3 conv (512 wide, the paper's) -> dropout 0.1 -> 1x1; auxiliary head (``aux``,
  loss weight 0.4) on the stride-16 backbone stage.
- ``deeplabv3p``: DeepLabV3+ (Chen et al. 2018): ASPP (256) on P4 (output stride 16: dilations 6, 12,
  18) or P3 (output stride 8: 12, 24, 36), the stride-4 stage reduced to 48 channels by a 1x1
  conv, two 3x3 decoder convs (256). No auxiliary head (the paper has none).
- ``bisenetv2``: the whole BiSeNetV2 (Yu et al. 2021) on the image, see
  :mod:`vloc_train.models.bisenetv2`; booster heads in training.

:class:`YoloV5MultiTask` combines them with the anchor-based Detect head; either part can be
switched off (segmentation-only, or the detection-only ``yolov5s``/``yolov5n`` rows).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.models.bisenetv2 import BiSeNetV2Head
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
    """PSPNet's head: pyramid pooling, 3x3 conv ``mid_channels`` wide (512 in the paper), dropout 0.1, 1x1.

    The auxiliary head (3x3 conv to a quarter of its input width, as PSPNet's 1024 -> 256 on
    res4b22, dropout 0.1, 1x1) reads the stride-16 stage and runs in training only.
    """

    uses_trunk = True

    def __init__(self, in_channels: int, aux_channels: int, num_classes: int, mid_channels: int = 512,
                 bins: Sequence[int] = (1, 2, 3, 6), dropout: float = 0.1, auxiliary: bool = True):
        super().__init__()
        self.pyramid = PyramidPooling(in_channels, bins)
        self.classify = ClassifierHead(self.pyramid.out_channels, mid_channels, num_classes, dropout)
        self.auxiliary = ClassifierHead(aux_channels, max(aux_channels // 4, 32), num_classes, dropout) if auxiliary else None

    def remove_training_heads(self) -> None:
        """Drop the auxiliary head (it never runs in eval mode; the export carries no weights for it)."""
        self.auxiliary = None

    def forward(self, stages: Sequence[torch.Tensor], pan: Sequence[torch.Tensor],
                image: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        logits = _upsample(self.classify(self.pyramid(pan[0])), image.shape[-2:])
        aux: dict[str, torch.Tensor] = {}
        if self.auxiliary is not None and self.training:
            aux["aux"] = _upsample(self.auxiliary(stages[2]), image.shape[-2:])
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
    """ASPP on the high-level map, upsampled to stride 4, concat with the 48-channel low-level projection, two 3x3 convs, 1x1."""

    uses_trunk = True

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

    def remove_training_heads(self) -> None:
        """DeepLabV3+ has no training-only heads."""

    def forward(self, stages: Sequence[torch.Tensor], pan: Sequence[torch.Tensor],
                image: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        high = pan[0] if self.output_stride == 8 else pan[1]
        low = self.low_level(stages[0])
        context = _upsample(self.aspp(high), low.shape[-2:])
        logits = self.classifier(self.decoder(torch.cat((context, low), dim=1)))
        return _upsample(logits, image.shape[-2:]), {}


class YoloV5MultiTask(nn.Module):
    """YOLOv5 (backbone + PAN) with a Detect head and/or a segmentation head.

    ``forward`` returns a dict: ``detect`` (raw maps in training, decoded (N, A, 5 + nc) in eval),
    ``seg`` (logits (N, classes, H, W) at the input size) and, in training, ``aux``: a dict of the
    training-only logits (PSPNet's ``aux``, BiSeNetV2's ``booster_*``) when the head has any.

    ``head_channels`` is the width of the head's main layer: PSPNet's 3x3 conv after the pyramid
    (512 in the paper), DeepLabV3+'s ASPP and decoder (256), BiSeNetV2's segmentation head ``C_t``
    (1024). ``aux_head`` switches PSPNet's auxiliary head and BiSeNetV2's boosters on
    (DeepLabV3+ has none). The trunk is built only when a part reads it: a segmentation-only
    BiSeNetV2 is BiSeNetV2 alone.
    """

    def __init__(self, seg_classes: int = 0, det_classes: int = 0, scale: str = "s", head: str = "psp",
                 head_channels: int = 512, aux_head: bool = True, output_stride: int = 16,
                 anchors: Sequence[Sequence[float]] = YOLOV5_ANCHORS):
        super().__init__()
        if seg_classes <= 0 and det_classes <= 0:
            raise ValueError("enable at least one task: seg_classes > 0 and/or det_classes > 0")
        if seg_classes > 0 and head not in SEGMENTATION_HEADS:
            raise ValueError(f"unknown segmentation head {head!r}; choose from {', '.join(SEGMENTATION_HEADS)}")
        self.seg_classes, self.det_classes, self.head_name = seg_classes, det_classes, head
        needs_trunk = det_classes > 0 or head != "bisenetv2"
        self.backbone = CSPDarknet(scale) if needs_trunk else None
        self.neck = YoloV5PAN(scale) if needs_trunk else None
        self.detect = (
            YoloV5Detect(det_classes, self.neck.out_channels, tuple(tuple(a) for a in anchors), YOLOV5_STRIDES)
            if det_classes > 0 else None
        )
        self.segment: nn.Module | None = None
        if seg_classes > 0:
            if head == "bisenetv2":
                self.segment = BiSeNetV2Head(seg_classes, head_channels=head_channels, boosters=aux_head)
            else:
                stage_channels, pan_channels = self.backbone.stage_channels, self.neck.out_channels
                if head == "psp":
                    self.segment = PSPHead(pan_channels[0], stage_channels[2], seg_classes, head_channels, auxiliary=aux_head)
                else:
                    high = pan_channels[0] if output_stride == 8 else pan_channels[1]
                    self.segment = DeepLabV3PlusHead(high, stage_channels[0], seg_classes, output_stride,
                                                     aspp_channels=head_channels, decoder_channels=head_channels)

    def remove_training_heads(self) -> YoloV5MultiTask:
        """Drop the heads that run in training only (auxiliary, boosters); eval outputs are unchanged."""
        if self.segment is not None:
            self.segment.remove_training_heads()
        return self

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor] | dict[str, torch.Tensor]]:
        stages = pan = None
        if self.backbone is not None:
            stages = self.backbone.forward_stages(image)
            pan = self.neck(*stages[1:])
        outputs: dict[str, torch.Tensor | list[torch.Tensor] | dict[str, torch.Tensor]] = {}
        if self.detect is not None:
            outputs["detect"] = self.detect(pan)
        if self.segment is not None:
            logits, aux = self.segment(stages, pan, image)
            outputs["seg"] = logits
            if aux:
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
