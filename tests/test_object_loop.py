"""Seed 001's object-level loop closure: the matcher against hand-computed IoUs and the paper's worked examples.

The paper's Tables 2-4 give each object's box as (cx, cy, w, h) in image fractions and the IoU of the
historical and current boxes; the means are 0.48 (no loop at 0.7), 0.905 and 0.95 (loops at 0.8).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.errors import InputError
from vloc_runtime.object_loop import (
    FrameObjects,
    ObjectLoopDetector,
    align_boxes,
    fit_homographies,
    fused_similarity,
    object_similarity,
    paired_ious,
    place_objects,
    siamese_similarity,
    signature,
)
from vloc_runtime.semantic_library import SemanticLibrary, read_library

LIBRARY = read_library(Path(__file__).resolve().parents[1] / "configs" / "library" / "indoor20.yaml")


def frame(rows: list[tuple[str, float, float, float, float]], score: float = 0.9) -> FrameObjects:
    """Objects from the paper's (class, cx, cy, w, h) rows, on a 1000 x 1000 image."""
    boxes = np.array([[cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2] for _, cx, cy, w, h in rows]) * 1000
    return FrameObjects(boxes, tuple(name for name, *_ in rows), np.full(len(rows), score))


TABLE2 = (  # different places: historical, current
    [("clock", .04, .17, .07, .12), ("sofa", .43, .78, .58, .46), ("chair", .82, .76, .25, .45),
     ("teddy bear", .53, .53, .07, .10), ("teddy bear", .46, .55, .08, .10)],
    [("clock", .10, .17, .10, .13), ("sofa", .51, .79, .55, .45), ("chair", .89, .77, .23, .44),
     ("teddy bear", .54, .55, .08, .10), ("teddy bear", .61, .53, .07, .10)],
)
TABLE3 = (  # the same place with a dynamic object (handbag) gone
    [("bed", .53, .57, 1.02, .90), ("chair", .22, .40, .14, .38), ("handbag", .48, .24, .11, .27)],
    [("bed", .54, .57, 1.00, .96), ("chair", .22, .40, .15, .40)],
)
TABLE4 = (  # the same place under changed illumination (the paper's detector calls the tv "tvmonitor")
    [("tvmonitor", .20, .34, .17, .15), ("sofa", .56, .63, .73, .56), ("chair", .52, .42, .16, .24)],
    [("tvmonitor", .20, .34, .17, .15), ("sofa", .56, .63, .74, .58), ("chair", .52, .42, .17, .25)],
)


def test_library_has_the_papers_20_static_classes_and_excludes_dynamic_ones():
    assert len(LIBRARY.static) == 20 and "tv" in LIBRARY.static and "person" in LIBRARY.dynamic
    assert not LIBRARY.is_static("teddy bear") and not LIBRARY.is_static("handbag")
    assert LIBRARY.is_static("tvmonitor")  # through the alias


def test_hand_computed_iou_of_the_clock_pair():
    # clock: x 0.005-0.075 vs 0.05-0.15 (overlap 0.025), y 0.11-0.23 vs 0.105-0.235 (overlap 0.12)
    expected = (0.025 * 0.12) / (0.07 * 0.12 + 0.10 * 0.13 - 0.025 * 0.12)
    pairs = paired_ious(frame([TABLE2[0][0]]), frame([TABLE2[1][0]]))
    assert pairs[0][2] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize(
    "table, paper_ious, paper_mean, threshold, loop",
    [(TABLE2, {"clock": 0.16, "sofa": 0.73, "chair": 0.56}, 0.48, 0.7, False),
     (TABLE3, {"bed": 0.92, "chair": 0.89}, 0.905, 0.8, True),
     (TABLE4, {"tv": 1.0, "sofa": 0.95, "chair": 0.90}, 0.95, 0.8, True)],
)
def test_the_papers_worked_examples(table, paper_ious, paper_mean, threshold, loop):
    historical, current = (place_objects(frame(rows), LIBRARY) for rows in table)
    assert signature(historical) == signature(current)  # dynamic objects left out on both sides
    ious = {historical.class_names[i]: iou for i, _, iou in paired_ious(historical, current)}
    assert set(ious) == set(paper_ious)
    for name, paper_iou in paper_ious.items():
        assert ious[name] == pytest.approx(paper_iou, abs=0.035)  # the paper rounds; chair 0.529 vs 0.56 is the widest
    similarity = object_similarity(historical, current)
    assert similarity == pytest.approx(paper_mean, abs=0.015)
    detector = ObjectLoopDetector(LIBRARY, threshold=threshold)
    first = detector.process(0, frame(table[0]))
    second = detector.process(1, frame(table[1]))
    assert first.became_keyframe and not first.is_loop
    assert second.is_loop is loop and second.matched_frame == 0
    assert second.became_keyframe is (not loop)


