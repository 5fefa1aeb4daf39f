"""YOLOv6 v3.0, scale n (seed 002 Table 4 baseline; Li et al. 2023, "YOLOv6 v3.0: a full-scale reloading").

* Backbone, EfficientRep: a RepVGG stem at stride 2, then four stages of a stride-2 RepVGG block
  followed by a RepBlock (a chain of RepVGG blocks); the last stage ends in SimCSPSPPF. The
  stride-4 features are kept for the neck (``fuse_P2``).
* Neck, Rep-BiFPAN: the top-down path fuses each level with BiC (bidirectional concatenation:
  the upsampled deeper map, the lateral map, and the downsampled shallower map) then a
  RepBlock; the bottom-up path is PAN-like (3x3/2 convolution, concatenation, RepBlock).
* Head, efficient decoupled and anchor-free: per level a 1x1 stem, then a 3x3 class branch and a
  3x3 box branch, each with a 1x1 prediction. Boxes are ltrb distances from the cell centre in
  grid units, predicted directly (``reg_max=0``, the v3.0 N setting); ``reg_max > 0`` predicts a
  DFL distribution instead (the M/L setting).

Every RepVGG block trains as three branches (3x3 conv + BN, 1x1 conv + BN, BN identity) and
``fuse()`` turns it into one 3x3 convolution; the model's published size (4.7M parameters,
11.4 GFLOPs at 640, nc 80) is that of the deployed, fused network, as YOLOv6's README says
("estimated on deployed models"). Activations: ReLU in the backbone and neck, SiLU in the
head. Anchor-aided training's extra anchor-based branches (dropped at deployment) are not
built; see docs/detection.md.

Counting convention: the fused network here has 4,646,940 parameters at nc 80 (4.65M). The
released YOLOv6 v3.0 checkpoints also carry the anchor-aided training branches (per level a 1x1
class and a 1x1 box convolution for 3 anchors, idle at inference but still in the model object
that YOLOv6's ``get_model_info`` counts); with them, 4,704,144 = 4.7M, the published figure.
:func:`anchor_aided_parameters` gives their size so tests can check that convention without
building unused layers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.models.blocks import BN_EPS, BN_MOMENTUM, Conv, scale_channels, scale_depth
from vloc_train.models.yolov8 import DFL, distances_to_boxes, make_anchors

YOLOV6_STRIDES: tuple[int, int, int] = (8, 16, 32)
# YOLOv6 v3.0 N/S train with the task-aligned assigner at these settings (topk 13, alpha 1, beta 6).
YOLOV6_ASSIGNER = {"topk": 13, "assigner_alpha": 1.0, "assigner_beta": 6.0}


@dataclass(frozen=True)
class YoloV6Scale:
    depth: float
    width: float


YOLOV6_SCALES: dict[str, YoloV6Scale] = {"n": YoloV6Scale(0.33, 0.25)}
# Base widths and repeats of the v3.0 configs: backbone stages, then neck layers.
BACKBONE_CHANNELS = (64, 128, 256, 512, 1024)
BACKBONE_REPEATS = (1, 6, 12, 18, 6)
NECK_CHANNELS = (256, 128, 128, 256, 256, 512)
NECK_REPEATS = (12, 12, 12, 12)


def relu_conv(in_channels: int, out_channels: int, kernel: int = 1, stride: int = 1) -> Conv:
    """Conv2d + BatchNorm + ReLU (YOLOv6's ConvBNReLU)."""
    return Conv(in_channels, out_channels, kernel, stride, activation=nn.ReLU(inplace=True))


def _branch_kernel(branch: Conv) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias equal to a Conv block without activation (fused or not)."""
    conv = branch.conv
    if branch.bn is None:
        bias = (
            conv.bias if conv.bias is not None else torch.zeros(conv.out_channels, device=conv.weight.device)
        )
        return conv.weight, bias
    bn = branch.bn
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    conv_bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    return conv.weight * scale.reshape(-1, 1, 1, 1), (conv_bias - bn.running_mean) * scale + bn.bias


class RepVGGBlock(nn.Module):
    """RepVGG block (Ding et al. 2021): 3x3 conv + BN, 1x1 conv + BN and, where input and output
    shapes agree, a BN identity branch, summed, then ReLU.

    ``fuse()`` folds the three branches into one 3x3 convolution with bias (the deployed block):
    the 1x1 kernel is zero-padded to 3x3, the identity is a 3x3 kernel with a 1 at the centre of
    its own channel, and each branch's BatchNorm is folded into its kernel.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.in_channels, self.out_channels, self.stride = in_channels, out_channels, stride
        self.dense: Conv | None = Conv(in_channels, out_channels, 3, stride, activation=False)
        # The 1x1 branch at stride s is a 1x1 at stride 1 on every s-th pixel (forward subsamples):
        # the same function and weights, and it avoids a torch 2.14 CPU crash (heap corruption) in
        # the weight gradient of a strided 1x1 convolution on a 3-channel channels-last input.
        self.pointwise: Conv | None = Conv(in_channels, out_channels, 1, 1, padding=0, activation=False)
        self.identity: nn.BatchNorm2d | None = (
            nn.BatchNorm2d(in_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
            if in_channels == out_channels and stride == 1
            else None
        )
        self.fused: nn.Conv2d | None = None
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused is not None:
            return self.act(self.fused(x))
        y = self.dense(x) + self.pointwise(x[..., :: self.stride, :: self.stride] if self.stride > 1 else x)
        if self.identity is not None:
            y = y + self.identity(x)
        return self.act(y)

    @torch.no_grad()
    def fuse(self) -> None:
        """Replace the three branches by one equivalent 3x3 convolution (inference only)."""
        if self.fused is not None:
            return
        weight, bias = _branch_kernel(self.dense)
        pointwise_weight, pointwise_bias = _branch_kernel(self.pointwise)
        weight = weight + F.pad(pointwise_weight, (1, 1, 1, 1))
        bias = bias + pointwise_bias
        if self.identity is not None:
            bn = self.identity
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            identity = torch.zeros_like(weight)
            channels = torch.arange(self.in_channels, device=weight.device)
            identity[channels, channels, 1, 1] = scale
            weight = weight + identity
            bias = bias + bn.bias - bn.running_mean * scale
        fused = nn.Conv2d(self.in_channels, self.out_channels, 3, self.stride, 1, bias=True).to(weight.device)
        fused.weight.copy_(weight)
        fused.bias.copy_(bias)
        self.fused = fused
        self.dense = self.pointwise = self.identity = None


class RepBlock(nn.Sequential):
    """``repeats`` RepVGG blocks in a chain, the first changing the width."""

    def __init__(self, in_channels: int, out_channels: int, repeats: int = 1):
        super().__init__(
            RepVGGBlock(in_channels, out_channels),
            *(RepVGGBlock(out_channels, out_channels) for _ in range(repeats - 1)),
        )


class SimCSPSPPF(nn.Module):
    """CSP spatial pyramid pooling, fast, with ReLU (YOLOv6 v3.0's SimCSPSPPF).

    Main branch: 1x1, 3x3, 1x1, then the input and three chained 5x5 max-pools of it concatenated,
    1x1 and 3x3; the shortcut branch is a 1x1; both are concatenated and merged by a 1x1.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel: int = 5, expansion: float = 0.5):
        super().__init__()
        hidden = int(out_channels * expansion)
        self.reduce = relu_conv(in_channels, hidden, 1)
        self.shortcut = relu_conv(in_channels, hidden, 1)
        self.spatial = relu_conv(hidden, hidden, 3)
        self.project = relu_conv(hidden, hidden, 1)
        self.pool = nn.MaxPool2d(kernel, 1, kernel // 2)
        self.pooled_merge = relu_conv(4 * hidden, hidden, 1)
        self.pooled_spatial = relu_conv(hidden, hidden, 3)
        self.merge = relu_conv(2 * hidden, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pyramid = [self.project(self.spatial(self.reduce(x)))]
        for _ in range(3):
            pyramid.append(self.pool(pyramid[-1]))
        main = self.pooled_spatial(self.pooled_merge(torch.cat(pyramid, dim=1)))
        return self.merge(torch.cat((self.shortcut(x), main), dim=1))


class BiC(nn.Module):
    """Bidirectional concatenation (YOLOv6 v3.0's BiFusion): the deeper map upsampled by a 2x2
    transposed convolution, the lateral map through a 1x1, and the shallower map through a 1x1 and
    a 3x3/2, concatenated and merged by a 1x1."""

    def __init__(self, lateral_channels: int, shallow_channels: int, out_channels: int):
        super().__init__()
        self.lateral = relu_conv(lateral_channels, out_channels, 1)
        self.shallow = relu_conv(shallow_channels, out_channels, 1)
        self.downsample = relu_conv(out_channels, out_channels, 3, 2)
        self.upsample = nn.ConvTranspose2d(out_channels, out_channels, 2, 2, bias=True)
        self.merge = relu_conv(3 * out_channels, out_channels, 1)

    def forward(self, deeper: torch.Tensor, lateral: torch.Tensor, shallow: torch.Tensor) -> torch.Tensor:
        return self.merge(
            torch.cat(
                (self.upsample(deeper), self.lateral(lateral), self.downsample(self.shallow(shallow))), dim=1
            )
        )


class EfficientDecoupledHead(nn.Module):
    """YOLOv6's efficient decoupled head: per level a 1x1 stem (SiLU), a 3x3 class branch and a 3x3
    box branch (SiLU), a 1x1 class prediction (nc) and a 1x1 box prediction (4 distances, or
    4 x reg_max DFL logits when ``reg_max > 0``). Raw maps are (N, box + nc, H, W), box first, like
    the YOLOv8 head, so the same task-aligned loss serves both."""

    def __init__(
        self, num_classes: int, in_channels: tuple[int, ...], strides: tuple[int, ...], reg_max: int = 0
    ):
        super().__init__()
        if reg_max == 1 or reg_max < 0:
            raise ValueError(f"reg_max must be 0 (direct distances) or >= 2 (DFL bins), got {reg_max}")
        self.num_classes, self.reg_max = num_classes, reg_max
        self.strides = tuple(int(s) for s in strides)
        self.box_channels = 4 * reg_max if reg_max else 4
        self.outputs_per_anchor = self.box_channels + num_classes
        self.stems = nn.ModuleList(Conv(c, c, 1) for c in in_channels)
        self.class_convs = nn.ModuleList(Conv(c, c, 3) for c in in_channels)
        self.box_convs = nn.ModuleList(Conv(c, c, 3) for c in in_channels)
        self.class_preds = nn.ModuleList(nn.Conv2d(c, num_classes, 1) for c in in_channels)
        self.box_preds = nn.ModuleList(nn.Conv2d(c, self.box_channels, 1) for c in in_channels)
        self.dfl = DFL(reg_max) if reg_max else None
        self.initialise_biases()

    @torch.no_grad()
    def initialise_biases(self, prior: float = 0.01) -> None:
        """YOLOv6's start: predictions' weights zero, class bias at a 1 % prior, box bias 1."""
        for class_pred, box_pred in zip(self.class_preds, self.box_preds):
            nn.init.zeros_(class_pred.weight)
            nn.init.constant_(class_pred.bias, -math.log((1 - prior) / prior))
            nn.init.zeros_(box_pred.weight)
            nn.init.constant_(box_pred.bias, 1.0)

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Raw per-level maps (N, box + nc, H, W)."""
        out = []
        for x, stem, class_conv, box_conv, class_pred, box_pred in zip(
            features, self.stems, self.class_convs, self.box_convs, self.class_preds, self.box_preds
        ):
            x = stem(x)
            out.append(torch.cat((box_pred(box_conv(x)), class_pred(class_conv(x))), dim=1))
        return out

    def decode(self, raw: list[torch.Tensor]) -> torch.Tensor:
        """Raw maps -> (N, 4 + nc, A): cx, cy, w, h in input pixels, then sigmoid class scores."""
        batch = raw[0].shape[0]
        anchor_points, anchor_strides = make_anchors(
            [tuple(x.shape[2:]) for x in raw], list(self.strides), raw[0].device, raw[0].dtype
        )
        flat = torch.cat([x.reshape(batch, self.outputs_per_anchor, -1) for x in raw], 2)
        box, class_logits = flat.split((self.box_channels, self.num_classes), 1)
        distances = (self.dfl(box) if self.dfl is not None else box).transpose(1, 2)  # (N, A, 4) grid units
        boxes = distances_to_boxes(distances, anchor_points) * anchor_strides
        xy = (boxes[..., :2] + boxes[..., 2:]) / 2
        wh = boxes[..., 2:] - boxes[..., :2]
        return torch.cat((torch.cat((xy, wh), -1).transpose(1, 2), class_logits.sigmoid()), 1)


def anchor_aided_parameters(num_classes: int, in_channels: tuple[int, ...], anchors: int = 3) -> int:
    """Parameters of YOLOv6's anchor-aided training branches (not built here): per level a 1x1
    convolution to ``anchors x nc`` class logits and one to ``anchors x 4`` box values, with biases."""
    return sum((c + 1) * anchors * (num_classes + 4) for c in in_channels)


class YoloV6(nn.Module):
    """YOLOv6 v3.0 detector. ``forward`` gives the raw maps per level (P3, P4, P5); ``predict`` the decoded (N, 4 + nc, A)."""

    # The task-aligned assigner's settings YOLOv6 trains with (the detection loss reads them).
    assigner_settings = YOLOV6_ASSIGNER

    def __init__(self, num_classes: int = 80, scale: str = "n", reg_max: int = 0, in_channels: int = 3):
        super().__init__()
        if scale not in YOLOV6_SCALES:
            raise ValueError(f"unknown YOLOv6 scale {scale!r}; choose from {', '.join(YOLOV6_SCALES)}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        s = YOLOV6_SCALES[scale]
        self.scale, self.num_classes, self.reg_max = scale, num_classes, reg_max
        c = [scale_channels(channels, s.width) for channels in BACKBONE_CHANNELS]
        n = [scale_depth(repeats, s.depth) for repeats in BACKBONE_REPEATS]
        # Backbone (EfficientRep)
        self.stem = RepVGGBlock(in_channels, c[0], 2)  # stride 2
        self.stage2 = nn.Sequential(RepVGGBlock(c[0], c[1], 2), RepBlock(c[1], c[1], n[1]))  # stride 4
        self.stage3 = nn.Sequential(RepVGGBlock(c[1], c[2], 2), RepBlock(c[2], c[2], n[2]))  # stride 8
        self.stage4 = nn.Sequential(RepVGGBlock(c[2], c[3], 2), RepBlock(c[3], c[3], n[3]))  # stride 16
        self.stage5 = nn.Sequential(
            RepVGGBlock(c[3], c[4], 2), RepBlock(c[4], c[4], n[4]), SimCSPSPPF(c[4], c[4], 5)
        )  # stride 32
        # Neck (Rep-BiFPAN)
        k = [scale_channels(channels, s.width) for channels in NECK_CHANNELS]
        m = [scale_depth(repeats, s.depth) for repeats in NECK_REPEATS]
        self.reduce5 = relu_conv(c[4], k[0], 1)
        self.bic4 = BiC(c[3], c[2], k[0])
        self.top_down4 = RepBlock(k[0], k[0], m[0])
        self.reduce4 = relu_conv(k[0], k[1], 1)
        self.bic3 = BiC(c[2], c[1], k[1])
        self.out3 = RepBlock(k[1], k[1], m[1])  # P3, stride 8
        self.down3 = relu_conv(k[1], k[2], 3, 2)
        self.out4 = RepBlock(k[1] + k[2], k[3], m[2])  # P4, stride 16
        self.down4 = relu_conv(k[3], k[4], 3, 2)
        self.out5 = RepBlock(k[0] + k[4], k[5], m[3])  # P5, stride 32
        # Head
        self.head_channels = (k[1], k[3], k[5])
        self.head = EfficientDecoupledHead(num_classes, self.head_channels, YOLOV6_STRIDES, reg_max)
        self.strides = YOLOV6_STRIDES

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backbone stages (``stride4`` ... ``stride32``), the top-down maps and the neck outputs ``p3``, ``p4``, ``p5``."""
        out: dict[str, torch.Tensor] = {}
        out["stride4"] = x = self.stage2(self.stem(x))
        out["stride8"] = x = self.stage3(x)
        out["stride16"] = x = self.stage4(x)
        out["stride32"] = x = self.stage5(x)
        out["reduce5"] = reduce5 = self.reduce5(x)
        out["reduce4"] = reduce4 = self.reduce4(
            self.top_down4(self.bic4(reduce5, out["stride16"], out["stride8"]))
        )
        out["p3"] = p3 = self.out3(self.bic3(reduce4, out["stride8"], out["stride4"]))
        out["p4"] = p4 = self.out4(torch.cat((self.down3(p3), reduce4), dim=1))
        out["p5"] = self.out5(torch.cat((self.down4(p4), reduce5), dim=1))
        return out

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        features = self.forward_features(x)
        return self.head([features["p3"], features["p4"], features["p5"]])

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return self.head.decode(self.forward(x))
