"""Object-level loop closure (seed 001): class-count signatures, same-class IoU matching, key historical frames.

The paper's rule, step by step (:class:`ObjectLoopDetector` with the default options):

1. keep the detections whose confidence is at least the library's threshold and whose class is
   one of the library's *static* classes (dynamic and unknown classes never count);
2. the frame's signature is its classes and counts (``bench:2,car:1``);
3. compare with every key historical frame of the same signature: within each class the boxes
   are paired by ``scipy.optimize.linear_sum_assignment`` maximising IoU, and the similarity is
   the mean IoU over all pairs;
4. the best similarity above the threshold (0.7-0.8 in the paper) is a loop with that key frame;
   otherwise the frame becomes a key historical frame. A frame with no static object can neither
   close a loop nor become a key frame (it has nothing to describe it).

Options that go beyond the paper, each measured against it (``scripts/object_loop_table.py``):

- ``tolerance=1``: signatures that differ by one object (one missed or one extra detection)
  are compared too; the unpaired object counts as IoU 0 in the mean.
- ``align=True``: before the IoU, the key frame's boxes are mapped into the current frame by a
  transform fitted to the paired box centres, so a small viewpoint change does not read as a
  different place. The transform is always over-determined by the pairs (homography with >= 5
  pairs, similarity with 3-4, translation with 2, none with 1): one that the pairs pin down
  exactly would map any layout onto any other and make every same-signature frame a match.
- fusion with the Siamese distance: :func:`fused_similarity`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from vloc_runtime.detection import box_iou
from vloc_runtime.errors import InputError
from vloc_runtime.semantic_library import SemanticLibrary


@dataclass(frozen=True)
class FrameObjects:
    """One frame's detections: xyxy boxes (N, 4) in pixels, class names (N,), confidences (N,)."""

    boxes: np.ndarray
    class_names: tuple[str, ...]
    scores: np.ndarray

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if not len(boxes) == len(self.class_names) == len(scores):
            raise InputError(
                f"frame objects: {len(boxes)} boxes, {len(self.class_names)} class names and {len(scores)} scores"
            )
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "class_names", tuple(self.class_names))

    def __len__(self) -> int:
        return len(self.class_names)

    # Cached per frame (a key frame is compared with every later frame): counts, names as an array.
    @cached_property
    def counts(self) -> Counter:
        return Counter(self.class_names)

    @cached_property
    def names_array(self) -> np.ndarray:
        return np.asarray(self.class_names, dtype=object)

    @cached_property
    def signature(self) -> str:
        return ",".join(f"{name}:{self.counts[name]}" for name in sorted(self.counts))


def place_objects(objects: FrameObjects, library: SemanticLibrary) -> FrameObjects:
    """The objects that describe the place: confident enough and of a static class (canonical names)."""
    keep = [index for index, name in enumerate(objects.class_names)
            if objects.scores[index] >= library.confidence_threshold and library.is_static(name)]
    return FrameObjects(objects.boxes[keep], tuple(library.canonical(objects.class_names[i]) for i in keep),
                        objects.scores[keep])


def signature(objects: FrameObjects) -> str:
    """Classes and counts as one string, classes in name order: ``bench:2,car:1``."""
    return objects.signature


def signature_difference(a: FrameObjects, b: FrameObjects) -> int:
    """How many objects one frame has that the other lacks, counted per class (0 = equal signatures)."""
    if a.signature == b.signature:
        return 0
    counts_a, counts_b = a.counts, b.counts
    return sum(abs(counts_a.get(name, 0) - counts_b.get(name, 0)) for name in counts_a.keys() | counts_b.keys())


