"""YOLOv8 detectors (scales n and s) written as plain Python, plus the Lightv8n variants of seed 002.

Layer numbers in comments follow the reference YOLOv8 graph (0-22) so the per-layer
parameter counts of REFERENCE.md can be checked one by one.

Variants are three independent choices:

* ``head``: ``detect`` (reference) or ``gdetect``. GDetect replaces **every 3x3
  convolution of the head** (the two per branch, box and class, at every level) with
  ``GhostConv(k=3)``; the final 1x1 prediction convolutions stay plain ``Conv2d`` because
  a Ghost split of a linear output layer would halve its rank. ``gdetect_single`` is the
  other reading of the paper's "two parallel convolution layers" (one GhostConv per branch,
  the two branches being the two layers), cheaper to run; not the default.
* ``structure``: ``full`` (three heads on layers 15/18/21, strides 8/16/32) or ``trim``
  (TrimYOLO). Trim removes backbone layers 7 (Conv/2) and 8 (C2f) and PAN layers 19
  (Conv/2) and 21 (C2f), as the paper says. What the paper leaves open, decided here:
  SPPF (layer 9) keeps its output width and now runs on layer 6 (stride 16), so the
  top-down upsample (layer 10) has nothing to do and goes too (the paper's "fewer
  upsampling operations"); layer 11 concatenates SPPF with layer 6 exactly as before, so
  layers 12 and 15 are unchanged. The two heads sit on the layer-15 (stride 8) and
  layer-12 (stride 16) features, as the paper's Table 5 text says ("the feature
  information from layers 12 and 15 ... the number of detection heads was reduced from
  three to two"); the PAN layers 16-18 then feed nothing and are not built.
  ``trim_heads="15_18"`` is the other reading (heads on the PAN outputs 15 and 18,
  layers 16-18 kept); docs/detection.md compares both with the paper's figures.
* the box loss (``vloc_train.losses``), which does not change the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from vloc_train.models.blocks import SPPF, C2f, Concat, Conv, GhostConv, Upsample, scale_channels, scale_depth

HEADS = ("detect", "gdetect", "gdetect_single")
STRUCTURES = ("full", "trim")
TRIM_HEADS = ("12_15", "15_18")


@dataclass(frozen=True)
class YoloScale:
    depth: float
    width: float
    max_channels: int


YOLOV8_SCALES: dict[str, YoloScale] = {
    "n": YoloScale(0.33, 0.25, 1024),
    "s": YoloScale(0.33, 0.50, 1024),
}


def make_anchors(
    feature_sizes: list[tuple[int, int]], strides: list[int], device: torch.device, dtype: torch.dtype, offset: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor centres in grid units (A, 2) as (x, y) and the stride of each anchor (A, 1)."""
    points, stride_list = [], []
    for (height, width), stride in zip(feature_sizes, strides):
        xs = torch.arange(width, device=device, dtype=dtype) + offset
        ys = torch.arange(height, device=device, dtype=dtype) + offset
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        points.append(torch.stack((grid_x, grid_y), -1).reshape(-1, 2))
        stride_list.append(torch.full((height * width, 1), float(stride), device=device, dtype=dtype))
    return torch.cat(points), torch.cat(stride_list)


def dfl_expectation(distribution: torch.Tensor, reg_max: int) -> torch.Tensor:
    """Distribution Focal Loss decoding: (..., 4 * reg_max) logits -> (..., 4) expected ltrb distances in bins."""
    shape = distribution.shape
    probabilities = distribution.reshape(*shape[:-1], 4, reg_max).softmax(-1)
    bins = torch.arange(reg_max, device=distribution.device, dtype=probabilities.dtype)
    return (probabilities * bins).sum(-1)


def distances_to_boxes(distances: torch.Tensor, anchor_points: torch.Tensor) -> torch.Tensor:
    """ltrb distances from anchor points -> xyxy boxes (same units)."""
    left_top, right_bottom = distances.chunk(2, -1)
    return torch.cat((anchor_points - left_top, anchor_points + right_bottom), -1)


def boxes_to_distances(anchor_points: torch.Tensor, boxes_xyxy: torch.Tensor, max_distance: float) -> torch.Tensor:
    """xyxy boxes -> ltrb distances from anchor points, clamped to the DFL range."""
    left_top, right_bottom = boxes_xyxy.chunk(2, -1)
    return torch.cat((anchor_points - left_top, right_bottom - anchor_points), -1).clamp(0, max_distance)


