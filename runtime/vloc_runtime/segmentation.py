"""Semantic segmentation (and boxes) from an exported YOLOv5 multi-task ONNX file.

The network takes RGB in [0, 1], (N, 3, H, W) at the ``input_size`` in its metadata, the
image stretched to that size (no letterbox, so every pixel keeps a class). Outputs, by name:
``detections`` (N, A, 5 + nc: cx, cy, w, h in input pixels, objectness, class scores) and
``seg_logits`` (N, C, H, W) or ``seg_class_ids`` (N, H, W). The pipeline returns the class-id
image at the original resolution, its colour rendering, and boxes after Gaussian soft-NMS
(sigma 0.5, seed 003) or standard NMS.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vloc_runtime.detection import batched_nms
from vloc_runtime.images import image_to_tensor
from vloc_runtime.model import OnnxModel, load_onnx
from vloc_runtime.subcommands import CommandError

TASK = "segment"


def prepare_segmentation_image(image_bgr: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """BGR uint8 (H, W, 3) -> RGB float32 (3, h, w) in [0, 1], stretched with bilinear interpolation.

    The training datamodule calls this very function, so training and runtime see the same tensors.
    """
    return image_to_tensor(image_bgr, input_size, cv2.INTER_LINEAR)


def default_palette(count: int) -> list[list[int]]:
    """Distinct RGB colours (golden-ratio hues) for class lists that bring no palette: the project's one default."""
    colours = []
    for index in range(count):
        red, green, blue = colorsys.hsv_to_rgb((index * 0.618033988749895) % 1.0, 0.65, 0.95)
        colours.append([round(red * 255), round(green * 255), round(blue * 255)])
    return colours


def colour_mask(class_ids: np.ndarray, palette: Sequence[Sequence[int]], ignore_index: int | None = 255) -> np.ndarray:
    """BGR uint8 rendering of a class-id image with an RGB palette; ignored and unknown ids black.

    The project's one mask colouriser. uint16 masks keep every id; other integer types are clipped to 0-255.
    """
    class_ids = np.asarray(class_ids)
    size = 65536 if class_ids.dtype == np.uint16 else 256
    lookup = np.zeros((size, 3), dtype=np.uint8)
    for index, (red, green, blue) in enumerate(palette[:size]):
        lookup[index] = (blue, green, red)
    if ignore_index is not None and 0 <= ignore_index < size:
        lookup[ignore_index] = 0
    if class_ids.dtype not in (np.uint8, np.uint16):
        class_ids = np.clip(class_ids, 0, size - 1).astype(np.uint8)
    return lookup[class_ids]


def postprocess_detections(raw: np.ndarray, scale_xy: tuple[float, float], conf_threshold: float = 0.25,
                           iou_threshold: float = 0.45, soft: bool = True, sigma: float = 0.5,
                           max_detections: int = 300) -> np.ndarray:
    """(A, 5 + nc) decoded predictions of one image -> (K, 6) x1, y1, x2, y2, score, class in original pixels.

    Score = objectness x best class score; NMS runs per class (boxes offset by class).
    """
    if raw.size == 0:
        return np.zeros((0, 6), dtype=np.float32)
    class_scores = raw[:, 5:] * raw[:, 4:5] if raw.shape[1] > 5 else raw[:, 4:5]
    class_ids = class_scores.argmax(axis=1)
    scores = class_scores[np.arange(len(raw)), class_ids]
    keep = scores > conf_threshold
    if not keep.any():
        return np.zeros((0, 6), dtype=np.float32)
    centre, size = raw[keep, :2], raw[keep, 2:4]
    boxes = np.concatenate((centre - size / 2, centre + size / 2), axis=1).astype(np.float64)
    scores, class_ids = scores[keep], class_ids[keep]
    # the detection family's per-class (soft-)NMS, shared with vloc-runtime detect
    kept, kept_scores = batched_nms(boxes, scores, class_ids, iou_threshold, soft, sigma)
    if soft:  # soft-NMS keeps decayed boxes; the confidence threshold still applies to their final score
        mask = kept_scores > conf_threshold
        kept, kept_scores = kept[mask], kept_scores[mask]
    kept, kept_scores = kept[:max_detections], kept_scores[:max_detections]
    result = np.zeros((len(kept), 6), dtype=np.float32)
    result[:, :4] = boxes[kept] * np.array([scale_xy[0], scale_xy[1], scale_xy[0], scale_xy[1]])
    result[:, 4] = kept_scores
    result[:, 5] = class_ids[kept]
    return result


@dataclass(frozen=True)
class SegmentationContext:
    original_size: tuple[int, int]  # (height, width) of the input image