def _same_class_assignment(values: np.ndarray, same: np.ndarray, maximize: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the same-class pairs of one assignment over all classes at once.

    Equivalent to one ``linear_sum_assignment`` per class: a cross-class pair costs more than
    every same-class gain together, so the assignment makes as few as it must (then dropped).
    When every class has at most one box on each side the pairs are fixed and need no solver.
    """
    if same.sum(axis=1).max(initial=0) <= 1 and same.sum(axis=0).max(initial=0) <= 1:
        return np.nonzero(same)
    span = float(np.abs(values[same]).sum()) + 1.0 if same.any() else 1.0
    penalised = np.where(same, values, -span if maximize else span)
    rows, columns = linear_sum_assignment(penalised, maximize=maximize)
    keep = same[rows, columns]
    return rows[keep], columns[keep]


def paired_ious(a: FrameObjects, b: FrameObjects, boxes_a: np.ndarray | None = None) -> list[tuple[int, int, float]]:
    """Same-class pairs (index in a, index in b, IoU), each class assigned to maximise the IoU sum.

    ``boxes_a`` replaces a's boxes (e.g. after alignment) while keeping its classes.
    """
    boxes_a = a.boxes if boxes_a is None else boxes_a
    pairs: list[tuple[int, int, float]] = []
    for name in sorted(set(a.class_names) & set(b.class_names)):
        rows = [i for i, n in enumerate(a.class_names) if n == name]
        columns = [j for j, n in enumerate(b.class_names) if n == name]
        ious = box_iou(boxes_a[rows], b.boxes[columns])
        for r, c in zip(*linear_sum_assignment(ious, maximize=True)):
            pairs.append((rows[r], columns[c], float(ious[r, c])))
    return pairs


def _centres(boxes: np.ndarray) -> np.ndarray:
    return (boxes[:, :2] + boxes[:, 2:]) / 2.0


def _centre_pairs(a: FrameObjects, b: FrameObjects) -> list[tuple[int, int]]:
    """Same-class pairs by box-centre distance (the pairing an alignment is fitted to)."""
    same = a.names_array[:, None] == b.names_array[None, :]
    cost = np.linalg.norm(_centres(a.boxes)[:, None] - _centres(b.boxes)[None], axis=-1)
    rows, columns = _same_class_assignment(cost, same, maximize=False)
    return list(zip(rows.tolist(), columns.tolist()))


def _similarity(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares similarity (rotation, scale, translation) taking source points onto target points, 3x3."""
    ms, mt = source.mean(axis=0), target.mean(axis=0)
    s, t = source - ms, target - mt
    norm = float((s * s).sum()) or 1.0
    a = float((s * t).sum()) / norm
    b = float((s[:, 0] * t[:, 1] - s[:, 1] * t[:, 0]).sum()) / norm
    rotation = np.array([[a, -b], [b, a]])
    shift = mt - rotation @ ms
    return np.array([[a, -b, shift[0]], [b, a, shift[1]], [0.0, 0.0, 1.0]])


def align_boxes(a: FrameObjects, b: FrameObjects) -> np.ndarray:
    """a's boxes mapped into b's image by a transform fitted to the paired box centres.

    The richest transform the pairs over-determine, fitted by least squares: homography (5+
    pairs), else a similarity (3-4 pairs), else a translation (2 pairs). Each warped box is the bounding box of
    its warped corners. With fewer than 2 pairs, a's boxes unchanged.
    """
    pairs = _centre_pairs(a, b)
    if len(pairs) < 2:
        return a.boxes.copy()
    source = _centres(a.boxes)[[i for i, _ in pairs]].astype(np.float32)
    target = _centres(b.boxes)[[j for _, j in pairs]].astype(np.float32)
    matrix = None
    # Least squares over all pairs (no RANSAC): a consensus subset could again pin the transform down exactly.
    if len(pairs) >= 5:
        matrix, _ = cv2.findHomography(source, target, 0)
    if matrix is None and len(pairs) >= 3:
        matrix = _similarity(source.astype(np.float64), target.astype(np.float64))
    if matrix is None:
        shift = (target - source).mean(axis=0)
        matrix = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]], [0.0, 0.0, 1.0]])
    corners = np.stack([a.boxes[:, [0, 1]], a.boxes[:, [2, 1]], a.boxes[:, [2, 3]], a.boxes[:, [0, 3]]], axis=1)
    warped = cv2.perspectiveTransform(corners.reshape(-1, 1, 2).astype(np.float64), matrix).reshape(-1, 4, 2)
    return np.concatenate([warped.min(axis=1), warped.max(axis=1)], axis=1)