def test_dynamic_and_unconfident_objects_never_enter_a_signature():
    objects = FrameObjects(np.array([[0, 0, 10, 10], [5, 5, 20, 20], [1, 1, 9, 9], [0, 0, 4, 4]], float),
                           ("person", "chair", "dog", "sofa"), np.array([0.99, 0.9, 0.99, 0.2]))
    kept = place_objects(objects, LIBRARY)
    assert signature(kept) == "chair:1"
    assert "person" not in signature(kept) and "dog" not in signature(kept)


def test_different_signatures_are_not_compared_unless_tolerated():
    a = place_objects(frame([("sofa", .5, .5, .2, .2), ("chair", .2, .2, .1, .1)]), LIBRARY)
    b = place_objects(frame([("sofa", .5, .5, .2, .2)]), LIBRARY)
    assert object_similarity(a, b) is None
    # one missed chair: the sofa pairs at IoU 1, the chair counts as 0 over max(2, 1) objects
    assert object_similarity(a, b, tolerance=1) == pytest.approx(0.5)


def test_alignment_recovers_a_shifted_view():
    rows = [("sofa", .3, .6, .2, .15), ("chair", .6, .4, .1, .12), ("lamp", .8, .7, .05, .2), ("door", .15, .3, .1, .3)]
    a = place_objects(frame(rows), LIBRARY)
    shifted = [(name, cx + 0.06, cy - 0.04, w, h) for name, cx, cy, w, h in rows]
    b = place_objects(frame(shifted), LIBRARY)
    assert object_similarity(a, b) < 0.6
    assert object_similarity(a, b, align=True) == pytest.approx(1.0, abs=1e-6)
    assert np.allclose(align_boxes(a, b), b.boxes[[b.class_names.index(n) for n in a.class_names]], atol=1e-6)


def test_frames_without_static_objects_are_neither_loops_nor_keyframes():
    detector = ObjectLoopDetector(LIBRARY)
    result = detector.process(0, frame([("person", .5, .5, .2, .4)]))
    assert result.signature == "" and not result.is_loop and not result.became_keyframe
    assert detector.keyframes == []


def test_fusion_and_siamese_similarity():
    assert siamese_similarity(0.0, 2.0) == 1.0 and siamese_similarity(2.0, 2.0) == pytest.approx(0.5)
    assert fused_similarity(0.9, 0.5, 0.5) == pytest.approx(0.7)
    assert fused_similarity(None, 0.8, 0.25) == pytest.approx(0.6)
    with pytest.raises(InputError, match="object_weight"):
        fused_similarity(0.5, 0.5, 1.5)


def test_library_round_trips_and_refuses_bad_fields(tmp_path):
    again = SemanticLibrary.from_json(LIBRARY.to_json())
    assert again == LIBRARY
    with pytest.raises(InputError, match="both static and dynamic: chair"):
        SemanticLibrary("bad", ("chair",), ("chair",), 0.5)
    with pytest.raises(InputError, match="missing field"):
        SemanticLibrary.from_mapping({"name": "x", "static": ["a"]})
    with pytest.raises(InputError, match="3 boxes, 2 class names"):
        FrameObjects(np.zeros((3, 4)), ("a", "b"), np.zeros(3))


def test_alignment_never_fits_a_transform_its_pairs_pin_down():
    """Two boxes of the same classes in another layout: a similarity would map them exactly, a translation cannot."""
    a = place_objects(frame([("sofa", .2, .2, .1, .1), ("chair", .3, .3, .1, .1)]), LIBRARY)
    b = place_objects(frame([("sofa", .5, .5, .1, .1), ("chair", .8, .2, .1, .1)]), LIBRARY)
    assert object_similarity(a, b, align=True) < 0.2
    one = place_objects(frame([("sofa", .2, .2, .1, .1)]), LIBRARY)
    elsewhere = place_objects(frame([("sofa", .7, .6, .1, .1)]), LIBRARY)
    assert object_similarity(one, elsewhere, align=True) == 0.0  # a single pair is not aligned at all


