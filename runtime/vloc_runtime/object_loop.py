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

Speed: :meth:`ObjectLoopDetector.best_match` does not score key frames one by one. A
:class:`_KeyframeIndex` groups them by signature, finds the comparable groups from the class
counts in one array operation, and scores a whole group at once (the IoU of the same-class box
pairs only, every key frame in one array; per class a single box is a max, a few boxes an
exhaustive search over the pairings, more an upper bound that skips the solver for key frames
that cannot win). The near-best key frames are then scored
again by :func:`object_similarity`, so decisions and similarities are exactly those of the
key-frame-by-key-frame rule (:meth:`ObjectLoopDetector.best_match_exhaustive`; tests compare them).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache, cached_property
from itertools import permutations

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

    @cached_property
    def class_blocks(self) -> tuple[np.ndarray, dict[str, slice]]:
        """(order, blocks): ``order`` sorts the objects by class name (stable); ``blocks[name]`` is that
        class's slice of the sorted objects. Frames of one signature share the blocks."""
        order = np.argsort(self.names_array, kind="stable") if len(self) else np.zeros(0, dtype=np.intp)
        blocks, start = {}, 0
        for name in sorted(self.counts):
            blocks[name] = slice(start, start + self.counts[name])
            start += self.counts[name]
        return order, blocks


def place_objects(objects: FrameObjects, library: SemanticLibrary) -> FrameObjects:
    """The objects that describe the place: confident enough (the class's threshold) and of a static class
    (canonical names)."""
    keep = [index for index, name in enumerate(objects.class_names)
            if library.is_static(name) and objects.scores[index] >= library.threshold_of(name)]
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


