"""The detection family's networks, each named in its model config by a Hydra ``_target_``.

``configs/model/<name>.yaml`` gives ``network: {_target_: <constructor>}``; :class:`DetectionModule`
builds it with :func:`build_detector`, passing ``num_classes`` and whichever of ``scale``, ``head``,
``structure``, ``reg_max``, ``trim_heads`` the constructor takes. A new architecture is a
constructor and a config file; nothing here changes. Every network gives the same interface, so
training, evaluation, export and the runtime do not depend on which one is chosen: ``model(images)``
returns the raw per-level maps the loss takes, ``model.head.decode(raw)`` the (N, 4 + nc, A)
predictions (cx, cy, w, h in input pixels, then class scores; anchor-based heads multiply
objectness into them), and ``model.strides`` the levels' strides. The loss follows the head:
an anchor-based one (:class:`~vloc_train.models.yolov5.AnchorDetectHead`) trains with the YOLOv5
loss, every other with the task-aligned one (settings from the network's ``assigner_settings``).

The built-in families have a builder each, ``<architecture>_network`` below, which checks the
options the family has:

| architecture | network | head | loss |
|---|---|---|---|
| ``yolov8`` (default) | :mod:`~vloc_train.models.yolov8` (n, s; GDetect, TrimYOLO) | anchor-free, DFL | TAL (:class:`~vloc_train.losses.detection.DetectionLoss`) |
| ``yolov6`` | :mod:`~vloc_train.models.yolov6` (n) | anchor-free, direct distances | TAL, YOLOv6's assigner settings |
| ``yolov5`` | :class:`~vloc_train.models.yolov5.YoloV5Detector` (n, s, m, l) | anchor-based | YOLOv5 (:class:`~vloc_train.losses.yolov5_detection.AnchorDetectionLoss`) |
| ``yolov3`` | :mod:`~vloc_train.models.yolov3` (Darknet-53, seed 001) | anchor-based, P3-P5 | YOLOv5 |
| ``yolov3_tiny`` | :mod:`~vloc_train.models.yolov3_tiny` | anchor-based, P4 and P5 | YOLOv5 |
| ``yolov7_tiny`` | :mod:`~vloc_train.models.yolov7_tiny` | anchor-based | YOLOv5 |

``model.architecture`` names the family in the ONNX metadata. Without ``network`` (Python callers,
checkpoints written before network specs) it picks the built-in builder of that name.
"""

from __future__ import annotations

from typing import Any

from torch import nn
from vloc_runtime.subcommands import CommandError

from vloc_train.losses.detection import DetectionLoss
from vloc_train.losses.yolov5_detection import BOX_IOU_KINDS, AnchorDetectionLoss
from vloc_train.models.network_spec import build_from_spec, plain_spec, target_of
from vloc_train.models.yolov3 import YoloV3
from vloc_train.models.yolov3_tiny import YoloV3Tiny
from vloc_train.models.yolov5 import YOLOV5_SCALES, AnchorDetectHead, YoloV5Detector
from vloc_train.models.yolov6 import YOLOV6_SCALES, YoloV6
from vloc_train.models.yolov7_tiny import YoloV7Tiny
from vloc_train.models.yolov8 import HEADS, STRUCTURES, TRIM_HEADS, YOLOV8_SCALES, build_yolov8

BOX_LOSSES_TAL = ("ciou", "giou", "diou", "iou", "wiou_v1", "wiou_v2", "wiou_v3")
# DetectionModule's defaults of the network options: a constructor that does not take one of
# them accepts only this value (anything else would be silently ignored).
OPTION_DEFAULTS: dict[str, Any] = {"scale": "n", "head": "detect", "structure": "full", "reg_max": 16, "trim_heads": "12_15"}


def _choose(field: str, value: Any, allowed: tuple[Any, ...], architecture: str | None = None) -> None:
    if value not in allowed:
        where = f" for architecture {architecture}" if architecture else ""
        raise CommandError(
            f"model.{field} {value!r} does not apply{where}; allowed: {', '.join(str(a) for a in allowed)}"
        )