def test_one_assignment_over_all_classes_equals_the_per_class_assignments():
    """object_similarity's single penalised assignment gives paired_ious' per-class mean IoU (random frames)."""
    rng = np.random.default_rng(5)
    names = ["sofa", "chair", "lamp", "door"]
    for _ in range(200):
        def random_frame(count):
            centres = rng.uniform(0.1, 0.9, (count, 2))
            sizes = rng.uniform(0.05, 0.3, (count, 2))
            return place_objects(frame([(str(rng.choice(names)), *c, *s) for c, s in zip(centres, sizes)]), LIBRARY)
        a, b = random_frame(int(rng.integers(1, 8))), random_frame(int(rng.integers(1, 8)))
        if not len(a) or not len(b):
            continue
        expected = sum(iou for _, _, iou in paired_ious(a, b)) / max(len(a), len(b))
        assert object_similarity(a, b, tolerance=20) == pytest.approx(expected, abs=1e-12)


def _random_frames(rng, names, count, max_objects, copies_of=None):
    frames = []
    for _ in range(count):
        if copies_of is not None and rng.random() < 0.5:
            # a jittered copy (same signature, nearby boxes) with sometimes one object dropped or added
            source = copies_of[int(rng.integers(len(copies_of)))]
            rows = [(n, (b[0] + b[2]) / 2000, (b[1] + b[3]) / 2000, (b[2] - b[0]) / 1000, (b[3] - b[1]) / 1000)
                    for n, b in zip(source.class_names, source.boxes)]
            rows = [(n, cx + rng.normal(0, 0.02), cy + rng.normal(0, 0.02), w, h) for n, cx, cy, w, h in rows]
            if len(rows) > 1 and rng.random() < 0.3:
                rows.pop(int(rng.integers(len(rows))))
            if rng.random() < 0.3:
                rows.append((str(rng.choice(names)), *rng.uniform(0.1, 0.9, 2), *rng.uniform(0.05, 0.3, 2)))
            rng.shuffle(rows)
        else:
            n = int(rng.integers(1, max_objects + 1))
            rows = [(str(rng.choice(names)), *rng.uniform(0.1, 0.9, 2), *rng.uniform(0.05, 0.3, 2)) for _ in range(n)]
        frames.append(place_objects(frame(rows), LIBRARY))
    return frames


@pytest.mark.parametrize("tolerance, align", [(0, False), (1, False), (0, True), (1, True), (2, True)])
def test_the_signature_index_decides_as_the_exhaustive_rule(tolerance, align):
    """best_match (signature index, batched scores) == best_match_exhaustive (object_similarity one by one)."""
    rng = np.random.default_rng(11 + tolerance + 10 * align)
    names = ["sofa", "chair", "lamp"]  # few classes: many equal signatures, blocks of several boxes
    keys = _random_frames(rng, names, 60, 6)
    keys += [keys[3], keys[7]]  # duplicates: a tie, the earliest key frame must win
    queries = _random_frames(rng, names, 80, 6, copies_of=keys)
    detector = ObjectLoopDetector(LIBRARY, 0.8, tolerance, align, [(10 + i, k) for i, k in enumerate(keys)])
    compared = 0
    for query in queries:
        fast, reference = detector.best_match(query), detector.best_match_exhaustive(query)
        assert fast[0] == reference[0] and fast[1] == reference[1]  # bit for bit
        compared += fast[0] >= 0
    assert compared > 40


def test_the_index_solves_large_blocks_and_follows_the_keyframe_list():
    """Classes with many boxes (beyond the exhaustive pairings) go through the bound and the solver; the index
    follows key frames that process() appends, as the exhaustive rule does."""
    rng = np.random.default_rng(3)
    base = [("chair", *rng.uniform(0.1, 0.9, 2), 0.1, 0.1) for _ in range(7)] + [("sofa", 0.5, 0.5, 0.3, 0.2)]
    keys = []
    for _ in range(30):
        keys.append(place_objects(frame([(n, cx + rng.normal(0, 0.03), cy + rng.normal(0, 0.03), w, h)
                                         for n, cx, cy, w, h in base]), LIBRARY))
    fast, slow = ObjectLoopDetector(LIBRARY, 0.9), ObjectLoopDetector(LIBRARY, 0.9)
    for position, key in enumerate(keys):
        a, b = fast.process(position, key), slow.process(position, key)
        assert a == b
        assert slow.best_match_exhaustive(key) == fast.best_match(key)
    assert len(fast.keyframes) == len(slow.keyframes) > 1


