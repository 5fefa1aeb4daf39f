"""BiSeNetV2 (Yu et al., IJCV 2021) as the third segmentation head of seed 003's YOLOv5s.

The paper's network is two branches on the image, fused by guided aggregation:

- detail branch: stages S1-S3 of 3x3 Conv-BN-ReLU (64, 64, 128 channels; 2, 3, 3 layers, the first
  of each at stride 2), output stride 8;
- semantic branch: Stem block (16 channels, stride 4) -> gather-and-expand (GE) layers
  (S3: 32, S4: 64, S5: 128 channels; expansion 6) -> Context Embedding block (global average
  pooling, BN, 1x1 conv, broadcast add, final 3x3 conv), output stride 32;
- bilateral guided aggregation (BGA, 128 channels) and a segmentation head (3x3 conv of width
  ``C_t`` -> dropout 0.1 -> 1x1 classifier -> bilinear upsampling);
- booster training: auxiliary segmentation heads on the stem, S3, S4 and the last GE layer of S5
  (before the CE block), in training only; each adds its cross-entropy (weight 1 in the paper).

Seed 003 only says it puts a BiSeNetV2 head on YOLOv5s. We keep the paper's two branches
whole, on the image: the semantic branch is BiSeNetV2's own and does not read YOLOv5's
features, so the head is a complete BiSeNetV2 beside the YOLOv5s trunk (which then serves the
Detect head only). Every ``Conv2d`` of the paper's Table 1 is Conv-BN-ReLU (its notation); the
paper draws no activation after the depthwise convolutions, and none is added here.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from vloc_train.models.blocks import Conv

EXPANSION = 6
# Where the booster heads sit: stem output (stride 4), end of S3 (8), S4 (16), S5 before the CE block (32).
BOOSTER_POSITIONS = ("stem", "s3", "s4", "s5")


def _upsample(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    return F.interpolate(x, size=(int(size[0]), int(size[1])), mode="bilinear", align_corners=False)


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1) -> Conv:
    """The paper's ``Conv2d``: convolution, BatchNorm, ReLU (fusable like every Conv)."""
    return Conv(in_channels, out_channels, kernel, stride, activation=nn.ReLU(inplace=True))


