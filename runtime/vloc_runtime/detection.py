"""Object / marker detection over an exported YOLOv8-family ONNX file (numpy + OpenCV + onnxruntime).

The network outputs (N, 4 + nc, A): box centre x, y, width, height in input pixels, then
sigmoid class scores. :class:`Detector` letterboxes the image, runs the network, keeps
each anchor's best class above ``conf_threshold``, applies per-class NMS (or Gaussian
soft-NMS), and maps boxes back to the original image:

    detector = Detector(load_onnx("lightv8n.onnx", "detect"))
    found = detector(cv2.imread("frame.png"))      # Detections
    found.boxes_xyxy, found.scores, found.class_ids, found.names

Training (``vloc_train``) uses :func:`letterbox` from here, so both sides see the same pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class LetterboxInfo:
    """How an image was fitted into the network input: ``input = original * scale + (pad_x, pad_y)``."""

    scale: float
    pad_x: float
    pad_y: float
    original_height: int
    original_width: int


def letterbox(image: np.ndarray, size: tuple[int, int], pad_value: int = PAD_VALUE) -> tuple[np.ndarray, LetterboxInfo]:
    """Resize keeping the aspect ratio so the image fits ``size`` (h, w), pad the rest evenly."""
    target_h, target_w = size
    height, width = image.shape[:2]
    scale = min(target_h / height, target_w / width)
    new_w, new_h = int(round(width * scale)), int(round(height * scale))
    if (new_w, new_h) != (width, height):
        image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_w, pad_h = (target_w - new_w) / 2, (target_h - new_h) / 2
    top, bottom = int(round(pad_h - 0.1)), int(round(pad_h + 0.1))
    left, right = int(round(pad_w - 0.1)), int(round(pad_w + 0.1))
    padded = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(pad_value,) * 3)
    return padded, LetterboxInfo(scale, float(left), float(top), height, width)


def unletterbox_boxes(boxes_xyxy: np.ndarray, info: LetterboxInfo) -> np.ndarray:
    """Network-input xyxy boxes -> original-image pixels, clipped to the image."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).copy().reshape(-1, 4)
    boxes[:, [0, 2]] = ((boxes[:, [0, 2]] - info.pad_x) / info.scale).clip(0, info.original_width)
    boxes[:, [1, 3]] = ((boxes[:, [1, 3]] - info.pad_y) / info.scale).clip(0, info.original_height)
    return boxes


def xywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.concatenate((boxes[:, :2] - boxes[:, 2:] / 2, boxes[:, :2] + boxes[:, 2:] / 2), 1)


def box_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of xyxy boxes (N, 4) x (M, 4) -> (N, M): no +1 pixel convention (as COCO), 0 for empty boxes.

    The project's one numpy box IoU (runtime matching and NMS, and the training side's mAP).
    """
    top_left = np.maximum(boxes_a[:, None, :2], boxes_b[None, :, :2])
    bottom_right = np.minimum(boxes_a[:, None, 2:], boxes_b[None, :, 2:])
    intersection = np.clip(bottom_right - top_left, 0, None).prod(-1)
    area_a = np.prod(np.clip(boxes_a[:, 2:] - boxes_a[:, :2], 0, None), -1)
    area_b = np.prod(np.clip(boxes_b[:, 2:] - boxes_b[:, :2], 0, None), -1)
    return intersection / np.maximum(area_a[:, None] + area_b[None, :] - intersection, 1e-12)


def match_by_score(
    ious: np.ndarray, scores: np.ndarray, classes: np.ndarray, other_classes: np.ndarray, min_iou: float = 0.0
) -> list[tuple[int, int, float]]:
    """Greedy one-to-one matching of boxes to ``other`` boxes: each box, best score first, takes the free
    same-class other box it overlaps most, if that IoU is at least ``min_iou``.

    ``ious`` is (boxes, other boxes). Returns (row, column, IoU) per box in score order; column -1 and
    IoU -1 where nothing qualifies.
    """
    ious = np.where(np.asarray(classes)[:, None] == np.asarray(other_classes)[None, :], ious, -1.0)
    taken = np.zeros(ious.shape[1], bool)
    matches = []
    for row in np.argsort(-np.asarray(scores), kind="stable"):
        free = np.where(taken, -1.0, ious[row])
        column = int(np.argmax(free)) if len(free) else -1
        if column < 0 or free[column] < max(min_iou, 0.0):
            matches.append((int(row), -1, -1.0))
            continue
        taken[column] = True
        matches.append((int(row), column, float(free[column])))
    return matches


def nms(boxes_xyxy: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS: indices kept, by decreasing score (boxes with IoU > threshold to a kept one go)."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        best = int(order[0])
        keep.append(best)
        if order.size == 1:
            break
        ious = box_iou(boxes_xyxy[best : best + 1], boxes_xyxy[order[1:]])[0]
        order = order[1:][ious <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def soft_nms(boxes_xyxy: np.ndarray, scores: np.ndarray, sigma: float = 0.5, score_threshold: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian soft-NMS (Bodla et al. 2017): s_i *= exp(-IoU(M, b_i)^2 / sigma); drop s < threshold.

    Returns (kept indices, decayed scores) in selection order.
    """
    current = np.asarray(scores, dtype=np.float64).copy()
    remaining = np.arange(len(current))
    keep, kept_scores = [], []
    while remaining.size:
        best_position = int(np.argmax(current[remaining]))
        best = int(remaining[best_position])
        if current[best] < score_threshold:
            break
        keep.append(best)
        kept_scores.append(current[best])
        remaining = np.delete(remaining, best_position)
        if not remaining.size:
            break
        ious = box_iou(boxes_xyxy[best : best + 1], boxes_xyxy[remaining])[0]
        current[remaining] *= np.exp(-(ious**2) / sigma)
        remaining = remaining[current[remaining] >= score_threshold]
    return np.asarray(keep, dtype=np.int64), np.asarray(kept_scores, dtype=np.float64)