def _plain_options(architecture: str, scale: str, head: str, structure: str, allowed_scales: tuple[str, ...]) -> None:
    """The options of a family without YOLOv8's head and structure variants."""
    _choose("scale", scale, allowed_scales, architecture)
    _choose("head", head, ("detect",), architecture)
    _choose("structure", structure, ("full",), architecture)


# ------------------------------------------------------------------ the built-in families' builders
# Each takes every network option, so it can refuse the ones its family does not have; the
# anchor-based heads ignore reg_max (it has no meaning for them).
def yolov8_network(num_classes: int, scale: str = "n", head: str = "detect", structure: str = "full",
                   reg_max: int = 16, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv8 n/s with the Detect or GDetect head, full or TrimYOLO structure (seed 002)."""
    _choose("scale", scale, tuple(YOLOV8_SCALES), "yolov8")
    _choose("head", head, HEADS, "yolov8")
    _choose("structure", structure, STRUCTURES, "yolov8")
    _choose("trim_heads", trim_heads, TRIM_HEADS, "yolov8")
    return build_yolov8(num_classes, scale, head, structure, reg_max, trim_heads)


def yolov3_network(num_classes: int, scale: str = "full", head: str = "detect", structure: str = "full",
                   reg_max: int = 16, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv3 (Darknet-53, seed 001's detector)."""
    _plain_options("yolov3", scale, head, structure, ("full",))
    return YoloV3(num_classes)


def yolov3_tiny_network(num_classes: int, scale: str = "tiny", head: str = "detect", structure: str = "full",
                        reg_max: int = 16, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv3-tiny (seed 002 Table 4)."""
    _plain_options("yolov3_tiny", scale, head, structure, ("tiny",))
    return YoloV3Tiny(num_classes)


def yolov5_network(num_classes: int, scale: str = "n", head: str = "detect", structure: str = "full",
                   reg_max: int = 16, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv5 v6.0 n/s/m/l as a detector (seed 002 Table 4)."""
    _plain_options("yolov5", scale, head, structure, tuple(YOLOV5_SCALES))
    return YoloV5Detector(num_classes, scale)


def yolov6_network(num_classes: int, scale: str = "n", head: str = "detect", structure: str = "full",
                   reg_max: int = 0, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv6 v3.0 n: direct distances (reg_max 0) or DFL bins (>= 2) (seed 002 Table 4)."""
    _plain_options("yolov6", scale, head, structure, tuple(YOLOV6_SCALES))
    if reg_max == 1 or reg_max < 0:
        raise CommandError(
            f"model.reg_max {reg_max} does not apply for architecture yolov6; allowed: 0 (direct distances) or >= 2"
        )
    return YoloV6(num_classes, scale, reg_max)


def yolov7_tiny_network(num_classes: int, scale: str = "tiny", head: str = "detect", structure: str = "full",
                        reg_max: int = 16, trim_heads: str = "12_15") -> nn.Module:
    """YOLOv7-tiny (seed 002 Table 4)."""
    _plain_options("yolov7_tiny", scale, head, structure, ("tiny",))
    return YoloV7Tiny(num_classes)


# The architectures that name a builder above, for ``model.architecture`` without ``model.network``
# (Python callers, checkpoints from before network specs). A new network needs no entry: its
# config names its constructor.
BUILT_IN_ARCHITECTURES = ("yolov8", "yolov3", "yolov3_tiny", "yolov5", "yolov6", "yolov7_tiny")


def built_in_network_spec(architecture: str) -> dict[str, str]:
    """``{_target_: ...<architecture>_network}`` of a built-in family; CommandError naming them otherwise."""
    if architecture not in BUILT_IN_ARCHITECTURES:
        raise CommandError(
            f"model.architecture {architecture!r} is unknown; allowed: {', '.join(BUILT_IN_ARCHITECTURES)} "
            "(another network: give its constructor as model.network._target_)"
        )
    return {"_target_": target_of(globals()[f"{architecture}_network"])}


def network_spec(network: Any, architecture: str) -> dict[str, Any]:
    """The network spec a DetectionModule builds (and keeps in its hyperparameters).

    ``network`` None: the built-in family ``architecture``. The built-in names belong to their
    builders: a spec of another network needs an ``architecture`` name of its own (the family
    the ONNX metadata records), and a built-in builder needs its own name.
    """
    if network is None:
        return built_in_network_spec(architecture)
    spec = plain_spec(network, "model.network")
    built_in = {target_of(globals()[f"{name}_network"]): name for name in BUILT_IN_ARCHITECTURES}
    family = built_in.get(spec["_target_"])
    if family is not None and family != architecture:
        raise CommandError(
            f"model.architecture {architecture!r} disagrees with model.network._target_ {spec['_target_']!r} "
            f"(the {family} builder); choose the model config of that architecture (configs/model/) or set both"
        )
    if family is None and architecture in BUILT_IN_ARCHITECTURES:
        raise CommandError(
            f"model.network._target_ {spec['_target_']!r} is not the {architecture} builder; "
            "give this architecture a name of its own in model.architecture (the ONNX metadata records it)"
        )
    return spec


def build_detector(
    architecture: str,
    num_classes: int,
    scale: str = "n",
    head: str = "detect",
    structure: str = "full",
    reg_max: int = 16,
    trim_heads: str = "12_15",
    network: Any = None,
) -> nn.Module:
    """The network of ``network`` (a spec; default: the built-in family ``architecture``), options checked."""
    spec = network_spec(network, architecture)
    options = {"scale": scale, "head": head, "structure": structure, "reg_max": reg_max, "trim_heads": trim_heads}
    model, left = build_from_spec(spec, "model.network", {"num_classes": num_classes, **options})
    if "num_classes" in left:
        raise CommandError(f"model.network._target_ {spec['_target_']!r} takes no num_classes argument")
    for field, value in left.items():
        _choose(field, value, (OPTION_DEFAULTS[field],), architecture)
    if not isinstance(model, nn.Module):
        raise CommandError(f"model.network._target_ {spec['_target_']!r} built a {type(model).__name__}, not a torch module")
    return model


def is_anchor_based(model: nn.Module) -> bool:
    """Anchor-based head (objectness x class scores, the YOLOv5 loss) or anchor-free (task-aligned loss)."""
    return isinstance(getattr(model, "head", None), AnchorDetectHead)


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
    """The loss of ``model``'s head: ``loss(raw, targets) -> (total x batch, detached parts)``, parts named by ``part_names``.

    ``box_loss`` is checked against what that loss has (named for ``architecture``).
    """
    if is_anchor_based(model):
        _choose("box_loss", box_loss, BOX_IOU_KINDS, architecture)
        return AnchorDetectionLoss(
            num_classes, model.head.anchors, model.strides, box_loss, box_gain, obj_gain, cls_gain
        )
    _choose("box_loss", box_loss, BOX_LOSSES_TAL, architecture)
    assigner = dict(getattr(model, "assigner_settings", {}))
    return DetectionLoss(
        num_classes, model.strides, reg_max, box_loss, box_gain, cls_gain, dfl_gain,
        wiou_alpha=wiou_alpha, wiou_delta=wiou_delta, wiou_momentum=wiou_momentum, **assigner,
    )  # fmt: skip


def describe_architecture(
    architecture: str, scale: str, head: str, structure: str, trim_heads: str, reg_max: int, box_loss: str,
    model: nn.Module, network: Any = None,
) -> dict[str, Any]:
    """The ``architecture`` entry of the ONNX metadata (YOLOv8's is unchanged from before the switch).

    A network other than the built-in builders is also named by its ``_target_``.
    """
    if architecture == "yolov8":
        return {
            "family": "yolov8",
            "scale": scale,
            "head": head,
            "structure": structure,
            "trim_heads": trim_heads,
            "box_loss": box_loss,
        }
    anchor_based = is_anchor_based(model)
    description: dict[str, Any] = {"family": architecture, "scale": scale, "box_loss": box_loss}
    description["head"] = "anchor-based (objectness x class scores)" if anchor_based else "anchor-free"
    if not anchor_based:
        description["reg_max"] = reg_max
    if architecture not in BUILT_IN_ARCHITECTURES and network is not None:
        description["network"] = plain_spec(network, "model.network")["_target_"]
    return description
