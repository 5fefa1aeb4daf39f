"""The 13 landing markers of the synthetic world (seed 002: UAVLD-like).

Each marker is a square binary pattern of 6 x 6 cells: a black border one cell wide around
a 4 x 4 grid of data bits. It is printed on a white quiet zone one cell wide, so the
printed sheet is 8 x 8 cells; ``size_m`` (markers.csv) is the side of the black square,
whose corners are the label keypoints. The code book is fixed (not seeded by the world),
so a detector trained on one world recognises the markers of any other.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from vloc_runtime.formats import atomic_write_text
from vloc_runtime.positioning import read_marker_patterns

MARKER_COUNT = 13
DATA_BITS = 4
PATTERN_CELLS = DATA_BITS + 2  # with the black border
SHEET_CELLS = PATTERN_CELLS + 2  # with the white quiet zone
MARKER_SIZES_M: tuple[float, ...] = tuple(round(0.3 + 0.1 * i, 3) for i in range(MARKER_COUNT))
_CODEBOOK_SEED = 2023


def _rotations(bits: np.ndarray) -> list[np.ndarray]:
    return [np.rot90(bits, k) for k in range(4)]


def _build_codebook() -> tuple[np.ndarray, ...]:
    """Greedy code book: every pair of codes differs in >= 5 bits under every rotation.

    Codes that look alike under rotation of themselves are refused too, so the marker's
    orientation (and the corner order) is recoverable from its pattern.
    """
    rng = np.random.default_rng(_CODEBOOK_SEED)
    accepted: list[np.ndarray] = []
    for value in rng.permutation(1 << (DATA_BITS * DATA_BITS)):
        bits = ((int(value) >> np.arange(DATA_BITS * DATA_BITS)) & 1).reshape(DATA_BITS, DATA_BITS).astype(np.uint8)
        if not 5 <= bits.sum() <= 11:
            continue
        if min(int(np.sum(bits != r)) for r in _rotations(bits)[1:]) < 4:
            continue
        if all(min(int(np.sum(bits != r)) for r in _rotations(other)) >= 5 for other in accepted):
            accepted.append(bits)
        if len(accepted) == MARKER_COUNT:
            return tuple(accepted)
    raise RuntimeError("could not build the marker code book")


CODEBOOK: tuple[np.ndarray, ...] = _build_codebook()


def marker_sheet(marker_id: int) -> np.ndarray:
    """(8, 8) uint8 cells of the printed sheet: 255 white, 0 black; row 0 is the marker's top edge.

    The top edge is the one joining the first two corners of ``Marker.corners_world()``.
    """
    if not 0 <= marker_id < MARKER_COUNT:
        raise ValueError(f"marker id {marker_id} out of range 0..{MARKER_COUNT - 1}")
    sheet = np.full((SHEET_CELLS, SHEET_CELLS), 255, np.uint8)
    sheet[1:-1, 1:-1] = 0
    sheet[2:-2, 2:-2] = CODEBOOK[marker_id] * 255
    return sheet


def marker_names() -> list[str]:
    return [f"marker_{i:02d}" for i in range(MARKER_COUNT)]


def write_marker_patterns(path: Path) -> Path:
    """Write this world's code book as the ``marker_patterns.json`` that ``vloc-runtime pnp`` reads next to markers.csv.

    Row 0 of each grid is the marker's top edge (from its first to its second corner, the documented
    corner order); 1 = white.
    """
    document = {
        "description": "vloc synthetic world marker data bits; row 0 = top edge (corner 1 -> corner 2); 1 = white",
        "border_cells": 1,
        "patterns": {str(marker_id): bits.astype(int).tolist() for marker_id, bits in enumerate(CODEBOOK)},
    }
    atomic_write_text(path, json.dumps(document, indent=1) + "\n")
    return path


def dataset_patterns(data_dir: Path) -> dict[int, np.ndarray]:
    """Marker id -> printed data bits for a markers dataset: its marker_patterns.json, else this world's code book."""
    path = Path(data_dir) / "marker_patterns.json"
    if path.is_file():
        return read_marker_patterns(path)
    return {marker_id: bits.astype(np.uint8) for marker_id, bits in enumerate(CODEBOOK)}