def test_batched_homography_fit_is_the_least_squares_fit_opencv_finds():
    """fit_homographies against cv2.findHomography(src, dst, 0): exact on noiseless points, a reprojection
    error no larger than OpenCV's on noisy ones; collinear points are refused."""
    rng = np.random.default_rng(2)
    truth = np.array([[1.02, 0.05, 20.0], [-0.03, 0.98, -10.0], [1e-4, -5e-5, 1.0]])
    source = rng.uniform(0, 600, (12, 7, 2))
    exact = cv2.perspectiveTransform(source.reshape(-1, 1, 2), truth).reshape(source.shape)
    fitted, ok = fit_homographies(source, exact)
    assert ok.all() and np.allclose(fitted, truth, atol=1e-8)
    noisy = exact + rng.normal(0, 3, exact.shape)
    fitted, ok = fit_homographies(source, noisy)
    for k in range(len(source)):
        opencv, _ = cv2.findHomography(source[k].astype(np.float32), noisy[k].astype(np.float32), 0)
        ours = cv2.perspectiveTransform(source[k].reshape(-1, 1, 2), fitted[k]).reshape(-1, 2)
        theirs = cv2.perspectiveTransform(source[k].reshape(-1, 1, 2), opencv).reshape(-1, 2)
        assert ((ours - noisy[k]) ** 2).sum() <= ((theirs - noisy[k]) ** 2).sum() + 1e-6
        assert np.abs(ours - theirs).max() < 0.1
    line = np.stack([np.linspace(0, 100, 6), np.linspace(0, 50, 6)], -1)[None]
    assert not fit_homographies(line, line + 1)[1][0]


def test_per_class_thresholds_filter_each_class_and_round_trip():
    library = SemanticLibrary("lib", ("chair", "sofa"), ("person",), 0.5, {}, {"sofa": 0.8})
    objects = FrameObjects(np.array([[0, 0, 10, 10], [5, 5, 20, 20], [1, 1, 9, 9]], float),
                           ("chair", "sofa", "sofa"), np.array([0.6, 0.7, 0.9]))
    kept = place_objects(objects, library)
    assert kept.class_names == ("chair", "sofa") and np.allclose(kept.scores, [0.6, 0.9])
    assert library.threshold_of("chair") == 0.5 and library.lowest_threshold == 0.5
    assert SemanticLibrary.from_json(library.to_json()) == library
    assert "class_thresholds" not in LIBRARY.to_mapping()  # libraries without them keep their JSON
    with pytest.raises(InputError, match="non-static classes: person"):
        SemanticLibrary("lib", ("chair",), ("person",), 0.5, {}, {"person": 0.3})
    with pytest.raises(InputError, match=r"not in \[0, 1\]: chair"):
        SemanticLibrary("lib", ("chair",), ("person",), 0.5, {}, {"chair": 1.5})


def test_paired_iou_is_box_iou_of_each_pair():
    from vloc_runtime.detection import box_iou
    from vloc_runtime.object_loop import _paired_iou

    rng = np.random.default_rng(9)
    corners = rng.uniform(0, 100, (6, 5, 2))
    boxes_a = np.concatenate([corners, corners + rng.uniform(-5, 40, (6, 5, 2))], axis=-1)  # some degenerate
    boxes_b = np.concatenate([c := rng.uniform(0, 100, (5, 2)), c + rng.uniform(1, 40, (5, 2))], axis=-1)
    paired = _paired_iou(np.moveaxis(boxes_a, -1, 0), boxes_b.T)
    assert paired.shape == (6, 5)
    # Bit-equal to the diagonal of the full matrix (pair p = key box p with query box p).
    assert all(np.array_equal(paired[k], np.diag(box_iou(boxes_a[k], boxes_b))) for k in range(len(boxes_a)))
    assert (paired == 0).any() and (paired > 0).any()


def test_same_class_pairs_cover_exactly_the_same_class_blocks():
    from vloc_runtime.object_loop import _SameClassPairs

    key = {"bench": slice(0, 2), "car": slice(2, 3), "tree": slice(3, 6)}
    query = {"bench": slice(0, 3), "tree": slice(3, 5), "sign": slice(5, 6)}
    pairs = _SameClassPairs.of(key, query)
    expected = [(r, c) for r in range(0, 2) for c in range(0, 3)] + [(r, c) for r in range(3, 6) for c in range(3, 5)]
    assert list(zip(pairs.rows.tolist(), pairs.columns.tolist())) == expected
    assert pairs.runs == ((0, 2, 3), (6, 3, 2))