def fit_homographies(source: np.ndarray, target: np.ndarray, iterations: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares homographies taking (K, P, 2) source points onto target points, P >= 4: (K, 3, 3), ok (K,).

    Normalised DLT (Hartley: centroid to 0, mean distance sqrt 2) for the start, then Levenberg-Marquardt
    steps on the reprojection error, as ``cv2.findHomography(src, dst, 0)`` does, but for K point sets at
    once (OpenCV's call costs ~0.1-1 ms each, too slow for 50 key frames). Every set runs the same fixed
    number of steps, so a set's fit does not depend on the others in the batch. ``ok`` is False where the points
    do not pin a homography (e.g. collinear) or the fit is not finite; those matrices are identities.
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    count, points = source.shape[:2]

    def normaliser(x: np.ndarray) -> np.ndarray:
        centre = x.mean(axis=1)
        spread = np.linalg.norm(x - centre[:, None], axis=-1).mean(axis=1)
        scale = np.sqrt(2.0) / np.where(spread > 0, spread, 1.0)
        t = np.zeros((len(x), 3, 3))
        t[:, 0, 0] = t[:, 1, 1] = scale
        t[:, :2, 2] = -scale[:, None] * centre
        t[:, 2, 2] = 1.0
        return t

    ts, tt = normaliser(source), normaliser(target)
    xs = source * ts[:, None, [0, 1], [0, 1]] + ts[:, None, :2, 2]
    xt = target * tt[:, None, [0, 1], [0, 1]] + tt[:, None, :2, 2]
    ones, zeros = np.ones((count, points)), np.zeros((count, points, 3))
    homogeneous = np.concatenate([xs, ones[..., None]], axis=-1)
    rows_x = np.concatenate([homogeneous, zeros, -xt[..., :1] * homogeneous], axis=-1)
    rows_y = np.concatenate([zeros, homogeneous, -xt[..., 1:] * homogeneous], axis=-1)
    design = np.concatenate([rows_x, rows_y], axis=1)  # (K, 2P, 9)
    # The smallest eigenvector of the normal matrix (OpenCV's kernel does the same; the points are normalised).
    eigenvalues, eigenvectors = np.linalg.eigh(design.transpose(0, 2, 1) @ design)
    normalised = eigenvectors[:, :, 0].reshape(count, 3, 3)
    matrices = np.linalg.inv(tt) @ normalised @ ts
    # 8 unknowns need 8 independent equations: a rank-deficient design (collinear points) pins nothing.
    ok = eigenvalues[:, 1] > 1e-12 * eigenvalues[:, -1]
    ok &= np.abs(matrices[:, 2, 2]) > 1e-12
    matrices = matrices / np.where(ok, matrices[:, 2, 2], 1.0)[:, None, None]
    h = matrices.reshape(count, 9)[:, :8].copy()
    x, y = source[..., 0], source[..., 1]

    def residuals(params: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        w = params[:, 6, None] * x + params[:, 7, None] * y + 1.0
        w = np.where(np.abs(w) > 1e-12, w, 1e-12)
        u = (params[:, 0, None] * x + params[:, 1, None] * y + params[:, 2, None]) / w
        v = (params[:, 3, None] * x + params[:, 4, None] * y + params[:, 5, None]) / w
        return u, v, w, np.concatenate([u - target[..., 0], v - target[..., 1]], axis=1)

    damping = np.full(count, 1e-3)
    u, v, w, r = residuals(h)
    error = (r * r).sum(axis=1)
    for _ in range(iterations):
        jacobian = np.zeros((count, 2 * points, 8))
        jacobian[:, :points, 0], jacobian[:, :points, 1], jacobian[:, :points, 2] = x / w, y / w, 1.0 / w
        jacobian[:, points:, 3], jacobian[:, points:, 4], jacobian[:, points:, 5] = x / w, y / w, 1.0 / w
        jacobian[:, :points, 6], jacobian[:, :points, 7] = -x * u / w, -y * u / w
        jacobian[:, points:, 6], jacobian[:, points:, 7] = -x * v / w, -y * v / w
        transposed = jacobian.transpose(0, 2, 1)
        normal = transposed @ jacobian
        gradient = (transposed @ r[..., None])[..., 0]
        diagonal = np.diagonal(normal, axis1=1, axis2=2)
        system = normal + (damping[:, None] * (diagonal + 1e-12))[..., None] * np.eye(8)
        step = np.linalg.solve(system[ok], -gradient[ok][..., None])[..., 0] if ok.any() else np.zeros((0, 8))
        trial = h.copy()
        trial[ok] += step
        tu, tv, tw, tr = residuals(trial)
        trial_error = (tr * tr).sum(axis=1)
        better = ok & (trial_error < error)
        h[better], error[better] = trial[better], trial_error[better]
        u, v, w, r = np.where(better[:, None], tu, u), np.where(better[:, None], tv, v), np.where(better[:, None], tw, w), \
            np.where(better[:, None], tr, r)
        damping = np.where(better, damping / 10.0, damping * 10.0)
    out = np.concatenate([h, np.ones((count, 1))], axis=1).reshape(count, 3, 3)
    ok &= np.isfinite(out).all(axis=(1, 2))
    out[~ok] = np.eye(3)
    return out, ok


def align_boxes(a: FrameObjects, b: FrameObjects) -> np.ndarray:
    """a's boxes mapped into b's image by a transform fitted to the paired box centres.

    The richest transform the pairs over-determine, fitted by least squares: homography (5+
    pairs, :func:`fit_homographies`), else a similarity (3-4 pairs), else a translation (2 pairs). Each warped box is the bounding box of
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
        fitted, ok = fit_homographies(source[None], target[None])
        matrix = fitted[0] if ok[0] else None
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
        """(key frame, similarity) of the most similar comparable key frame, (-1, 0.0) when none.

        The earliest key frame wins a tie. Same result as :meth:`best_match_exhaustive`, computed
        through a signature index over the key frames (see the module docstring).
        """
        if len(objects) == 0 or not self.keyframes:
            return -1, 0.0
        index = self.__dict__.get("_index")
        if index is None or not index.covers(self.keyframes):
            index = self.__dict__["_index"] = _KeyframeIndex(self.keyframes)
        else:
            index.extend(self.keyframes)
        return index.best_match(objects, self.tolerance, self.align)

    def best_match_exhaustive(self, objects: FrameObjects) -> tuple[int, float]:
        """:meth:`best_match` by scoring every comparable key frame with :func:`object_similarity` (the reference)."""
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


# ---- the signature index behind ObjectLoopDetector.best_match -------------------------------------------------

# Fast scores are the exact optimum summed in another order (and, with align, transforms fitted in a batch rather
# than one by one): within this of the best they are re-scored exactly.
_RESCORE_MARGIN = 1e-6
# Blocks whose pairings number at most this are searched exhaustively (all key frames at once); larger ones
# go to linear_sum_assignment, key frame by key frame, only where an upper bound says the key frame could win.
_MAX_PAIRINGS = 120


def _paired_iou(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """IoU of boxes given coordinate first, (4, K, P) x1 y1 x2 y2 with (4, P), element by element -> (K, P).

    The arithmetic of :func:`vloc_runtime.detection.box_iou` on each pair, so the same values; coordinate-first
    arrays keep every operation on contiguous (K, P) planes instead of strided (K, P, 4) slices
    (1.5-2x faster in a micro-benchmark on the loaded 2-core machine).
    """
    width = np.maximum(np.minimum(boxes_a[2], boxes_b[2]) - np.maximum(boxes_a[0], boxes_b[0]), 0)
    height = np.maximum(np.minimum(boxes_a[3], boxes_b[3]) - np.maximum(boxes_a[1], boxes_b[1]), 0)
    intersection = width * height
    area_a = np.maximum(boxes_a[2] - boxes_a[0], 0) * np.maximum(boxes_a[3] - boxes_a[1], 0)
    area_b = np.maximum(boxes_b[2] - boxes_b[0], 0) * np.maximum(boxes_b[3] - boxes_b[1], 0)
    return intersection / np.maximum(area_a + area_b - intersection, 1e-12)


@dataclass(frozen=True)
class _SameClassPairs:
    """Every same-class (key box, query box) pair of a group and a query layout, flattened.

    ``rows`` / ``columns`` index the group's and the query's class-sorted boxes; ``runs`` holds, per
    shared class, (offset, rows, columns) of that class's row-major block in the flat order. Only these
    pairs can ever be assigned, so the IoU of the others (most of a full N x M matrix) is never computed.
    """

    rows: np.ndarray
    columns: np.ndarray
    runs: tuple[tuple[int, int, int], ...]

    @staticmethod
    def of(group_blocks: dict[str, slice], query_blocks: dict[str, slice]) -> _SameClassPairs:
        rows, columns, runs, offset = [], [], [], 0
        for name, block_a in group_blocks.items():
            block_b = query_blocks.get(name)
            if block_b is None:
                continue
            count_a, count_b = block_a.stop - block_a.start, block_b.stop - block_b.start
            rows.extend(np.repeat(np.arange(block_a.start, block_a.stop), count_b).tolist())
            columns.extend(np.tile(np.arange(block_b.start, block_b.stop), count_a).tolist())
            runs.append((offset, count_a, count_b))
            offset += count_a * count_b
        return _SameClassPairs(np.asarray(rows, dtype=np.intp), np.asarray(columns, dtype=np.intp), tuple(runs))


@cache
def _pairings(rows: int, columns: int) -> np.ndarray:
    """Every one-to-one pairing of min(rows, columns) objects as (pairings, rows, columns) 0/1 masks."""
    small, large = min(rows, columns), max(rows, columns)
    choices = np.array(list(permutations(range(large), small)), dtype=np.intp).reshape(-1, small)
    masks = np.zeros((len(choices), small, large), dtype=np.float64)
    masks[np.arange(len(choices))[:, None], np.arange(small)[None, :], choices] = 1.0
    return masks if rows <= columns else masks.transpose(0, 2, 1)


def _pairing_count(rows: int, columns: int) -> int:
    small, large = min(rows, columns), max(rows, columns)
    count = 1
    for value in range(large - small + 1, large + 1):
        count *= value
    return count


def _pairing_totals(block: np.ndarray) -> np.ndarray:
    """(K, pairings): each pairing's sum over a (K, n, m) block."""
    _, rows, columns = block.shape
    return block.reshape(len(block), -1) @ _pairings(rows, columns).reshape(-1, rows * columns).T


def _block_optimum(block: np.ndarray, maximize: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Optimal pairing value per key frame of a (K, n, m) block, and the pairing index (None for 1 x m / n x 1).

    Returns (values (K,), choice): ``choice`` is (K,) indices into :func:`_pairings` (n, m), or None when
    one side has a single box (the pairing is then the arg-optimum over the other side).
    """
    _, rows, columns = block.shape
    if rows == 1 or columns == 1:
        flat = block.reshape(len(block), -1)
        return (flat.max(axis=1) if maximize else flat.min(axis=1)), None
    totals = _pairing_totals(block)
    choice = totals.argmax(axis=1) if maximize else totals.argmin(axis=1)
    return totals[np.arange(len(block)), choice], choice


def _unique_optimum(block: np.ndarray, maximize: bool) -> np.ndarray:
    """(K,) True where a small block's optimal pairing is unique (beyond rounding), so any solver finds it."""
    _, rows, columns = block.shape
    if rows == 1 or columns == 1:
        totals = block.reshape(len(block), -1)
    else:
        totals = _pairing_totals(block)
    if totals.shape[1] < 2:
        return np.ones(len(block), dtype=bool)
    ordered = np.sort(totals, axis=1)
    gap = ordered[:, -1] - ordered[:, -2] if maximize else ordered[:, 1] - ordered[:, 0]
    return gap > 1e-6


class _SignatureGroup:
    """Key frames of one signature: their list positions and their boxes sorted by class, stacked (K, N, 4)."""

    def __init__(self, objects: FrameObjects) -> None:
        self.blocks = objects.class_blocks[1]
        self.size = len(objects)
        self.positions: list[int] = []
        self.frames: list[FrameObjects] = []
        self._boxes: list[np.ndarray] = []
        self._stacked: np.ndarray | None = None
        self._coordinates: np.ndarray | None = None
        self._pairs: dict[tuple[tuple[str, int, int], ...], _SameClassPairs] = {}

    def add(self, position: int, objects: FrameObjects) -> None:
        self.positions.append(position)
        self.frames.append(objects)
        self._boxes.append(objects.boxes[objects.class_blocks[0]])
        self._stacked = self._coordinates = None

    @property
    def boxes(self) -> np.ndarray:
        if self._stacked is None:
            self._stacked = np.stack(self._boxes)
        return self._stacked

    @property
    def coordinates(self) -> np.ndarray:
        """The stacked boxes coordinate first, (4, K, N), for :func:`_paired_iou`."""
        if self._coordinates is None:
            self._coordinates = np.ascontiguousarray(np.moveaxis(self.boxes, -1, 0))
        return self._coordinates

    def pairs_with(self, query_blocks: dict[str, slice]) -> _SameClassPairs:
        """The same-class pairs with a query of this class layout (cached: queries of a signature share it)."""
        key = tuple((name, block.start, block.stop) for name, block in query_blocks.items())
        pairs = self._pairs.get(key)
        if pairs is None:
            pairs = self._pairs[key] = _SameClassPairs.of(self.blocks, query_blocks)
        return pairs


class _KeyframeIndex:
    """Key frames grouped by signature, with a count matrix to find the comparable groups of a query at once."""

    def __init__(self, keyframes: Sequence[tuple[int, FrameObjects]]) -> None:
        self.entries: list[tuple[int, FrameObjects]] = []
        self.groups: dict[str, _SignatureGroup] = {}
        self.classes: dict[str, int] = {}
        self._counts: np.ndarray | None = None  # (groups, classes), rows in self.groups order
        self.extend(keyframes)

    def covers(self, keyframes: Sequence[tuple[int, FrameObjects]]) -> bool:
        """True when ``keyframes`` starts with the indexed key frames (the detector only ever appends)."""
        count = len(self.entries)
        return len(keyframes) >= count and all(keyframes[i] is self.entries[i] for i in {0, count - 1} if count)

    def extend(self, keyframes: Sequence[tuple[int, FrameObjects]]) -> None:
        for position in range(len(self.entries), len(keyframes)):
            entry = keyframes[position]
            self.entries.append(entry)
            objects = entry[1]
            if len(objects) == 0:
                continue  # nothing compares with an empty frame
            group = self.groups.get(objects.signature)
            if group is None:
                group = self.groups[objects.signature] = _SignatureGroup(objects)
                for name in group.blocks:
                    self.classes.setdefault(name, len(self.classes))
                self._counts = None
            group.add(position, objects)

    def _count_matrix(self) -> np.ndarray:
        if self._counts is None:
            counts = np.zeros((len(self.groups), len(self.classes)), dtype=np.int64)
            for row, group in enumerate(self.groups.values()):
                for name, block in group.blocks.items():
                    counts[row, self.classes[name]] = block.stop - block.start
            self._counts = counts
        return self._counts

    def comparable_groups(self, query: FrameObjects, tolerance: int) -> list[_SignatureGroup]:
        if tolerance == 0:
            group = self.groups.get(query.signature)
            return [] if group is None else [group]
        vector = np.zeros(len(self.classes), dtype=np.int64)
        unknown = 0
        for name, count in query.counts.items():
            if name in self.classes:
                vector[self.classes[name]] = count
            else:
                unknown += count
        difference = np.abs(self._count_matrix() - vector[None, :]).sum(axis=1) + unknown
        groups = list(self.groups.values())
        return [groups[row] for row in np.flatnonzero(difference <= tolerance)]

    def best_match(self, query: FrameObjects, tolerance: int, align: bool) -> tuple[int, float]:
        positions, scores = [], []
        for group in self.comparable_groups(query, tolerance):
            positions.extend(group.positions)
            scores.append(_group_scores(group, query, align))
        if not positions:
            return -1, 0.0
        all_scores = np.concatenate(scores)
        near = np.flatnonzero(all_scores >= all_scores.max() - _RESCORE_MARGIN)
        # The exact scores (object_similarity) of the near-best, earliest key frame first: the reference's tie rule.
        best_position, best = -1, 0.0
        for position in sorted(positions[i] for i in near):
            score = object_similarity(self.entries[position][1], query, tolerance, align)
            if score is not None and (best_position < 0 or score > best):
                best_position, best = position, score
        return self.entries[best_position][0], best


def _group_transforms(group: _SignatureGroup, query_sorted: np.ndarray,
                      query_blocks: dict[str, slice]) -> tuple[np.ndarray, np.ndarray]:
    """Per key frame of the group: the 3x3 transforms of :func:`align_boxes` and a mask of key frames whose
    centre pairing is not unique (those are scored by the reference instead)."""
    count = len(group.positions)
    identity = np.broadcast_to(np.eye(3), (count, 3, 3)).copy()
    ambiguous = np.zeros(count, dtype=bool)
    source_parts, target_parts = [], []
    centres_a = _centres(group.boxes.reshape(-1, 4)).reshape(count, -1, 2)
    centres_b = _centres(query_sorted)
    for name, block_a in group.blocks.items():
        block_b = query_blocks.get(name)
        if block_b is None:
            continue
        a, b = centres_a[:, block_a], centres_b[block_b]
        distance = np.linalg.norm(a[:, :, None] - b[None, None], axis=-1)
        rows, columns = distance.shape[1:]
        if _pairing_count(rows, columns) > _MAX_PAIRINGS:
            ambiguous[:] = True  # rare (a class with many boxes on both sides): the reference aligns these
            return identity, ambiguous
        ambiguous |= ~_unique_optimum(distance, maximize=False)
        _, choice = _block_optimum(distance, maximize=False)
        if choice is None:
            flat = distance.reshape(count, -1).argmin(axis=1)
            pair_rows, pair_columns = np.divmod(flat, columns)
            source_parts.append(a[np.arange(count), pair_rows][:, None])
            target_parts.append(b[pair_columns][:, None])
        else:
            masks = _pairings(rows, columns)[choice]  # (K, rows, columns)
            k, r, c = np.nonzero(masks)
            pairs = min(rows, columns)
            source_parts.append(a[k, r].reshape(count, pairs, 2))
            target_parts.append(b[c].reshape(count, pairs, 2))
    if not source_parts:
        return identity, ambiguous
    # align_boxes fits float32 centres (as OpenCV takes them); the similarity and translation in float64 of those.
    source = np.concatenate(source_parts, axis=1).astype(np.float32)
    target = np.concatenate(target_parts, axis=1).astype(np.float32)
    pairs = source.shape[1]
    if pairs < 2:
        return identity, ambiguous
    matrices = identity
    fitted = np.zeros(count, dtype=bool)
    if pairs >= 5:
        homographies, fitted = fit_homographies(source, target)
        matrices[fitted] = homographies[fitted]
    if pairs >= 3 and not fitted.all():
        s64, t64 = source.astype(np.float64), target.astype(np.float64)
        ms, mt = s64.mean(axis=1, keepdims=True), t64.mean(axis=1, keepdims=True)
        s, t = s64 - ms, t64 - mt
        norm = (s * s).sum(axis=(1, 2))
        norm = np.where(norm == 0, 1.0, norm)
        a = (s * t).sum(axis=(1, 2)) / norm
        b = (s[..., 0] * t[..., 1] - s[..., 1] * t[..., 0]).sum(axis=1) / norm
        rotation = np.stack([np.stack([a, -b], -1), np.stack([b, a], -1)], -2)  # (K, 2, 2)
        shift = mt[:, 0] - np.einsum("kij,kj->ki", rotation, ms[:, 0])
        similarity = np.zeros((count, 3, 3))
        similarity[:, :2, :2], similarity[:, :2, 2], similarity[:, 2, 2] = rotation, shift, 1.0
        matrices[~fitted] = similarity[~fitted]
        fitted[:] = True
    if not fitted.all():
        shift = (target - source).mean(axis=1)
        matrices[:, :2, 2] = shift
    return matrices, ambiguous


def _warp_boxes(boxes: np.ndarray, matrices: np.ndarray) -> np.ndarray:
    """(K, N, 4) boxes through (K, 3, 3) transforms: the bounding box of each box's warped corners."""
    corners = np.stack([boxes[..., [0, 1]], boxes[..., [2, 1]], boxes[..., [2, 3]], boxes[..., [0, 3]]], axis=2)
    count, boxes_per_frame = corners.shape[:2]
    homogeneous = (corners.reshape(count, -1, 2) @ matrices[:, :, :2].transpose(0, 2, 1)).reshape(
        count, boxes_per_frame, 4, 3) + matrices[:, None, None, :, 2]
    w = homogeneous[..., 2:3]
    # cv2.perspectiveTransform's rule: a point at infinity maps to (0, 0)
    scale = np.where(np.abs(w) > np.finfo(np.float64).eps, 1.0 / np.where(w == 0, 1.0, w), 0.0)
    warped = homogeneous[..., :2] * scale
    return np.concatenate([warped.min(axis=2), warped.max(axis=2)], axis=-1)


def _group_scores(group: _SignatureGroup, query: FrameObjects, align: bool) -> np.ndarray:
    """The mean same-class IoU (:func:`object_similarity`) of ``query`` against every key frame of the group,
    up to the order of summation; key frames the fast path cannot settle are scored by the reference."""
    order, query_blocks = query.class_blocks
    query_sorted = query.boxes[order]
    count = len(group.positions)
    coordinates = group.coordinates
    reference = np.zeros(count, dtype=bool)
    if align:
        matrices, reference = _group_transforms(group, query_sorted, query_blocks)
        coordinates = np.moveaxis(_warp_boxes(group.boxes, matrices), -1, 0)
    pairs = group.pairs_with(query_blocks)
    ious = _paired_iou(coordinates[:, :, pairs.rows], query_sorted[pairs.columns].T)
    totals = np.zeros(count)
    large_blocks = []
    singles = []  # classes with one box on both sides: their pair is fixed
    for offset, rows, columns in pairs.runs:
        if rows == 1 and columns == 1:
            singles.append(offset)
            continue
        block = ious[:, offset: offset + rows * columns].reshape(count, rows, columns)
        if _pairing_count(rows, columns) <= _MAX_PAIRINGS:
            totals += _block_optimum(block, maximize=True)[0]
        else:
            large_blocks.append(block)
    if singles:
        totals += ious[:, singles].sum(axis=1)
    denominator = max(group.size, len(query))
    if large_blocks:
        # An assignment's sum is at most the sum of its rows' (and of its columns') best IoUs.
        bound = totals + sum(np.minimum(b.max(axis=2).sum(axis=1), b.max(axis=1).sum(axis=1)) for b in large_blocks)
        exact = totals.copy()
        settled = np.zeros(count, dtype=bool)
        best = -np.inf
        for k in np.argsort(-bound, kind="stable"):
            if bound[k] / denominator < best - _RESCORE_MARGIN:
                break
            exact[k] += sum(b[k][linear_sum_assignment(b[k], maximize=True)].sum() for b in large_blocks)
            settled[k] = True
            best = max(best, exact[k] / denominator)
        # Unsettled key frames cannot reach the best: their bound stands in (below the re-scoring margin).
        totals = np.where(settled, exact, bound)
    scores = totals / denominator
    for k in np.flatnonzero(reference):
        scores[k] = object_similarity(group.frames[k], query, tolerance=group.size + len(query), align=align)
    return scores
