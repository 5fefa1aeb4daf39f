"""Semantic segmentation scores: confusion matrix, per-class IoU, mIoU, pixel accuracy; overlays.

Conventions follow torchmetrics' ``MulticlassJaccardIndex(average="macro")``: pixels whose
ground truth equals ``ignore_index`` are dropped, and mIoU averages the IoU of the classes
that occur in the ground truth or the prediction (a class absent from both has no IoU).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.formats import atomic_write_bytes
from vloc_runtime.segmentation import colour_mask


def _as_numpy(array) -> np.ndarray:
    if hasattr(array, "detach"):  # a torch tensor; imported lazily so this module stays torch-agnostic
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def confusion_matrix(prediction, target, num_classes: int, ignore_index: int | None = 255) -> np.ndarray:
    """(num_classes, num_classes) int64 counts, rows = ground truth, columns = prediction.

    Raises ValueError when a class id outside ``[0, num_classes)`` appears (other than the
    ignore index in the ground truth) or when the two arrays differ in shape.
    """
    prediction = _as_numpy(prediction).astype(np.int64, copy=False).ravel()
    target_array = _as_numpy(target)
    if target_array.size != prediction.size:
        raise ValueError(f"prediction has {prediction.size} pixels but ground truth has {target_array.size}")
    target_flat = target_array.astype(np.int64, copy=False).ravel()
    valid = target_flat != ignore_index if ignore_index is not None else np.ones_like(target_flat, dtype=bool)
    target_flat, prediction = target_flat[valid], prediction[valid]
    for name, values in (("ground truth", target_flat), ("prediction", prediction)):
        if values.size and (values.min() < 0 or values.max() >= num_classes):
            bad = values[(values < 0) | (values >= num_classes)][0]
            raise ValueError(
                f"{name} holds class id {int(bad)}, outside 0..{num_classes - 1}"
                + (f" (ignore index {ignore_index})" if ignore_index is not None else "")
            )
    counts = np.bincount(target_flat * num_classes + prediction, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


def scores_from_confusion(
    confusion: np.ndarray, ignore_index: int | None = None, class_names: Sequence[str] | None = None
) -> dict:
    """``miou``, ``pixel_acc`` and ``iou_per_class`` (None for a class absent from gt and prediction).

    An ``ignore_index`` inside the class range (e.g. CamVid's void = 11) is left out of the mean
    and of ``iou_per_class``, as torchmetrics does.
    """
    confusion = confusion.astype(np.float64)
    num_classes = confusion.shape[0]
    true_positive = np.diag(confusion)
    union = confusion.sum(0) + confusion.sum(1) - true_positive
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, true_positive / np.maximum(union, 1), np.nan)
    scored = np.ones(num_classes, dtype=bool)
    if ignore_index is not None and 0 <= ignore_index < num_classes:
        scored[ignore_index] = False
    present = scored & (union > 0)
    total = confusion.sum()
    names = list(class_names) if class_names is not None else [str(i) for i in range(num_classes)]
    if len(names) != num_classes:
        raise ValueError(f"{len(names)} class names for a {num_classes}-class confusion matrix")
    return {
        "miou": float(iou[present].mean()) if present.any() else 0.0,
        "pixel_acc": float(true_positive.sum() / total) if total > 0 else 0.0,
        "iou_per_class": {
            names[i]: (None if np.isnan(iou[i]) else float(iou[i])) for i in range(num_classes) if scored[i]
        },
    }


class SegmentationScores:
    """Accumulates a confusion matrix over batches; ``compute()`` gives the DESIGN.md keys."""

    def __init__(self, num_classes: int, ignore_index: int | None = 255, class_names: Sequence[str] | None = None):
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.class_names = list(class_names) if class_names is not None else None
        self.confusion = np.zeros((num_classes, num_classes), dtype=np.int64)

    def reset(self) -> None:
        self.confusion[:] = 0

    def update(self, prediction, target) -> None:
        self.confusion += confusion_matrix(prediction, target, self.num_classes, self.ignore_index)

    def compute(self) -> dict:
        return scores_from_confusion(self.confusion, self.ignore_index, self.class_names)


def overlay(image_bgr: np.ndarray, mask: np.ndarray, palette: Sequence[Sequence[int]], alpha: float = 0.5,
            ignore_index: int | None = 255) -> np.ndarray:
    """The image blended with the colourised mask (BGR, uint8)."""
    colour_bgr = colour_mask(mask, palette, ignore_index)
    if colour_bgr.shape[:2] != image_bgr.shape[:2]:
        raise ValueError(f"mask is {mask.shape[1]}x{mask.shape[0]} but image is {image_bgr.shape[1]}x{image_bgr.shape[0]}")
    return cv2.addWeighted(image_bgr, 1.0 - alpha, np.ascontiguousarray(colour_bgr), alpha, 0.0)


def save_overlay_png(path: Path, image_bgr: np.ndarray, prediction: np.ndarray, palette: Sequence[Sequence[int]],
                     target: np.ndarray | None = None, ignore_index: int | None = 255) -> Path:
    """PNG of image | prediction overlay | (ground-truth overlay), side by side."""
    panels = [image_bgr, overlay(image_bgr, prediction, palette, ignore_index=ignore_index)]
    if target is not None:
        panels.append(overlay(image_bgr, target, palette, ignore_index=ignore_index))
    ok, encoded = cv2.imencode(".png", np.concatenate(panels, axis=1))
    if not ok:
        raise ValueError(f"could not encode overlay for {path}")
    atomic_write_bytes(Path(path), encoded.tobytes())
    return Path(path)