def conv_bn(in_channels: int, out_channels: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> Conv:
    """Convolution and BatchNorm without activation (the GE layers' depthwise and projection convs)."""
    return Conv(in_channels, out_channels, kernel, stride, groups=groups, activation=False)


class DetailBranch(nn.Module):
    """Stages S1-S3: (64, 64, 128) channels, 2 / 3 / 3 layers of 3x3 Conv-BN-ReLU, the first of each at stride 2."""

    def __init__(self, in_channels: int = 3, channels: Sequence[int] = (64, 64, 128), layers: Sequence[int] = (2, 3, 3)):
        super().__init__()
        if len(channels) != len(layers):
            raise ValueError(f"detail branch: {len(channels)} stage widths for {len(layers)} stages")
        stages: list[nn.Module] = []
        previous = in_channels
        for width, repeats in zip(channels, layers):
            stage = [conv_bn_relu(previous, int(width), 3, 2)] + [conv_bn_relu(int(width), int(width)) for _ in range(repeats - 1)]
            stages.append(nn.Sequential(*stage))
            previous = int(width)
        self.stages = nn.ModuleList(stages)
        self.out_channels = previous

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for stage in self.stages:
            x = stage(x)
        return x


class StemBlock(nn.Module):
    """3x3/2 conv, then [1x1 conv to C/2 -> 3x3/2 conv] beside a 3x3/2 max pool, concatenated -> 3x3 conv: stride 4."""

    def __init__(self, in_channels: int = 3, out_channels: int = 16):
        super().__init__()
        self.conv = conv_bn_relu(in_channels, out_channels, 3, 2)
        self.left = nn.Sequential(conv_bn_relu(out_channels, out_channels // 2, 1), conv_bn_relu(out_channels // 2, out_channels, 3, 2))
        self.right = nn.MaxPool2d(3, 2, 1)
        self.merge = conv_bn_relu(2 * out_channels, out_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        return self.merge(torch.cat((self.left(x), self.right(x)), dim=1))


class GatherExpand(nn.Module):
    """Gather-and-expand layer (the paper's Fig. 5 b, c).

    Stride 1: 3x3 conv -> 3x3 depthwise conv expanding to ``expansion`` x the channels -> 1x1
    projection, plus the identity, then ReLU. Stride 2: the depthwise step is a stride-2
    expanding depthwise conv followed by a second 3x3 depthwise conv, and the shortcut is a
    3x3/2 depthwise conv + 1x1 conv.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, expansion: int = EXPANSION):
        super().__init__()
        if stride not in (1, 2):
            raise ValueError(f"GE layer stride must be 1 or 2, got {stride}")
        if stride == 1 and in_channels != out_channels:
            raise ValueError(f"a stride-1 GE layer keeps its width ({in_channels} -> {out_channels} given)")
        expanded = in_channels * expansion
        self.stride = stride
        self.gather = conv_bn_relu(in_channels, in_channels, 3)
        depthwise: list[nn.Module] = [conv_bn(in_channels, expanded, 3, stride, groups=in_channels)]
        if stride == 2:
            depthwise.append(conv_bn(expanded, expanded, 3, 1, groups=expanded))
        self.expand = nn.Sequential(*depthwise)
        self.project = conv_bn(expanded, out_channels, 1)
        self.shortcut: nn.Module = (
            nn.Identity() if stride == 1
            else nn.Sequential(conv_bn(in_channels, in_channels, 3, 2, groups=in_channels), conv_bn(in_channels, out_channels, 1))
        )
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.project(self.expand(self.gather(x))) + self.shortcut(x))


class ContextEmbedding(nn.Module):
    """CE block: global average pooling -> BN -> 1x1 Conv-BN-ReLU, added to the input, then the final 3x3 conv."""

    def __init__(self, channels: int = 128):
        super().__init__()
        self.pool_norm = nn.BatchNorm2d(channels)
        self.pool_conv = conv_bn_relu(channels, channels, 1)
        self.final = conv_bn_relu(channels, channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        context = self.pool_conv(self.pool_norm(x.mean(dim=(2, 3), keepdim=True)))
        return self.final(x + context)


class SemanticBranch(nn.Module):
    """Stem (S1-S2) -> GE layers S3, S4, S5 -> CE. ``forward`` returns the CE output and the booster taps."""

    def __init__(self, in_channels: int = 3, channels: Sequence[int] = (16, 32, 64, 128), s5_stride1_layers: int = 3,
                 expansion: int = EXPANSION):
        super().__init__()
        if len(channels) != 4:
            raise ValueError(f"semantic branch needs 4 widths (stem, S3, S4, S5), got {list(channels)}")
        stem, s3, s4, s5 = (int(c) for c in channels)
        self.channels = (stem, s3, s4, s5)
        self.stem = StemBlock(in_channels, stem)
        self.s3 = nn.Sequential(GatherExpand(stem, s3, 2, expansion), GatherExpand(s3, s3, 1, expansion))
        self.s4 = nn.Sequential(GatherExpand(s3, s4, 2, expansion), GatherExpand(s4, s4, 1, expansion))
        self.s5 = nn.Sequential(GatherExpand(s4, s5, 2, expansion),
                                *[GatherExpand(s5, s5, 1, expansion) for _ in range(s5_stride1_layers)])
        self.context = ContextEmbedding(s5)
        self.out_channels = s5

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        taps: dict[str, torch.Tensor] = {}
        taps["stem"] = x = self.stem(x)
        taps["s3"] = x = self.s3(x)
        taps["s4"] = x = self.s4(x)
        taps["s5"] = x = self.s5(x)
        return self.context(x), taps


class BilateralGuidedAggregation(nn.Module):
    """BGA (Fig. 6): each branch gates the other at its own resolution, the two are summed, then a 3x3 conv.

    Detail (stride 8): 3x3 depthwise conv + 1x1 conv (kept at stride 8), and 3x3/2 conv + 3x3/2
    average pool (down to stride 32). Semantic (stride 32): 3x3 conv, upsampled x4, sigmoid (gates
    the detail side), and 3x3 depthwise conv + 1x1 conv, sigmoid (gates the pooled detail).
    """

    def __init__(self, channels: int = 128):
        super().__init__()
        self.detail_keep = nn.Sequential(conv_bn(channels, channels, 3, groups=channels), nn.Conv2d(channels, channels, 1, bias=False))
        self.detail_down = nn.Sequential(conv_bn(channels, channels, 3, 2), nn.AvgPool2d(3, 2, 1))
        self.semantic_keep = nn.Sequential(conv_bn(channels, channels, 3, groups=channels), nn.Conv2d(channels, channels, 1, bias=False))
        self.semantic_up = conv_bn(channels, channels, 3)
        self.merge = conv_bn_relu(channels, channels, 3)

    def forward(self, detail: torch.Tensor, semantic: torch.Tensor) -> torch.Tensor:
        size = detail.shape[-2:]
        left = self.detail_keep(detail) * torch.sigmoid(_upsample(self.semantic_up(semantic), size))
        down = self.detail_down(detail)
        right = down * torch.sigmoid(self.semantic_keep(semantic))
        return self.merge(left + _upsample(right, size))


class SegmentHead(nn.Module):
    """Fig. 7: 3x3 Conv-BN-ReLU (``C_t`` wide) -> dropout 0.1 -> 1x1 classifier (upsampled by the caller)."""

    def __init__(self, in_channels: int, mid_channels: int, num_classes: int, dropout: float = 0.1):
        super().__init__()
        self.conv = conv_bn_relu(in_channels, mid_channels, 3)
        self.dropout = nn.Dropout2d(dropout)
        self.classifier = nn.Conv2d(mid_channels, num_classes, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.classifier(self.dropout(self.conv(x)))


class BiSeNetV2Head(nn.Module):
    """The whole BiSeNetV2 on the image, with booster heads in training.

    ``forward(stages, pan, image)`` (the segmentation-head interface of ``YoloV5MultiTask``;
    ``stages`` and ``pan`` are not read) returns the logits at the input size and a dict of the
    booster logits (``booster_stem``, ``booster_s3``, ``booster_s4``, ``booster_s5``), empty in
    eval mode and when ``boosters`` is False.
    """

    uses_trunk = False

    def __init__(self, num_classes: int, detail_channels: Sequence[int] = (64, 64, 128),
                 semantic_channels: Sequence[int] = (16, 32, 64, 128), aggregation_channels: int = 128,
                 head_channels: int = 1024, boosters: bool = True, booster_channels: int = 128, expansion: int = EXPANSION):
        super().__init__()
        self.detail = DetailBranch(3, detail_channels)
        self.semantic = SemanticBranch(3, semantic_channels, expansion=expansion)
        if not (self.detail.out_channels == self.semantic.out_channels == aggregation_channels):
            raise ValueError(f"BGA fuses equal widths: detail {self.detail.out_channels}, semantic "
                             f"{self.semantic.out_channels}, aggregation {aggregation_channels}")
        self.aggregate = BilateralGuidedAggregation(aggregation_channels)
        self.classify = SegmentHead(aggregation_channels, head_channels, num_classes)
        # registered after the main classifier, so module order lists the deployed classifier first
        self.boosters = nn.ModuleDict(
            {name: SegmentHead(width, booster_channels, num_classes) for name, width in zip(BOOSTER_POSITIONS, self.semantic.channels)}
        ) if boosters else None

    def remove_training_heads(self) -> None:
        """Drop the booster heads (they never run in eval mode; the export carries no weights for them)."""
        self.boosters = None

    def forward(self, stages, pan, image: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        size = image.shape[-2:]
        semantic, taps = self.semantic(image)
        logits = _upsample(self.classify(self.aggregate(self.detail(image), semantic)), size)
        boosted: dict[str, torch.Tensor] = {}
        if self.boosters is not None and self.training:
            boosted = {f"booster_{name}": _upsample(head(taps[name]), size) for name, head in self.boosters.items()}
        return logits, boosted