def object_similarity(a: FrameObjects, b: FrameObjects, tolerance: int = 0, align: bool = False) -> float | None:
    """Mean IoU of the same-class pairs of two place descriptions, or None when they cannot be compared.

    Comparable means equal signatures (``tolerance`` 0, the paper) or at most ``tolerance`` objects
    apart; unpaired objects then count as IoU 0 (the mean runs over the larger frame's objects).
    """
    if len(a) == 0 or len(b) == 0 or signature_difference(a, b) > tolerance:
        return None
    # The pairs of paired_ious, found by one assignment over all classes (tests check both agree).
    ious = box_iou(align_boxes(a, b) if align else a.boxes, b.boxes)
    rows, columns = _same_class_assignment(ious, a.names_array[:, None] == b.names_array[None, :], maximize=True)
    return float(ious[rows, columns].sum() / max(len(a), len(b)))


def siamese_similarity(distance: float, threshold: float) -> float:
    """A Siamese embedding distance as a similarity in (0, 1]: 1 at distance 0, 0.5 at the model's threshold."""
    if threshold <= 0:
        raise InputError(f"Siamese distance threshold must be positive, got {threshold}")
    return float(0.5 ** (max(distance, 0.0) / threshold))


def fused_similarity(object_score: float | None, siamese_score: float, object_weight: float = 0.5) -> float:
    """Weighted mean of the object and Siamese similarities; frames the object rule cannot compare score 0 there."""
    if not 0.0 <= object_weight <= 1.0:
        raise InputError(f"object_weight must be in [0, 1], got {object_weight}")
    return object_weight * (object_score or 0.0) + (1.0 - object_weight) * siamese_score


@dataclass(frozen=True)
class ObjectLoopResult:
    frame: int
    signature: str
    matched_frame: int  # -1 when nothing was comparable
    similarity: float  # best similarity among comparable key frames (0 when none)
    is_loop: bool
    became_keyframe: bool


@dataclass
class ObjectLoopDetector:
    """Seed 001's loop detector over a stream of frames (see the module docstring for the rule)."""

    library: SemanticLibrary
    threshold: float = 0.8
    tolerance: int = 0
    align: bool = False
    keyframes: list[tuple[int, FrameObjects]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:
            raise InputError(f"object loop threshold must be in [0, 1], got {self.threshold}")
        if self.tolerance < 0:
            raise InputError(f"signature tolerance must be >= 0, got {self.tolerance}")

    def best_match(self, objects: FrameObjects) -> tuple[int, float]:
        """(key frame, similarity) of the most similar comparable key frame, (-1, 0.0) when none."""
        best_frame, best = -1, 0.0
        if len(objects) == 0:
            return best_frame, best
        for frame, keyframe in self.keyframes:
            if self.tolerance == 0 and keyframe.signature != objects.signature:
                continue  # the cheap test first: most key frames differ in signature
            score = object_similarity(keyframe, objects, self.tolerance, self.align)
            if score is not None and (best_frame < 0 or score > best):
                best_frame, best = frame, score
        return best_frame, best

    def process(self, frame: int, detections: FrameObjects) -> ObjectLoopResult:
        objects = place_objects(detections, self.library)
        matched, similarity = self.best_match(objects)
        is_loop = matched >= 0 and similarity > self.threshold
        became_keyframe = not is_loop and len(objects) > 0
        if became_keyframe:
            self.keyframes.append((frame, objects))
        return ObjectLoopResult(frame, signature(objects), matched, similarity, is_loop, became_keyframe)


def scores_against(
    keyframes: Sequence[FrameObjects], query: FrameObjects, tolerance: int = 0, align: bool = False
) -> np.ndarray:
    """Object similarity of ``query`` to each of ``keyframes`` (NaN where not comparable), for PR curves."""
    return np.array([np.nan if (score := object_similarity(keyframe, query, tolerance, align)) is None else score
                     for keyframe in keyframes], dtype=np.float64)
