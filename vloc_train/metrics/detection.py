"""Detection metrics: COCO-style mAP50 / mAP50-95 (101-point interpolation, as pycocotools), P and R
at the best-F1 confidence, per-class table, PR and F1 curves, confusion matrix.

Inputs are per-image arrays in pixels: ground truth ``boxes_xyxy`` (N, 4) + ``class_ids``
(N,), predictions the same plus ``scores``. Matching follows pycocotools exactly (per image
and class, dets by score, at most ``max_detections``, greedy to the best still-free gt with
IoU >= t), so on the same inputs the numbers agree with pycocotools (a test checks 1e-3).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from vloc_runtime.detection import box_iou

IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
RECALL_POINTS = np.linspace(0.0, 1.0, 101)


@dataclass
class ImageBoxes:
    """Boxes of one image: xyxy pixels, class ids, and scores (predictions only)."""

    boxes_xyxy: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes_xyxy = np.asarray(self.boxes_xyxy, dtype=np.float64).reshape(-1, 4)
        self.class_ids = np.asarray(self.class_ids, dtype=np.int64).reshape(-1)
        if self.scores is not None:
            self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)


def match_image_class(ious: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """pycocotools' greedy matching: (T, D) bool, True where det d is a true positive at threshold t.

    Dets go in score order; each takes the still-free gt of highest IoU >= t (on ties the
    last such gt, as pycocotools' loop does).
    """
    num_dets, num_gts = ious.shape
    matched = np.zeros((len(thresholds), num_dets), dtype=bool)
    if num_dets == 0 or num_gts == 0:
        return matched
    reversed_ious = ious[:, ::-1]
    for t_index, threshold in enumerate(thresholds):
        limit = min(threshold, 1 - 1e-10)
        free = np.ones(num_gts, dtype=bool)
        for det in np.flatnonzero((ious >= limit).any(1)):
            candidates = np.where(free[::-1] & (reversed_ious[det] >= limit), reversed_ious[det], -1.0)
            best = int(np.argmax(candidates))
            if candidates[best] >= 0:
                free[num_gts - 1 - best] = False
                matched[t_index, det] = True
    return matched


@dataclass
class DetectionResult:
    precision: float
    recall: float
    map50: float
    map50_95: float
    confidence: float  # the confidence at which P and R are taken (best mean F1)
    class_names: list[str]
    per_class: dict[str, dict[str, float]] = field(default_factory=dict)
    confidence_grid: np.ndarray | None = None
    precision_curves: np.ndarray | None = None  # (C, G) precision vs confidence
    recall_curves: np.ndarray | None = None
    f1_curves: np.ndarray | None = None
    pr_curves: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # per class (recall, precision) at IoU 0.5
    confusion: np.ndarray | None = None  # (C + 1, C + 1): rows predicted, columns true; last = background

    def as_dict(self) -> dict:
        """DESIGN.md keys plus ``per_class``."""
        return {
            "precision": self.precision, "recall": self.recall, "map50": self.map50, "map50_95": self.map50_95,
            "confidence": self.confidence, "per_class": self.per_class,
        }


def evaluate_detections(
    ground_truth: list[ImageBoxes],
    predictions: list[ImageBoxes],
    class_names: list[str],
    max_detections: int = 100,
    confusion_conf: float = 0.25,
) -> DetectionResult:
    """Score predictions against ground truth, image by image (the two lists are aligned)."""
    if len(ground_truth) != len(predictions):
        raise ValueError(f"{len(ground_truth)} ground-truth images but {len(predictions)} prediction images")
    num_classes = len(class_names)
    thresholds = IOU_THRESHOLDS
    scores_per_class: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
    matches_per_class: list[list[np.ndarray]] = [[] for _ in range(num_classes)]
    gt_counts = np.zeros(num_classes, dtype=np.int64)
    confusion = np.zeros((num_classes + 1, num_classes + 1), dtype=np.int64)
    for gt, pred in zip(ground_truth, predictions):
        for class_ids in (gt.class_ids, pred.class_ids):
            if len(class_ids) and (class_ids.min() < 0 or class_ids.max() >= num_classes):
                raise ValueError(f"class id {int(class_ids.max())} outside 0..{num_classes - 1}")
        pred_scores = pred.scores if pred.scores is not None else np.ones(len(pred.class_ids))
        for class_id in np.union1d(np.unique(gt.class_ids), np.unique(pred.class_ids)):
            gt_boxes = gt.boxes_xyxy[gt.class_ids == class_id]
            gt_counts[class_id] += len(gt_boxes)
            in_class = pred.class_ids == class_id
            order = np.argsort(-pred_scores[in_class], kind="mergesort")[:max_detections]
            det_boxes, det_scores = pred.boxes_xyxy[in_class][order], pred_scores[in_class][order]
            scores_per_class[class_id].append(det_scores)
            matches_per_class[class_id].append(match_image_class(box_iou(det_boxes, gt_boxes), thresholds))
        _add_to_confusion(confusion, gt, pred.boxes_xyxy, pred_scores, pred.class_ids, confusion_conf)

    # COCO AP per class and threshold
    ap = np.full((num_classes, len(thresholds)), np.nan)
    pr_curves: list[tuple[np.ndarray, np.ndarray]] = []
    sorted_scores, sorted_matches = [], []
    for class_id in range(num_classes):
        scores = np.concatenate(scores_per_class[class_id]) if scores_per_class[class_id] else np.zeros(0)
        matches = np.concatenate(matches_per_class[class_id], 1) if matches_per_class[class_id] else np.zeros((len(thresholds), 0), bool)
        order = np.argsort(-scores, kind="mergesort")
        scores, matches = scores[order], matches[:, order]
        sorted_scores.append(scores)
        sorted_matches.append(matches)
        if gt_counts[class_id] == 0:
            pr_curves.append((np.zeros(0), np.zeros(0)))
            continue
        true_positives = np.cumsum(matches, 1).astype(np.float64)
        false_positives = np.cumsum(~matches, 1).astype(np.float64)
        for t_index in range(len(thresholds)):
            recall = true_positives[t_index] / gt_counts[class_id]
            precision = true_positives[t_index] / (true_positives[t_index] + false_positives[t_index] + np.spacing(1))
            envelope = np.maximum.accumulate(precision[::-1])[::-1] if len(precision) else precision
            indices = np.searchsorted(recall, RECALL_POINTS, side="left")
            sampled = np.array([envelope[i] if i < len(envelope) else 0.0 for i in indices])
            ap[class_id, t_index] = sampled.mean()
            if t_index == 0:
                pr_curves.append((recall, precision))

    valid = gt_counts > 0
    map50 = float(np.mean(ap[valid, 0])) if valid.any() else 0.0
    map50_95 = float(np.mean(ap[valid])) if valid.any() else 0.0

    # P and R at IoU 0.5, at the confidence that maximises mean F1 over classes with ground truth
    grid = np.linspace(0, 1, 1000)
    precision_curves = np.zeros((num_classes, len(grid)))
    recall_curves = np.zeros((num_classes, len(grid)))
    for class_id in range(num_classes):
        scores, matches = sorted_scores[class_id], sorted_matches[class_id]
        if gt_counts[class_id] == 0 or len(scores) == 0:
            continue
        true_positives = np.cumsum(matches[0]).astype(np.float64)
        false_positives = np.cumsum(~matches[0]).astype(np.float64)
        recall_curves[class_id] = np.interp(-grid, -scores, true_positives / gt_counts[class_id], left=0)
        precision_curves[class_id] = np.interp(-grid, -scores, true_positives / (true_positives + false_positives), left=1)
    f1_curves = 2 * precision_curves * recall_curves / (precision_curves + recall_curves + 1e-16)
    best = int(np.argmax(f1_curves[valid].mean(0))) if valid.any() else 0
    precision = float(precision_curves[valid, best].mean()) if valid.any() else 0.0
    recall = float(recall_curves[valid, best].mean()) if valid.any() else 0.0

    per_class = {}
    for class_id, name in enumerate(class_names):
        if not valid[class_id]:
            continue
        per_class[name] = {
            "instances": int(gt_counts[class_id]),
            "precision": float(precision_curves[class_id, best]),
            "recall": float(recall_curves[class_id, best]),
            "map50": float(ap[class_id, 0]),
            "map50_95": float(ap[class_id].mean()),
        }
    return DetectionResult(
        precision, recall, map50, map50_95, float(grid[best]), list(class_names), per_class,
        grid, precision_curves, recall_curves, f1_curves, pr_curves, confusion,
    )


def _add_to_confusion(confusion: np.ndarray, gt: ImageBoxes, boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, conf: float) -> None:
    """Class-agnostic matching at IoU 0.5 of confident predictions; unmatched go to the background row/column."""
    background = confusion.shape[0] - 1
    keep = scores >= conf
    boxes, class_ids = boxes[keep], class_ids[keep]
    ious = box_iou(gt.boxes_xyxy, boxes) if len(gt.class_ids) and len(class_ids) else np.zeros((len(gt.class_ids), len(class_ids)))
    gt_used, det_used = np.zeros(len(gt.class_ids), bool), np.zeros(len(class_ids), bool)
    for flat in np.argsort(-ious, axis=None, kind="mergesort"):
        gt_index, det_index = np.unravel_index(flat, ious.shape)
        if ious[gt_index, det_index] <= 0.5:
            break
        if gt_used[gt_index] or det_used[det_index]:
            continue
        gt_used[gt_index] = det_used[det_index] = True
        confusion[class_ids[det_index], gt.class_ids[gt_index]] += 1
    for gt_index in np.flatnonzero(~gt_used):
        confusion[background, gt.class_ids[gt_index]] += 1
    for det_index in np.flatnonzero(~det_used):
        confusion[class_ids[det_index], background] += 1


def format_table(result: DetectionResult) -> str:
    """Per-class Markdown table."""
    lines = ["| class | instances | P | R | mAP50 | mAP50-95 |", "|---|---:|---:|---:|---:|---:|"]
    lines.append(f"| all | {sum(v['instances'] for v in result.per_class.values())} | {result.precision:.3f} | {result.recall:.3f} | {result.map50:.3f} | {result.map50_95:.3f} |")
    for name, row in result.per_class.items():
        lines.append(f"| {name} | {row['instances']} | {row['precision']:.3f} | {row['recall']:.3f} | {row['map50']:.3f} | {row['map50_95']:.3f} |")
    return "\n".join(lines)


def save_detection_plots(result: DetectionResult, directory: Path, prefix: str = "") -> list[Path]:
    """PR curve, F1 curve and confusion matrix as PNG; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    figure, axis = plt.subplots(figsize=(6, 5))
    for name, (recall, precision) in zip(result.class_names, result.pr_curves):
        if len(recall):
            axis.plot(recall, precision, linewidth=0.8, label=name)
    axis.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02), title=f"PR at IoU 0.5 (mAP50 {result.map50:.3f})")
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=6, loc="lower left")
    paths.append(directory / f"{prefix}pr_curve.png")
    figure.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(6, 5))
    if result.f1_curves is not None:
        for name, curve in zip(result.class_names, result.f1_curves):
            axis.plot(result.confidence_grid, curve, linewidth=0.6, alpha=0.6, label=name)
        axis.plot(result.confidence_grid, result.f1_curves.mean(0), color="black", linewidth=2, label="mean")
    axis.set(xlabel="confidence", ylabel="F1", xlim=(0, 1), ylim=(0, 1.02), title=f"F1 (best at conf {result.confidence:.3f})")
    axis.legend(fontsize=6)
    paths.append(directory / f"{prefix}f1_curve.png")
    figure.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(figure)

    if result.confusion is not None:
        labels = [*result.class_names, "background"]
        figure, axis = plt.subplots(figsize=(1 + 0.45 * len(labels), 1 + 0.45 * len(labels)))
        axis.imshow(result.confusion, cmap="Blues")
        axis.set_xticks(range(len(labels)), labels, rotation=90, fontsize=7)
        axis.set_yticks(range(len(labels)), labels, fontsize=7)
        axis.set(xlabel="true", ylabel="predicted", title="confusion matrix (IoU 0.5)")
        for (row, col), value in np.ndenumerate(result.confusion):
            if value:
                axis.text(col, row, str(value), ha="center", va="center", fontsize=6)
        paths.append(directory / f"{prefix}confusion_matrix.png")
        figure.savefig(paths[-1], dpi=120, bbox_inches="tight")
        plt.close(figure)
    return paths
