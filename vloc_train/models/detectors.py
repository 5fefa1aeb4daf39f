"""The detection family's architectures behind one switch, ``DetectionModule(architecture=...)``.

Every architecture gives the same interface, so training, evaluation, export and the runtime
do not depend on which one is chosen: ``model(images)`` returns the raw per-level maps the loss
takes, ``model.head.decode(raw)`` the (N, 4 + nc, A) predictions (cx, cy, w, h in input pixels,
then class scores; anchor-based heads multiply objectness into them), and ``model.strides`` the
levels' strides.

| architecture | network | head | loss |
|---|---|---|---|
| ``yolov8`` (default) | :mod:`~vloc_train.models.yolov8` (n, s; GDetect, TrimYOLO) | anchor-free, DFL | TAL (:class:`~vloc_train.losses.detection.DetectionLoss`) |
| ``yolov6`` | :mod:`~vloc_train.models.yolov6` (n) | anchor-free, direct distances | TAL, YOLOv6's assigner settings |
| ``yolov5`` | :class:`~vloc_train.models.yolov5.YoloV5Detector` (n, s, m, l) | anchor-based | YOLOv5 (:class:`~vloc_train.losses.yolov5_detection.AnchorDetectionLoss`) |
| ``yolov3`` | :mod:`~vloc_train.models.yolov3` (Darknet-53, seed 001) | anchor-based, P3-P5 | YOLOv5 |
| ``yolov3_tiny`` | :mod:`~vloc_train.models.yolov3_tiny` | anchor-based, P4 and P5 | YOLOv5 |
| ``yolov7_tiny`` | :mod:`~vloc_train.models.yolov7_tiny` | anchor-based | YOLOv5 |
"""

from __future__ import annotations

from typing import Any

from torch import nn
from vloc_runtime.subcommands import CommandError

from vloc_train.losses.detection import DetectionLoss
from vloc_train.losses.yolov5_detection import BOX_IOU_KINDS, AnchorDetectionLoss
from vloc_train.models.yolov3 import YoloV3
from vloc_train.models.yolov3_tiny import YoloV3Tiny
from vloc_train.models.yolov5 import YOLOV5_SCALES, YoloV5Detector
from vloc_train.models.yolov6 import YOLOV6_ASSIGNER, YOLOV6_SCALES, YoloV6
from vloc_train.models.yolov7_tiny import YoloV7Tiny
from vloc_train.models.yolov8 import HEADS, STRUCTURES, TRIM_HEADS, YOLOV8_SCALES, build_yolov8

ARCHITECTURES = ("yolov8", "yolov3", "yolov3_tiny", "yolov5", "yolov6", "yolov7_tiny")
ANCHOR_BASED = ("yolov3", "yolov3_tiny", "yolov5", "yolov7_tiny")
SCALES: dict[str, tuple[str, ...]] = {
    "yolov8": tuple(YOLOV8_SCALES),
    "yolov3": ("full",),
    "yolov3_tiny": ("tiny",),
    "yolov5": tuple(YOLOV5_SCALES),
    "yolov6": tuple(YOLOV6_SCALES),
    "yolov7_tiny": ("tiny",),
}
BOX_LOSSES_TAL = ("ciou", "giou", "diou", "iou", "wiou_v1", "wiou_v2", "wiou_v3")


def _choose(field: str, value: Any, allowed: tuple[Any, ...], architecture: str | None = None) -> None:
    if value not in allowed:
        where = f" for architecture {architecture}" if architecture else ""
        raise CommandError(
            f"model.{field} {value!r} does not apply{where}; allowed: {', '.join(str(a) for a in allowed)}"
        )