def batched_nms(boxes_xyxy: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_threshold: float, soft: bool = False, sigma: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Per-class (soft-)NMS; returns (kept indices, scores) sorted by decreasing score."""
    if len(scores) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    # Offsetting boxes by class keeps classes from suppressing each other in one pass.
    # (The span, not the maximum: boxes may extend to negative coordinates.)
    offsets = class_ids.astype(np.float64)[:, None] * (float(boxes_xyxy.max() - boxes_xyxy.min()) + 1.0)
    shifted = boxes_xyxy + offsets
    if soft:
        keep, kept_scores = soft_nms(shifted, scores, sigma)
    else:
        keep = nms(shifted, scores, iou_threshold)
        kept_scores = scores[keep].astype(np.float64)
    order = np.argsort(-kept_scores, kind="stable")
    return keep[order], kept_scores[order]


@dataclass
class Detections:
    """Detections of one image in its original pixels."""

    boxes_xyxy: np.ndarray  # (N, 4) float
    scores: np.ndarray  # (N,)
    class_ids: np.ndarray  # (N,) int
    names: list[str]

    def __len__(self) -> int:
        return len(self.scores)

    def class_names(self) -> list[str]:
        return [self.names[i] if 0 <= i < len(self.names) else str(i) for i in self.class_ids]


def decode_predictions(
    predictions: np.ndarray, conf_threshold: float, iou_threshold: float, max_detections: int = 300, soft: bool = False, sigma: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's (4 + nc, A) output -> (boxes xyxy in input pixels, scores, class ids) after NMS."""
    boxes = xywh_to_xyxy(predictions[:4].T)
    class_scores = predictions[4:].T
    class_ids = class_scores.argmax(1)
    scores = class_scores[np.arange(len(class_ids)), class_ids]
    mask = scores > conf_threshold
    boxes, scores, class_ids = boxes[mask], scores[mask], class_ids[mask]
    keep, kept_scores = batched_nms(boxes, scores.astype(np.float64), class_ids, iou_threshold, soft, sigma)
    keep, kept_scores = keep[:max_detections], kept_scores[:max_detections]
    return boxes[keep], kept_scores, class_ids[keep].astype(np.int64)


class Detector:
    """The detection pipeline: ``preprocess`` / ``infer`` / ``postprocess`` (timed separately by vloc-bench)."""

    def __init__(self, model, conf_threshold: float | None = None, iou_threshold: float | None = None, soft_nms: bool | None = None, max_detections: int | None = None):
        from vloc_runtime.subcommands import CommandError

        self.model = model
        metadata = model.metadata
        if "class_names" not in metadata:
            raise CommandError(f"{model.path}: detection metadata lacks class_names")
        self.names = [str(name) for name in metadata["class_names"]]
        self.input_size = model.input_size
        self.conf_threshold = float(metadata.get("conf_threshold", 0.25) if conf_threshold is None else conf_threshold)
        self.iou_threshold = float(metadata.get("iou_threshold", 0.7) if iou_threshold is None else iou_threshold)
        self.soft_nms = bool(metadata.get("soft_nms", False) if soft_nms is None else soft_nms)
        self.sigma = float(metadata.get("soft_nms_sigma", 0.5))
        self.max_detections = int(metadata.get("max_detections", 300) if max_detections is None else max_detections)
        self.pad_value = int(metadata.get("letterbox_pad", PAD_VALUE))

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, LetterboxInfo]:
        """BGR uint8 image -> (1, 3, H, W) float32 RGB in [0, 1] and the letterbox it used."""
        if image_bgr is None or image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
            raise ValueError("expected a BGR image of shape (H, W, 3)")
        padded, info = letterbox(image_bgr, self.input_size, self.pad_value)
        tensor = np.ascontiguousarray(padded[:, :, ::-1].transpose(2, 0, 1), dtype=np.float32)[None] / 255.0
        return tensor, info

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        return self.model.run(tensor)

    def postprocess(self, outputs: list[np.ndarray], context: LetterboxInfo) -> Detections:
        boxes, scores, class_ids = decode_predictions(outputs[0][0], self.conf_threshold, self.iou_threshold, self.max_detections, self.soft_nms, self.sigma)
        return Detections(unletterbox_boxes(boxes, context), scores, class_ids, self.names)

    def __call__(self, image_bgr: np.ndarray) -> Detections:
        tensor, context = self.preprocess(image_bgr)
        return self.postprocess(self.infer(tensor), context)


def draw_detections(image_bgr: np.ndarray, detections: Detections) -> np.ndarray:
    """A copy of the image with boxes, class names and scores drawn."""
    canvas = image_bgr.copy()
    for box, score, name, class_id in zip(detections.boxes_xyxy, detections.scores, detections.class_names(), detections.class_ids):
        hue = int(class_id) * 47 % 180
        color = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), color, 2)
        cv2.putText(canvas, f"{name} {score:.2f}", (x1, max(y1 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return canvas