class DFL(nn.Module):
    """DFL decoding as a fixed 1x1 convolution over the bins (weights 0..reg_max-1, never trained).

    Kept as a module (not only :func:`dfl_expectation`) because the reference counts its
    ``reg_max`` weights in the model's parameters (3,157,200 for YOLOv8n).
    """

    def __init__(self, reg_max: int = 16):
        super().__init__()
        self.reg_max = reg_max
        self.conv = nn.Conv2d(reg_max, 1, 1, bias=False).requires_grad_(False)
        with torch.no_grad():
            self.conv.weight.copy_(torch.arange(reg_max, dtype=torch.float32).view(1, reg_max, 1, 1))

    def forward(self, box_logits: torch.Tensor) -> torch.Tensor:
        """(N, 4 * reg_max, A) logits -> (N, 4, A) expected distances in bins.

        The softmax over the bins and its expectation are written out (max, exp, two sums)
        rather than as ``softmax`` + the 1x1 convolution: the same function, but onnxruntime
        runs a Softmax over a non-last axis as transpose + softmax + transpose and lays the
        16-channel convolution out in NCHWc with two reorders, which cost 25 ms for the
        2000 anchors of a 320 input on 2 threads where these elementwise ops take 0.3 ms
        (scripts/bench_lightv8n.py; docs/detection.md).
        """
        batch, _, anchors = box_logits.shape
        logits = box_logits.view(batch, 4, self.reg_max, anchors)
        weights = (logits - logits.amax(2, keepdim=True)).exp()
        bins = self.conv.weight.view(1, 1, self.reg_max, 1).to(weights.dtype)
        return (weights * bins).sum(2) / weights.sum(2)


