"""Markers' printed data bits: read them from a JSON file and decode them inside a fitted square.

A clear match of the data cells gives both the marker's id and which image corner is its
first corner (the documented corner order of ``vloc_runtime.formats.Marker``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import FormatError


def read_marker_patterns(path: str | Path) -> dict[int, np.ndarray]:
    """Marker id -> (N, N) data bits (1 = white) from a JSON file ``{"patterns": {"<id>": [[...], ...]}}``.

    Row 0 is the marker's top edge, the one from its first corner to its second (the
    documented corner order); the black border around the data cells is implied.
    """
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "marker patterns file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise FormatError(path, f"not JSON ({error.msg})", error.lineno) from None
    if not isinstance(data, dict) or not isinstance(data.get("patterns"), dict):
        raise FormatError(path, 'expected {"patterns": {"<marker id>": [[0/1, ...], ...]}}')
    patterns = {}
    for key, rows in data["patterns"].items():
        bits = np.asarray(rows)
        if (
            not key.isdigit()
            or bits.ndim != 2
            or bits.shape[0] != bits.shape[1]
            or not np.isin(bits, (0, 1)).all()
        ):
            raise FormatError(path, f"pattern {key!r}: expected a marker id and a square grid of 0/1 bits")
        patterns[int(key)] = bits.astype(np.uint8)
    return patterns


def _read_data_cells(grey: np.ndarray, quad: np.ndarray, n: int) -> np.ndarray | None:
    """The n x n data cells inside ``quad`` read as bits (True = white), one (n, n) grid per corner labelling.

    The black square is divided into (n + 2) x (n + 2) cells (border + n x n data bits) and
    each data cell's centre is sampled through the homography of the labelling that starts at
    ``quad[0]``. Starting at ``quad[k]`` instead turns the grid k quarter turns, so the other
    labellings are rotations of the same samples. None when the cells show no contrast (a
    small or blurred marker cannot be read).
    """
    cells = n + 2
    canonical = np.float32([[0, 0], [cells, 0], [cells, cells], [0, cells]])
    centres = np.array([[c + 1.5, r + 1.5] for r in range(n) for c in range(n)], dtype=np.float32).reshape(
        -1, 1, 2
    )
    homography = cv2.getPerspectiveTransform(canonical, quad.astype(np.float32))
    points = cv2.perspectiveTransform(centres, homography).reshape(-1, 2)
    samples = cv2.remap(
        grey, points[:, 0:1].astype(np.float32), points[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).reshape(n, n).astype(np.float64)  # fmt: skip
    low, high = samples.min(), samples.max()
    if high - low < 30:
        return None
    grid = samples > (low + high) / 2
    return np.stack([np.rot90(grid, shift) for shift in range(4)])


def decode_marker(grey: np.ndarray, quad: np.ndarray, patterns: dict[int, np.ndarray]) -> tuple[int, int] | None:
    """(marker id, corner shift) read from the printed data cells inside ``quad``.

    Every (id, labelling) pair is compared with the image; the answer is given only when one
    pair matches clearly: at most 1 wrong bit, and every other pair at least 3 bits worse.
    Patterns that are rotations of each other, small or blurred markers return None.
    """
    wrong_bits, ids, shifts = [], [], []
    for n in sorted({bits.shape[0] for bits in patterns.values()}):
        readings = _read_data_cells(grey, quad, n)
        if readings is None:
            continue
        same_size = [marker_id for marker_id, bits in patterns.items() if bits.shape[0] == n]
        expected = np.stack([patterns[marker_id].astype(bool) for marker_id in same_size])  # (P, n, n)
        wrong = np.sum(readings[:, None] != expected[None], axis=(2, 3))  # (4 shifts, P)
        wrong_bits.append(wrong.ravel())
        ids.append(np.tile(same_size, 4))
        shifts.append(np.repeat(np.arange(4), len(same_size)))
    if not wrong_bits:
        return None
    wrong_all, ids_all, shifts_all = np.concatenate(wrong_bits), np.concatenate(ids), np.concatenate(shifts)
    if len(wrong_all) < 2:
        return None
    order = np.lexsort((shifts_all, ids_all, wrong_all))
    best, second = wrong_all[order[0]], wrong_all[order[1]]
    if best <= 1 and second >= best + 3:
        return int(ids_all[order[0]]), int(shifts_all[order[0]])
    return None


def decode_corner_shift(grey: np.ndarray, quad: np.ndarray, bits: np.ndarray) -> int | None:
    """Which of ``quad``'s corners is the marker's first corner, read from its printed data cells (see decode_marker)."""
    decoded = decode_marker(grey, quad, {0: bits})
    return None if decoded is None else decoded[1]
