"""Markers seen in one image: a detector's boxes or the ground-truth labels, as :class:`MarkerObservation`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vloc_runtime.formats import FormatError


@dataclass(frozen=True)
class MarkerObservation:
    """One marker in one image: its id, its box in pixels and, when known, its 5 keypoints (4 corners, centre)."""

    marker_id: int
    box_xyxy: np.ndarray
    score: float = 1.0
    keypoints: np.ndarray | None = None  # (5, 2) pixels, documented corner order, then the centre
    detected_id: int | None = None  # the detector's class when the printed pattern showed another id



def read_marker_labels(path: Path, image_width: int, image_height: int) -> list[MarkerObservation]:
    """Ground-truth markers from a YOLO label file (``cls cx cy w h`` [+ ``x y v`` x 5]), in pixels.

    Keypoints are kept only when all 5 are labelled and visible (v > 0).
    """
    path = Path(path)
    if not path.is_file():
        return []
    observations = []
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        fields = text.split()
        if not fields:
            continue
        if len(fields) not in (5, 5 + 15):
            raise FormatError(
                path,
                f"expected 5 values (cls cx cy w h) or 20 (+ x y v for 5 keypoints), found {len(fields)}",
                number,
            )
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise FormatError(path, f"non-numeric value in {text.strip()!r}", number) from None
        if values[0] != int(values[0]) or values[0] < 0:
            raise FormatError(path, f"class {fields[0]!r} is not a non-negative integer", number)
        cx, cy, w, h = (
            values[1] * image_width,
            values[2] * image_height,
            values[3] * image_width,
            values[4] * image_height,
        )
        box = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
        keypoints = None
        if len(values) == 20:
            triples = np.asarray(values[5:], dtype=np.float64).reshape(5, 3)
            if np.all(triples[:, 2] > 0):
                keypoints = triples[:, :2] * np.array([image_width, image_height])
        observations.append(MarkerObservation(int(values[0]), box, 1.0, keypoints))
    return observations


def observations_from_detections(
    boxes_xyxy: np.ndarray, scores: np.ndarray, class_ids: np.ndarray
) -> list[MarkerObservation]:
    """A detector's boxes (class id = marker id) as marker observations."""
    return [
        MarkerObservation(int(c), np.asarray(b, dtype=np.float64), float(s))
        for b, s, c in zip(
            np.asarray(boxes_xyxy).reshape(-1, 4),
            np.asarray(scores).reshape(-1),
            np.asarray(class_ids).reshape(-1),
        )
    ]


# A localisable frame shows at least this many markers whole (seed 002's PnP needs 4 points; the
# frames the issue-15 localisation goal counts).
LOCALISABLE_MIN_MARKERS = 4


def fully_visible_markers(path: Path) -> int:
    """How many labelled markers in a YOLO pose label file have all 5 keypoints visible (v = 2).

    Visibility 2 is "seen", 1 "in the image but covered", 0 "outside the image" (the markers
    dataset's convention); a box-only label (5 values) counts as not fully visible. A missing
    file is a frame without labelled markers.
    """
    path = Path(path)
    if not path.is_file():
        return 0
    count = 0
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        fields = text.split()
        if not fields:
            continue
        if len(fields) not in (5, 5 + 15):
            raise FormatError(
                path, f"expected 5 values (cls cx cy w h) or 20 (+ x y v for 5 keypoints), found {len(fields)}", number
            )
        if len(fields) == 20:
            try:
                visibility = [float(fields[7 + 3 * k]) for k in range(5)]
            except ValueError:
                raise FormatError(path, f"non-numeric visibility in {text.strip()!r}", number) from None
            count += all(v == 2 for v in visibility)
    return count


def localisable_mask(label_paths: list[Path], min_markers: int = LOCALISABLE_MIN_MARKERS) -> list[bool]:
    """Per frame: at least ``min_markers`` markers fully in view according to its ground-truth labels."""
    return [fully_visible_markers(path) >= min_markers for path in label_paths]