def check_options(
    architecture: str, scale: str, head: str, structure: str, trim_heads: str, reg_max: int, box_loss: str
) -> None:
    """Refuse, in one line naming the field and the allowed values, an option the architecture does not have.

    ``head`` (detect | gdetect), ``structure`` (full | trim) and ``trim_heads`` belong to YOLOv8;
    the other architectures take ``head=detect`` and ``structure=full`` only. ``reg_max`` applies to
    the anchor-free heads (YOLOv8: DFL bins; YOLOv6: 0 for direct distances or >= 2 DFL bins) and is
    ignored by the anchor-based ones, whose box loss is giou or ciou.
    """
    _choose("architecture", architecture, ARCHITECTURES)
    _choose("scale", scale, SCALES[architecture], architecture)
    if architecture == "yolov8":
        _choose("head", head, HEADS, architecture)
        _choose("structure", structure, STRUCTURES, architecture)
        _choose("trim_heads", trim_heads, TRIM_HEADS, architecture)
    else:
        _choose("head", head, ("detect",), architecture)
        _choose("structure", structure, ("full",), architecture)
    if architecture == "yolov6" and (reg_max == 1 or reg_max < 0):
        raise CommandError(
            f"model.reg_max {reg_max} does not apply for architecture yolov6; allowed: 0 (direct distances) or >= 2"
        )
    _choose(
        "box_loss", box_loss, BOX_IOU_KINDS if architecture in ANCHOR_BASED else BOX_LOSSES_TAL, architecture
    )


def build_detector(
    architecture: str,
    num_classes: int,
    scale: str = "n",
    head: str = "detect",
    structure: str = "full",
    reg_max: int = 16,
    trim_heads: str = "12_15",
) -> nn.Module:
    """The network of ``architecture`` (options checked by :func:`check_options` first)."""
    if architecture == "yolov8":
        return build_yolov8(num_classes, scale, head, structure, reg_max, trim_heads)
    if architecture == "yolov6":
        return YoloV6(num_classes, scale, reg_max)
    if architecture == "yolov5":
        return YoloV5Detector(num_classes, scale)
    if architecture == "yolov3":
        return YoloV3(num_classes)
    if architecture == "yolov3_tiny":
        return YoloV3Tiny(num_classes)
    if architecture == "yolov7_tiny":
        return YoloV7Tiny(num_classes)
    raise CommandError(f"model.architecture {architecture!r} is unknown; allowed: {', '.join(ARCHITECTURES)}")


def build_detection_loss(
    architecture: str,
    model: nn.Module,
    num_classes: int,
    reg_max: int,
    box_loss: str,
    box_gain: float,
    cls_gain: float,
    dfl_gain: float,
    obj_gain: float,
    wiou_alpha: float,
    wiou_delta: float,
    wiou_momentum: float,
) -> nn.Module:
    """The loss of ``architecture``: ``loss(raw, targets) -> (total x batch, detached parts)``, parts named by ``part_names``."""
    if architecture in ANCHOR_BASED:
        return AnchorDetectionLoss(
            num_classes, model.head.anchors, model.strides, box_loss, box_gain, obj_gain, cls_gain
        )
    assigner = YOLOV6_ASSIGNER if architecture == "yolov6" else {}
    return DetectionLoss(
        num_classes, model.strides, reg_max, box_loss, box_gain, cls_gain, dfl_gain,
        wiou_alpha=wiou_alpha, wiou_delta=wiou_delta, wiou_momentum=wiou_momentum, **assigner,
    )  # fmt: skip


def describe_architecture(
    architecture: str, scale: str, head: str, structure: str, trim_heads: str, reg_max: int, box_loss: str
) -> dict[str, Any]:
    """The ``architecture`` entry of the ONNX metadata (YOLOv8's is unchanged from before the switch)."""
    if architecture == "yolov8":
        return {
            "family": "yolov8",
            "scale": scale,
            "head": head,
            "structure": structure,
            "trim_heads": trim_heads,
            "box_loss": box_loss,
        }
    description: dict[str, Any] = {"family": architecture, "scale": scale, "box_loss": box_loss}
    description["head"] = (
        "anchor-based (objectness x class scores)" if architecture in ANCHOR_BASED else "anchor-free"
    )
    if architecture == "yolov6":
        description["reg_max"] = reg_max
    return description
