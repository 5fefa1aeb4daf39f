"""Contact sheets: a grid of samples with their labels drawn, written as one PNG.

Detection samples get their boxes (one colour per class, with the class name) and
keypoints (numbered dots; hollow when labelled but occluded); segmentation samples
the image (with any object boxes) beside its colourised mask; pairs both images side by side with a green "same
place" or red "different" bar. Samples are drawn at random from a seed.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.formats import atomic_write_bytes
from vloc_runtime.segmentation import colour_mask, default_palette

from vloc_train.data.formats.images import decode_image, encode_png
from vloc_train.data.samples import Collection, DetectionSample, MaskSample, PairSample, load_collections

FONT = cv2.FONT_HERSHEY_SIMPLEX
# Beyond this many boxes in one tile the name tags hide the image; boxes keep their colours.
MAX_NAMED_OBJECTS = 25


def _load_bgr(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Image letterboxed into ``size`` (w, h); a red cross tile when it cannot be read."""
    image, problem = decode_image(path, cv2.IMREAD_COLOR)
    if problem:
        tile = np.full((size[1], size[0], 3), 40, np.uint8)
        cv2.line(tile, (0, 0), (size[0] - 1, size[1] - 1), (0, 0, 255), 2)
        cv2.line(tile, (size[0] - 1, 0), (0, size[1] - 1), (0, 0, 255), 2)
        cv2.putText(tile, problem[:32], (4, size[1] // 2), FONT, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        return tile
    return image


def _fit(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Letterbox into (w, h): (tile, scale, (left, top) offset)."""
    height, width = image.shape[:2]
    scale = min(size[0] / width, size[1] / height)
    new_w, new_h = max(1, round(width * scale)), max(1, round(height * scale))
    interpolation = (
        cv2.INTER_NEAREST if image.dtype != np.uint8 else cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    )
    resized = cv2.resize(image, (new_w, new_h), interpolation=interpolation)
    tile = np.full((size[1], size[0], 3), 24, np.uint8)
    left, top = (size[0] - new_w) // 2, (size[1] - new_h) // 2
    tile[top : top + new_h, left : left + new_w] = resized
    return tile, scale, (left, top)


def _label(tile: np.ndarray, text: str, origin: tuple[int, int], colour: tuple[int, int, int]) -> None:
    (w, h), _ = cv2.getTextSize(text, FONT, 0.4, 1)
    x, y = max(origin[0], 0), max(origin[1], h + 2)
    cv2.rectangle(tile, (x, y - h - 3), (x + w + 2, y + 1), colour, -1)
    cv2.putText(tile, text, (x + 1, y - 1), FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)


def draw_detection(sample: DetectionSample, names: list[str], size: tuple[int, int]) -> np.ndarray:
    image = _load_bgr(sample.image, size)
    height, width = image.shape[:2]
    tile, scale, (left, top) = _fit(image, size)
    palette = default_palette(max(len(names), int(sample.classes.max(initial=0)) + 1))
    to_pixels = np.array([width, height, width, height]) if sample.normalised else np.ones(4)
    for index, (cls, box) in enumerate(zip(sample.classes, sample.boxes)):
        r, g, b = palette[int(cls)]
        x0, y0, x1, y1 = (np.asarray(box) * to_pixels * scale + [left, top, left, top]).round().astype(int)
        cv2.rectangle(tile, (x0, y0), (x1, y1), (b, g, r), 1, cv2.LINE_AA)
        if len(sample.classes) <= MAX_NAMED_OBJECTS:
            _label(tile, names[int(cls)] if int(cls) < len(names) else str(int(cls)), (x0, y0), (b, g, r))
        if sample.keypoints is None:
            continue
        for k, point in enumerate(sample.keypoints[index]):
            visibility = point[2] if len(point) > 2 else 2
            if visibility <= 0:
                continue
            px, py = point[:2] * (to_pixels[:2]) * scale + [left, top]
            centre = (int(round(px)), int(round(py)))
            cv2.circle(tile, centre, 3, (0, 255, 255), -1 if visibility >= 2 else 1, cv2.LINE_AA)
            cv2.putText(
                tile, str(k), (centre[0] + 3, centre[1] - 3), FONT, 0.3, (0, 255, 255), 1, cv2.LINE_AA
            )
    return tile


def draw_mask(sample: MaskSample, collection: Collection, size: tuple[int, int]) -> np.ndarray:
    """Image (with any object boxes) on the left, its colourised mask on the right."""
    half = (size[0] // 2, size[1])
    image = _load_bgr(sample.image, half)
    if sample.boxes is not None and len(sample.boxes):
        rows = sample.boxes
        boxes = np.stack(
            [
                rows[:, 1] - rows[:, 3] / 2,
                rows[:, 2] - rows[:, 4] / 2,
                rows[:, 1] + rows[:, 3] / 2,
                rows[:, 2] + rows[:, 4] / 2,
            ],
            axis=1,
        )
        detection = DetectionSample(sample.image, rows[:, 0].astype(int), boxes, normalised=True)
        left = draw_detection(detection, collection.box_names, half)
    else:
        left, _, _ = _fit(image, half)
    mask, problem = decode_image(sample.mask, cv2.IMREAD_UNCHANGED)
    if problem is None and mask.ndim == 2:
        palette = collection.palette or default_palette(len(collection.names))
        colours = colour_mask(mask, palette, collection.ignore_index)
        if collection.ignore_index is not None:
            colours[mask == collection.ignore_index] = (64, 64, 64)  # grey: no class
        right, _, _ = _fit(colours, half)
    else:
        right = np.full((half[1], half[0], 3), 40, np.uint8)
        _label(right, f"mask: {(problem or 'not single-channel')[:24]}", (2, half[1] - 4), (0, 0, 200))
    tile = np.full((size[1], size[0], 3), 24, np.uint8)
    tile[:, : half[0]] = left
    tile[:, half[0] : 2 * half[0]] = right
    return tile


def draw_pair(sample: PairSample, size: tuple[int, int]) -> np.ndarray:
    half = (size[0] // 2, size[1] - 14)
    left, _, _ = _fit(_load_bgr(sample.image_a, half), half)
    right, _, _ = _fit(_load_bgr(sample.image_b, half), half)
    tile = np.full((size[1], size[0], 3), 24, np.uint8)
    tile[: half[1], : half[0]] = left
    tile[: half[1], half[0] : 2 * half[0]] = right
    colour = (40, 160, 40) if sample.label == 1 else (40, 40, 200)
    tile[half[1] :] = colour
    text = "same place" if sample.label == 1 else "different"
    for column in ("distance_m", "place_gap"):
        if sample.extras.get(column):
            text += f"  {column}={sample.extras[column]}"
    cv2.putText(tile, text, (4, size[1] - 3), FONT, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def contact_sheet(
    collection: Collection,
    count: int = 16,
    columns: int = 4,
    tile_size: tuple[int, int] = (256, 192),
    seed: int = 0,
    split: str | None = None,
) -> np.ndarray:
    """A BGR grid of ``count`` random samples of one dataset (from ``split`` or all splits)."""
    pool = [s for name, samples in collection.splits.items() if split in (None, name) for s in samples]
    if not pool:
        raise ValueError(f"{collection.source}: no samples" + (f" in split {split!r}" if split else ""))
    rng = np.random.default_rng(seed)
    chosen = [pool[i] for i in sorted(rng.choice(len(pool), size=min(count, len(pool)), replace=False))]
    tiles = []
    for sample in chosen:
        if isinstance(sample, DetectionSample):
            tiles.append(draw_detection(sample, collection.names, tile_size))
        elif isinstance(sample, MaskSample):
            tiles.append(draw_mask(sample, collection, tile_size))
        else:
            tiles.append(draw_pair(sample, tile_size))
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    gap = 4
    sheet = np.full(
        (rows * (tile_size[1] + gap) + gap, columns * (tile_size[0] + gap) + gap, 3), 255, np.uint8
    )
    for index, tile in enumerate(tiles):
        r, c = divmod(index, columns)
        y, x = gap + r * (tile_size[1] + gap), gap + c * (tile_size[0] + gap)
        sheet[y : y + tile_size[1], x : x + tile_size[0]] = tile
    return sheet


def write_contact_sheet(
    path: str | os.PathLike,
    out: str | os.PathLike,
    count: int = 16,
    columns: int = 4,
    tile_size: tuple[int, int] = (256, 192),
    seed: int = 0,
    split: str | None = None,
    image_dirs: list[str | os.PathLike] | None = None,
) -> Path:
    """Draw the first dataset found at ``path`` into ``out`` (PNG, written atomically)."""
    collections = load_collections(path, image_dirs)
    sheet = contact_sheet(collections[0], count, columns, tile_size, seed, split)
    out = Path(out)
    atomic_write_bytes(out, encode_png(sheet))
    return out
