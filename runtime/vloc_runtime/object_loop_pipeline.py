"""Object-level loop closure end to end: frames -> place objects -> best matches -> decisions and PR metrics.

The matcher is :mod:`vloc_runtime.object_loop`; this module feeds it and judges it:

- frame objects from a detector (:func:`detected_objects`) or from YOLO label files (oracle boxes,
  :func:`read_label_objects`), and the library a detector carries (:func:`library_of_model`);
- best matches of each query among candidate frames for the three methods: ``objects`` (mean IoU,
  the paper's rule or its extensions), ``siamese`` (:func:`vloc_runtime.object_loop.siamese_similarity`
  of the embedding distance) and ``fused`` (:func:`vloc_runtime.object_loop.fused_similarity`);
- loop truth (``loop_truth/{split}.csv`` of ``vloc-data generate objects``: image, reference,
  footprint_iou, loop) and precision-first metrics: precision and recall at a threshold, the PR
  curve, max recall at 100 % precision and PR-AUC (average precision);
- a PR-curve PNG drawn with OpenCV (the runtime carries no plotting library).

Judging rule: a query's best-scoring candidate is its match; at threshold t the query is declared
a loop when that score is above t; the declaration is right when (query, match) is a true loop. A
query is a positive when any of its candidates is a true loop. Precision = right / declared (1.0
when nothing is declared), recall = right / positives.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError, read_csv_rows
from vloc_runtime.object_loop import (
    FrameObjects,
    fused_similarity,
    object_similarity,
    place_objects,
    siamese_similarity,
)
from vloc_runtime.semantic_library import METADATA_KEY, SemanticLibrary

METHODS = ("objects", "siamese", "fused")


def library_of_model(model, source: str | None = None) -> SemanticLibrary:
    """The semantic library an exported detector carries (metadata key ``semantic_library``)."""
    raw = getattr(model, "raw_metadata", {}) or {}
    where = source or str(getattr(model, "path", "model"))
    if METADATA_KEY not in raw:
        raise InputError(f"{where}: the detector carries no {METADATA_KEY!r} metadata (exported without a library); "
                         "pass --library configs/library/<name>.yaml")
    return SemanticLibrary.from_json(raw[METADATA_KEY], f"{where} metadata {METADATA_KEY}")


def detected_objects(detections) -> FrameObjects:
    """:class:`vloc_runtime.detection.Detections` as frame objects (class names, not ids)."""
    return FrameObjects(detections.boxes_xyxy, tuple(detections.class_names()), detections.scores)


def read_label_objects(path: Path, names: Sequence[str], width: int, height: int) -> FrameObjects:
    """YOLO box labels (``cls cx cy w h``, normalised) as frame objects with confidence 1 (oracle boxes)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "label file not found")
    boxes, classes = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise FormatError(path, f"expected 'cls cx cy w h', got {len(parts)} fields", number)
        try:
            class_id, cx, cy, w, h = int(parts[0]), *map(float, parts[1:])
        except ValueError:
            raise FormatError(path, "not numbers", number) from None
        if not 0 <= class_id < len(names):
            raise FormatError(path, f"class {class_id} outside the {len(names)} names", number)
        boxes.append([(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height])
        classes.append(names[class_id])
    return FrameObjects(np.asarray(boxes, np.float64).reshape(-1, 4), tuple(classes), np.ones(len(classes)))


@dataclass(frozen=True)
class LoopTruth:
    """True loops as (image, reference) file-name pairs (either order counts)."""

    pairs: frozenset[tuple[str, str]]

    def is_loop(self, a: str, b: str) -> bool:
        return (a, b) in self.pairs or (b, a) in self.pairs


def read_loop_truth(path: Path) -> LoopTruth:
    """``image,reference,footprint_iou,loop`` CSV (names are file names); keeps the rows with loop 1."""
    pairs = set()
    for number, row in read_csv_rows(path, ("image", "reference", "loop"), "loop truth file"):
        if row["loop"] not in ("0", "1"):
            raise FormatError(path, f"loop must be 0 or 1, got {row['loop']!r}", number)
        if row["loop"] == "1":
            pairs.add((Path(row["image"]).name, Path(row["reference"]).name))
    return LoopTruth(frozenset(pairs))


@dataclass(frozen=True)
class BestMatch:
    query: int
    match: int  # -1: no comparable candidate
    score: float  # -inf when no comparable candidate


ScoreFunction = Callable[[int, np.ndarray], np.ndarray]  # (query, candidate indices) -> scores (NaN: not comparable)


def best_matches(queries: Sequence[int], candidates: Callable[[int], np.ndarray], score: ScoreFunction) -> list[BestMatch]:
    """Each query's best-scoring candidate (first on ties; NaN scores are never matched)."""
    out = []
    for query in queries:
        indices = np.asarray(candidates(query), dtype=np.int64)
        scores = score(query, indices) if indices.size else np.zeros(0)
        valid = ~np.isnan(scores)
        if not valid.any():
            out.append(BestMatch(int(query), -1, -math.inf))
            continue
        position = int(np.flatnonzero(valid)[np.argmax(scores[valid])])
        out.append(BestMatch(int(query), int(indices[position]), float(scores[position])))
    return out


def object_scores(objects: Sequence[FrameObjects], tolerance: int = 0, align: bool = False) -> ScoreFunction:
    """Mean-IoU similarity of place objects (already library-filtered) to candidates; NaN = not comparable."""
    def score(query: int, indices: np.ndarray) -> np.ndarray:
        values = [object_similarity(objects[int(j)], objects[query], tolerance, align) for j in indices]
        return np.array([np.nan if v is None else v for v in values], np.float64)
    return score


def siamese_scores(embeddings: np.ndarray, distance: Callable[[np.ndarray, np.ndarray], np.ndarray],
                   threshold: float) -> ScoreFunction:
    """Siamese similarity (0.5 at the model's distance threshold) of a query to candidates."""
    def score(query: int, indices: np.ndarray) -> np.ndarray:
        distances = distance(embeddings[query], embeddings[indices])
        return np.array([siamese_similarity(float(d), threshold) for d in distances], np.float64)
    return score


def fused_scores(object_score: ScoreFunction, siamese_score: ScoreFunction, object_weight: float = 0.5) -> ScoreFunction:
    """Weighted mean of the two similarities; a candidate the object rule cannot compare scores 0 there."""
    def score(query: int, indices: np.ndarray) -> np.ndarray:
        objects, siamese = object_score(query, indices), siamese_score(query, indices)
        return np.array([fused_similarity(None if math.isnan(o) else o, s, object_weight) for o, s in zip(objects, siamese)],
                        np.float64)
    return score


@dataclass(frozen=True)
class LoopMetrics:
    queries: int
    positives: int
    threshold: float
    declared: int
    correct: int
    precision: float
    recall: float
    max_recall_at_full_precision: float
    pr_auc: float

    def as_dict(self) -> dict[str, float | int]:
        return {key: (round(value, 6) if isinstance(value, float) else value) for key, value in self.__dict__.items()}


def judge(matches: Sequence[BestMatch], is_loop: Callable[[int, int], bool],
          has_loop: Callable[[int], bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(scores, right, positive) per query, and the number of positives."""
    scores = np.array([m.score for m in matches], np.float64)
    right = np.array([m.match >= 0 and is_loop(m.query, m.match) for m in matches], bool)
    positive = np.array([has_loop(m.query) for m in matches], bool)
    return scores, right, positive, int(positive.sum())


def pr_curve(scores: np.ndarray, right: np.ndarray, positives: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, precision, recall): one point per distinct finite score, declaring scores >= it, descending."""
    scores, right = np.asarray(scores, np.float64), np.asarray(right, bool)
    finite = np.isfinite(scores)
    scores, right = scores[finite], right[finite]
    order = np.argsort(-scores, kind="stable")
    scores, right = scores[order], right[order]
    true_cum, declared = np.cumsum(right), np.arange(1, len(scores) + 1)
    last = np.r_[np.flatnonzero(np.diff(scores) != 0), len(scores) - 1] if len(scores) else np.zeros(0, int)
    precision = true_cum[last] / declared[last]
    recall = true_cum[last] / positives if positives else np.zeros(len(last))
    return scores[last], precision, recall


def loop_metrics(scores: np.ndarray, right: np.ndarray, positives: int, threshold: float) -> LoopMetrics:
    """Precision and recall at ``threshold`` (declare score > threshold), max recall at 100 % precision, PR-AUC.

    PR-AUC is the average precision sum over the curve's points of (recall step) x precision
    (no interpolation), as scikit-learn's ``average_precision_score``.
    """
    scores, right = np.asarray(scores, np.float64), np.asarray(right, bool)
    declared = scores > threshold
    correct = int((declared & right).sum())
    precision = correct / int(declared.sum()) if declared.any() else 1.0
    recall = correct / positives if positives else 0.0
    _, p, r = pr_curve(scores, right, positives)
    # Precision is 1 exactly on the points before the first wrong declaration (recall grows along them).
    wrong = np.flatnonzero(p < 1.0)
    first_wrong = int(wrong[0]) if len(wrong) else len(p)
    max_recall = float(r[first_wrong - 1]) if first_wrong > 0 else 0.0
    steps = np.diff(np.r_[0.0, r])
    return LoopMetrics(len(scores), positives, float(threshold), int(declared.sum()), correct, float(precision),
                       float(recall), max_recall, float(np.sum(steps * p)) if len(p) else 0.0)


def draw_pr_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str = "loop closure PR") -> None:
    """PR curves (name -> (recall, precision)) as a PNG, drawn with OpenCV; written atomically."""
    width, height, margin = 640, 480, 60
    canvas = np.full((height, width, 3), 255, np.uint8)
    x0, y0, x1, y1 = margin, height - margin, width - 20, 40

    def to_px(recall: float, precision: float) -> tuple[int, int]:
        return int(round(x0 + recall * (x1 - x0))), int(round(y0 - precision * (y0 - y1)))

    for tick in np.linspace(0, 1, 6):
        cv2.line(canvas, to_px(tick, 0), to_px(tick, 1), (230, 230, 230), 1)
        cv2.line(canvas, to_px(0, tick), to_px(1, tick), (230, 230, 230), 1)
        cv2.putText(canvas, f"{tick:.1f}", (to_px(tick, 0)[0] - 10, y0 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"{tick:.1f}", (x0 - 35, to_px(0, tick)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.rectangle(canvas, (x0, y1), (x1, y0), (0, 0, 0), 1)
    cv2.putText(canvas, "recall", ((x0 + x1) // 2 - 20, height - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(canvas, "precision", (5, y1 - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    cv2.putText(canvas, title, (x0, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1)
    colours = ((200, 60, 20), (20, 120, 230), (40, 160, 40), (160, 40, 160), (30, 30, 200), (120, 120, 0))
    for index, (name, (recall, precision)) in enumerate(curves.items()):
        colour = colours[index % len(colours)]
        points = [to_px(0.0, float(precision[0]) if len(precision) else 1.0)]
        points += [to_px(float(r), float(p)) for r, p in zip(recall, precision)]
        cv2.polylines(canvas, [np.array(points, np.int32)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(canvas, name, (x0 + 10, y0 - 15 - 18 * index), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1)
    path = Path(path)
    ok, encoded = cv2.imencode(".png", canvas)
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_bytes(encoded.tobytes())
    temporary.replace(path)


def library_objects(frames: Sequence[FrameObjects], library: SemanticLibrary) -> list[FrameObjects]:
    """Each frame's place objects (the library's confidence and static-class filter)."""
    return [place_objects(frame, library) for frame in frames]