class DetectHead(nn.Module):
    """Decoupled anchor-free head: per level a box branch (4 x reg_max DFL logits) and a class branch.

    ``ghost=True`` builds GDetect: each 3x3 Conv becomes a GhostConv. ``branch_depth`` is the
    number of 3x3 blocks per branch before its 1x1 prediction (2 in YOLOv8).
    """

    def __init__(self, num_classes: int, in_channels: tuple[int, ...], strides: tuple[int, ...], reg_max: int = 16, ghost: bool = False,
                 branch_depth: int = 2):  # fmt: skip
        super().__init__()
        self.num_classes = num_classes
        self.reg_max = reg_max
        self.strides = tuple(int(s) for s in strides)
        self.outputs_per_anchor = 4 * reg_max + num_classes
        box_width = max(16, in_channels[0] // 4, 4 * reg_max)
        class_width = max(in_channels[0], min(num_classes, 100))
        if branch_depth < 1:
            raise ValueError(f"branch_depth must be >= 1, got {branch_depth}")
        block = GhostConv if ghost else Conv

        def branch(c_in: int, width: int, outputs: int) -> nn.Sequential:
            blocks = [block(c_in if index == 0 else width, width, 3) for index in range(branch_depth)]
            return nn.Sequential(*blocks, nn.Conv2d(width, outputs, 1))

        self.box_branches = nn.ModuleList(branch(c, box_width, 4 * reg_max) for c in in_channels)
        self.class_branches = nn.ModuleList(branch(c, class_width, num_classes) for c in in_channels)
        self.dfl = DFL(reg_max)
        self.initialise_biases()

    def initialise_biases(self, image_size: int = 640) -> None:
        """Priors that make early training stable: box logits flat, class probability ~5 objects per 640^2 image."""
        for box_branch, class_branch, stride in zip(self.box_branches, self.class_branches, self.strides):
            nn.init.constant_(box_branch[-1].bias, 1.0)
            nn.init.constant_(class_branch[-1].bias, math.log(5 / self.num_classes / (image_size / stride) ** 2))

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Raw per-level maps (N, 4 * reg_max + nc, H, W)."""
        return [torch.cat((box(x), cls(x)), 1) for x, box, cls in zip(features, self.box_branches, self.class_branches)]

    def decode(self, raw: list[torch.Tensor]) -> torch.Tensor:
        """Raw maps -> (N, 4 + nc, A): cx, cy, w, h in input pixels, then sigmoid class scores."""
        batch = raw[0].shape[0]
        flat = torch.cat([x.reshape(batch, self.outputs_per_anchor, -1) for x in raw], 2)
        box_logits, class_logits = flat.split((4 * self.reg_max, self.num_classes), 1)
        return self._decode_flat(box_logits, class_logits, [tuple(x.shape[2:]) for x in raw])

    def predict(self, features: list[torch.Tensor]) -> torch.Tensor:
        """Features -> decoded (N, 4 + nc, A), equal to ``decode(forward(features))``.

        The deployment path (``YOLOv8.predict``, so the ONNX export): box and class maps are
        flattened separately instead of concatenated per level and split again, which in
        onnxruntime is a concat of a 64- and a 13-channel map (out of its blocked layout)
        per level, a concat over levels and a split.
        """
        batch = features[0].shape[0]
        box_maps = [box(x) for x, box in zip(features, self.box_branches)]
        class_maps = [cls(x) for x, cls in zip(features, self.class_branches)]
        box_logits = torch.cat([x.reshape(batch, 4 * self.reg_max, -1) for x in box_maps], 2)
        class_logits = torch.cat([x.reshape(batch, self.num_classes, -1) for x in class_maps], 2)
        return self._decode_flat(box_logits, class_logits, [tuple(x.shape[2:]) for x in box_maps])

    def _decode_flat(
        self, box_logits: torch.Tensor, class_logits: torch.Tensor, feature_sizes: list[tuple[int, int]]
    ) -> torch.Tensor:
        """(N, 4 * reg_max, A) and (N, nc, A) logits -> (N, 4 + nc, A) decoded predictions."""
        # int(): the anchors depend only on the spatial sizes, fixed in an exported graph, so a
        # trace records them as constants instead of shape arithmetic (Shape/Range/Expand ops).
        sizes = [(int(height), int(width)) for height, width in feature_sizes]
        anchor_points, anchor_strides = make_anchors(sizes, list(self.strides), box_logits.device, box_logits.dtype)
        points, strides = anchor_points.transpose(0, 1), anchor_strides.transpose(0, 1)  # (2, A), (1, A)
        distances = self.dfl(box_logits)  # (N, 4, A): left, top, right, bottom in grid units
        top_left = (points - distances[:, :2]) * strides
        bottom_right = (points + distances[:, 2:]) * strides
        xy = (top_left + bottom_right) / 2
        wh = bottom_right - top_left
        return torch.cat((xy, wh, class_logits.sigmoid()), 1)


class YOLOv8(nn.Module):
    """YOLOv8 detector. ``forward`` gives the raw per-level maps; ``predict`` the decoded (N, 4 + nc, A)."""

    def __init__(
        self, num_classes: int = 80, scale: str = "n", head: str = "detect", structure: str = "full", reg_max: int = 16,
        in_channels: int = 3, trim_heads: str = "12_15",
    ):
        super().__init__()
        if scale not in YOLOV8_SCALES:
            raise ValueError(f"unknown YOLOv8 scale {scale!r}; choose from {', '.join(YOLOV8_SCALES)}")
        if head not in HEADS:
            raise ValueError(f"unknown detection head {head!r}; choose from {', '.join(HEADS)}")
        if structure not in STRUCTURES:
            raise ValueError(f"unknown structure {structure!r}; choose from {', '.join(STRUCTURES)}")
        if trim_heads not in TRIM_HEADS:
            raise ValueError(f"unknown trim_heads {trim_heads!r}; choose from {', '.join(TRIM_HEADS)}")
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        s = YOLOV8_SCALES[scale]
        self.scale, self.head_type, self.structure, self.num_classes = scale, head, structure, num_classes
        self.trim_heads = trim_heads if structure == "trim" else None

        def ch(channels: int) -> int:
            return scale_channels(channels, s.width, s.max_channels)

        def reps(repeats: int) -> int:
            return scale_depth(repeats, s.depth)

        trim = structure == "trim"
        # Backbone
        self.layer0 = Conv(in_channels, ch(64), 3, 2)
        self.layer1 = Conv(ch(64), ch(128), 3, 2)
        self.layer2 = C2f(ch(128), ch(128), reps(3), shortcut=True)
        self.layer3 = Conv(ch(128), ch(256), 3, 2)
        self.layer4 = C2f(ch(256), ch(256), reps(6), shortcut=True)  # stride 8
        self.layer5 = Conv(ch(256), ch(512), 3, 2)
        self.layer6 = C2f(ch(512), ch(512), reps(6), shortcut=True)  # stride 16
        if not trim:
            self.layer7 = Conv(ch(512), ch(1024), 3, 2)
            self.layer8 = C2f(ch(1024), ch(1024), reps(3), shortcut=True)  # stride 32
        self.layer9 = SPPF(ch(512) if trim else ch(1024), ch(1024), 5)
        # Top-down path (FPN)
        self.upsample = Upsample(2.0)  # layers 10 and 13 (parameter-free, shared)
        self.concat = Concat(1)  # layers 11, 14, 17, 20
        self.layer12 = C2f(ch(1024) + ch(512), ch(512), reps(3))
        self.layer15 = C2f(ch(512) + ch(256), ch(256), reps(3))  # P3, stride 8
        # Bottom-up path (PAN)
        self.has_pan_p4 = not (trim and trim_heads == "12_15")
        if self.has_pan_p4:
            self.layer16 = Conv(ch(256), ch(256), 3, 2)
            self.layer18 = C2f(ch(256) + ch(512), ch(512), reps(3))  # P4, stride 16
        if not trim:
            self.layer19 = Conv(ch(512), ch(512), 3, 2)
            self.layer21 = C2f(ch(512) + ch(1024), ch(1024), reps(3))  # P5, stride 32
        if trim:
            head_channels, strides = (ch(256), ch(512)), (8, 16)
        else:
            head_channels, strides = (ch(256), ch(512), ch(1024)), (8, 16, 32)
        ghost = head.startswith("gdetect")
        self.head = DetectHead(num_classes, head_channels, strides, reg_max, ghost=ghost, branch_depth=1 if head == "gdetect_single" else 2)  # layer 22
        self.strides = strides
        self.reg_max = reg_max

    @property
    def max_stride(self) -> int:
        return max(self.strides)

    def forward_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every named stage output (``"layer4"``, ``"layer15"``...) for feature extraction and tests."""
        out: dict[str, torch.Tensor] = {}
        out["layer0"] = x = self.layer0(x)
        out["layer1"] = x = self.layer1(x)
        out["layer2"] = x = self.layer2(x)
        out["layer3"] = x = self.layer3(x)
        out["layer4"] = x = self.layer4(x)
        out["layer5"] = x = self.layer5(x)
        out["layer6"] = x = self.layer6(x)
        if self.structure == "full":
            out["layer7"] = x = self.layer7(x)
            out["layer8"] = x = self.layer8(x)
            out["layer9"] = x = self.layer9(x)
            top = self.upsample(x)
        else:
            out["layer9"] = x = self.layer9(x)
            top = x  # SPPF already at stride 16: no upsample (see module docstring)
        out["layer12"] = x = self.layer12(self.concat([top, out["layer6"]]))
        out["layer15"] = x = self.layer15(self.concat([self.upsample(x), out["layer4"]]))
        if self.has_pan_p4:
            out["layer18"] = x = self.layer18(self.concat([self.layer16(x), out["layer12"]]))
        if self.structure == "full":
            out["layer21"] = self.layer21(self.concat([self.layer19(x), out["layer9"]]))
        return out

    def head_inputs(self, features: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        if self.structure == "full":
            names: tuple[str, ...] = ("layer15", "layer18", "layer21")
        else:
            names = ("layer15", "layer12") if self.trim_heads == "12_15" else ("layer15", "layer18")
        return [features[name] for name in names]

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        return self.head(self.head_inputs(self.forward_features(x)))

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Decoded (N, 4 + nc, A) predictions, equal to ``head.decode(forward(x))`` (see ``DetectHead.predict``)."""
        return self.head.predict(self.head_inputs(self.forward_features(x)))


class DecodedDetector(nn.Module):
    """Export wrapper: image (N, 3, H, W) in 0-1 RGB -> (N, 4 + nc, A) decoded predictions."""

    def __init__(self, model: YOLOv8):
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.predict(images)


def build_yolov8(
    num_classes: int = 80, scale: str = "n", head: str = "detect", structure: str = "full", reg_max: int = 16, trim_heads: str = "12_15"
) -> YOLOv8:
    """The builder Hydra model configs call: every variant is a choice of head / structure / scale / nc."""
    return YOLOv8(num_classes=num_classes, scale=scale, head=head, structure=structure, reg_max=reg_max, trim_heads=trim_heads)