@dataclass
class SegmentationResult:
    class_ids: np.ndarray  # (H, W) uint8 at the original resolution
    colour: np.ndarray  # (H, W, 3) BGR
    boxes: np.ndarray  # (K, 6) x1, y1, x2, y2, score, class id, original pixels
    class_names: list[str] = field(default_factory=list)
    box_names: list[str] = field(default_factory=list)


class Segmenter:
    """Image -> semantic image (+ boxes), split into preprocess / infer / postprocess for ``vloc-bench``."""

    def __init__(self, model_path: str | Path | OnnxModel, conf_threshold: float | None = None, iou_threshold: float | None = None,
                 soft_nms: bool | None = None, providers: list[str] | None = None):
        if isinstance(model_path, OnnxModel):
            if model_path.task != TASK:
                raise CommandError(f"{model_path.path}: a '{model_path.task}' model, but this pipeline needs a '{TASK}' model")
            self.model = model_path
        else:
            self.model = load_onnx(model_path, TASK, providers)
        meta: dict[str, Any] = self.model.metadata
        self.input_size = self.model.input_size
        self.class_names = [str(n) for n in meta.get("class_names", [])]
        self.box_names = [str(n) for n in meta.get("box_class_names", [])]
        self.palette = meta.get("palette") or []
        ignore = meta.get("ignore_index", 255)
        self.ignore_index = int(ignore) if ignore is not None else None
        self.conf_threshold = float(conf_threshold if conf_threshold is not None else meta.get("conf_threshold", 0.25))
        self.iou_threshold = float(iou_threshold if iou_threshold is not None else meta.get("iou_threshold", 0.45))
        self.soft_nms = bool(soft_nms if soft_nms is not None else meta.get("nms", "soft") == "soft")
        self.sigma = float(meta.get("soft_nms_sigma", 0.5))
        names = self.model.output_names
        self.seg_output = next((i for i, n in enumerate(names) if n.startswith("seg")), None)
        self.det_output = next((i for i, n in enumerate(names) if n == "detections"), None)
        if self.seg_output is None and self.det_output is None:
            raise CommandError(f"{model_path}: outputs {names} hold neither 'detections' nor 'seg_logits'/'seg_class_ids'")
        if self.seg_output is not None and not self.class_names:
            raise CommandError(f"{model_path}: metadata lacks class_names for the segmentation output")

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, SegmentationContext]:
        if image_bgr is None or image_bgr.size == 0:
            raise CommandError("empty image")
        tensor = prepare_segmentation_image(image_bgr, self.input_size)[None]
        return tensor, SegmentationContext(original_size=(int(image_bgr.shape[0]), int(image_bgr.shape[1])))

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        return self.model.run(tensor)

    def class_ids_at_input(self, outputs: list[np.ndarray]) -> np.ndarray | None:
        """(h, w) class ids at the network resolution, from logits (argmax) or ids."""
        if self.seg_output is None:
            return None
        seg = outputs[self.seg_output][0]
        return seg.argmax(axis=0).astype(np.uint8) if seg.ndim == 3 else seg.astype(np.uint8)

    def postprocess(self, outputs: list[np.ndarray], context: SegmentationContext) -> SegmentationResult:
        height, width = context.original_size
        if self.seg_output is not None:
            seg = outputs[self.seg_output][0]
            if seg.ndim == 3 and (seg.shape[1], seg.shape[2]) != (height, width):
                # resize logits, not labels, so class boundaries land between pixels as in training
                channels = [cv2.resize(plane, (width, height), interpolation=cv2.INTER_LINEAR) for plane in seg]
                class_ids = np.argmax(np.stack(channels), axis=0).astype(np.uint8)
            elif seg.ndim == 3:
                class_ids = seg.argmax(axis=0).astype(np.uint8)
            else:
                class_ids = cv2.resize(seg.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST)
            colour = colour_mask(class_ids, self.palette, self.ignore_index)
        else:
            class_ids = np.zeros((height, width), dtype=np.uint8)
            colour = np.zeros((height, width, 3), dtype=np.uint8)
        boxes = np.zeros((0, 6), dtype=np.float32)
        if self.det_output is not None:
            scale = (width / self.input_size[1], height / self.input_size[0])
            boxes = postprocess_detections(outputs[self.det_output][0], scale, self.conf_threshold,
                                           self.iou_threshold, self.soft_nms, self.sigma)
        return SegmentationResult(class_ids, colour, boxes, self.class_names, self.box_names)

    def __call__(self, image_bgr: np.ndarray) -> SegmentationResult:
        tensor, context = self.preprocess(image_bgr)
        return self.postprocess(self.infer(tensor), context)
