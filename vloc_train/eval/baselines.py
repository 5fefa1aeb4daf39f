"""Classical place-recognition baselines: the floor every learnt figure is reported beside.

Each baseline turns an image into a description and two descriptions into a distance
(small = same place), like a Siamese network does, so the same pair and retrieval metrics
score all of them:

- ``raw_pixels``: grey thumbnail (area-resized to ``size``), standardised per image (zero
  mean, unit variance, so global brightness changes cancel), Euclidean distance / sqrt(n).
- ``hog``: Dalal-Triggs HOG (8 px cells, 2x2-cell blocks, 9 unsigned orientations, L2-Hys)
  of the grey image resized to ``size``, Euclidean distance.
- ``orb_ransac``: ORB keypoints (OpenCV, on the grey image scaled so its short side is at
  least ``min_side`` px), Hamming matches with Lowe's ratio test, a RANSAC homography; the
  distance is 1 / (1 + inliers). It compares two images at a time, so retrieval with it
  costs one match per query-reference pair.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

BASELINES = ("raw_pixels", "hog", "orb_ransac")


def _grey(image_bgr: np.ndarray) -> np.ndarray:
    return image_bgr if image_bgr.ndim == 2 else cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)


@dataclass(frozen=True)
class RawPixels:
    """Per-image-standardised grey thumbnails; ``size`` is (height, width)."""

    size: tuple[int, int] = (24, 32)
    name: str = "raw_pixels"
    pairwise_only: bool = False

    def describe(self, image_bgr: np.ndarray) -> np.ndarray:
        height, width = self.size
        thumbnail = cv2.resize(_grey(image_bgr), (width, height), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        spread = thumbnail.std()
        return ((thumbnail - thumbnail.mean()) / (spread if spread > 1e-9 else 1.0)).astype(np.float32)

    def distances(self, query: np.ndarray, keys: np.ndarray) -> np.ndarray:
        keys = np.asarray(keys, dtype=np.float64).reshape(-1, query.size)
        return np.sqrt(((keys - np.asarray(query, dtype=np.float64).ravel()) ** 2).mean(axis=1))


def hog_descriptor(grey: np.ndarray, cell: int = 8, block: int = 2, bins: int = 9, clip: float = 0.2) -> np.ndarray:
    """Dalal-Triggs HOG of a grey image: unsigned gradient orientations in ``bins`` bins per
    ``cell`` x ``cell`` cell (votes weighted by magnitude, split linearly between the two
    nearest bins), ``block`` x ``block``-cell blocks at a one-cell stride, L2-Hys normalised.

    Written with numpy because OpenCV 5 (this project's OpenCV) no longer ships HOGDescriptor.
    """
    image = np.asarray(grey, dtype=np.float64)
    gx = np.zeros_like(image)
    gy = np.zeros_like(image)
    gx[:, 1:-1] = image[:, 2:] - image[:, :-2]  # centred [-1, 0, 1]; zero at the border
    gy[1:-1, :] = image[2:, :] - image[:-2, :]
    magnitude = np.hypot(gx, gy)
    orientation = np.rad2deg(np.arctan2(gy, gx)) % 180.0
    position = orientation / (180.0 / bins) - 0.5  # bin centres at (k + 0.5) * 180 / bins
    lower = np.floor(position).astype(np.int64)
    upper_weight = position - lower
    cells_y, cells_x = image.shape[0] // cell, image.shape[1] // cell
    if cells_y < block or cells_x < block:
        raise ValueError(f"image {image.shape[1]}x{image.shape[0]} is smaller than one {block}x{block}-cell block of {cell} px cells")
    histogram = np.zeros((cells_y, cells_x, bins))
    rows = (np.arange(cells_y * cell) // cell)[:, None]
    columns = (np.arange(cells_x * cell) // cell)[None, :]
    crop = (slice(0, cells_y * cell), slice(0, cells_x * cell))
    rows, columns = np.broadcast_to(rows, (cells_y * cell, cells_x * cell)), np.broadcast_to(columns, (cells_y * cell, cells_x * cell))
    for bin_index, weight in ((lower[crop] % bins, 1.0 - upper_weight[crop]), ((lower[crop] + 1) % bins, upper_weight[crop])):
        np.add.at(histogram, (rows, columns, bin_index), magnitude[crop] * weight)
    blocks = []
    for y in range(cells_y - block + 1):
        for x in range(cells_x - block + 1):
            vector = histogram[y : y + block, x : x + block].ravel()
            vector = vector / np.sqrt((vector**2).sum() + 1e-12)
            vector = np.minimum(vector, clip)
            blocks.append(vector / np.sqrt((vector**2).sum() + 1e-12))
    return np.concatenate(blocks).astype(np.float32)


@dataclass(frozen=True)
class Hog:
    """HOG (:func:`hog_descriptor`) of the grey image resized to ``size`` (height, width; multiples of 8, at least 16)."""

    size: tuple[int, int] = (48, 64)
    name: str = "hog"
    pairwise_only: bool = False

    def __post_init__(self) -> None:
        height, width = self.size
        if height < 16 or width < 16 or height % 8 or width % 8:
            raise ValueError(f"hog size must be multiples of 8 and at least 16 px, got {list(self.size)}")

    def describe(self, image_bgr: np.ndarray) -> np.ndarray:
        height, width = self.size
        return hog_descriptor(cv2.resize(_grey(image_bgr), (width, height), interpolation=cv2.INTER_AREA))

    def distances(self, query: np.ndarray, keys: np.ndarray) -> np.ndarray:
        keys = np.asarray(keys, dtype=np.float64).reshape(-1, query.size)
        return np.sqrt(((keys - np.asarray(query, dtype=np.float64).ravel()) ** 2).sum(axis=1))


@dataclass(frozen=True)
class OrbFeatures:
    keypoints: np.ndarray  # (N, 2) pixel coordinates
    descriptors: np.ndarray | None  # (N, 32) uint8


@dataclass(frozen=True)
class OrbRansac:
    """ORB + ratio-test matching + RANSAC homography; distance = 1 / (1 + inliers)."""

    features: int = 500
    min_side: int = 240
    ratio: float = 0.8
    ransac_px: float = 5.0
    name: str = "orb_ransac"
    pairwise_only: bool = True

    def describe(self, image_bgr: np.ndarray) -> OrbFeatures:
        grey = _grey(image_bgr)
        scale = max(1.0, self.min_side / max(min(grey.shape[:2]), 1))
        if scale > 1.0:  # ORB's 31 px patches find nothing in thumbnail-sized images
            grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        orb = cv2.ORB_create(nfeatures=self.features)
        keypoints, descriptors = orb.detectAndCompute(grey, None)
        points = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(-1, 2)
        return OrbFeatures(points, descriptors)

    def inliers(self, a: OrbFeatures, b: OrbFeatures) -> int:
        if a.descriptors is None or b.descriptors is None or len(a.descriptors) < 2 or len(b.descriptors) < 2:
            return 0
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        good = [m[0] for m in matcher.knnMatch(a.descriptors, b.descriptors, k=2) if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if len(good) < 4:
            return 0
        source = a.keypoints[[m.queryIdx for m in good]]
        target = b.keypoints[[m.trainIdx for m in good]]
        _, mask = cv2.findHomography(source, target, cv2.RANSAC, self.ransac_px)
        return int(mask.sum()) if mask is not None else 0

    def distances(self, query: OrbFeatures, keys: Sequence[OrbFeatures]) -> np.ndarray:
        return np.array([1.0 / (1.0 + self.inliers(query, key)) for key in keys], dtype=np.float64)


def build_baselines(names: Sequence[str], raw_size: Sequence[int] = (24, 32), hog_size: Sequence[int] = (48, 64),
                    orb_features: int = 500) -> list:  # fmt: skip
    """The named baselines; unknown names are refused with the list of known ones."""
    unknown = [name for name in names if name not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline {unknown[0]!r}; choose from {', '.join(BASELINES)}")
    made = {"raw_pixels": lambda: RawPixels(tuple(int(v) for v in raw_size)), "hog": lambda: Hog(tuple(int(v) for v in hog_size)),
            "orb_ransac": lambda: OrbRansac(features=int(orb_features))}  # fmt: skip
    return [made[name]() for name in names]


def describe_all(baseline, images: dict) -> dict:
    """``{key: description}`` for ``{key: BGR image}``."""
    return {key: baseline.describe(image) for key, image in images.items()}


def pair_distances(baseline, descriptions: dict, pairs: Sequence[tuple]) -> np.ndarray:
    """Distance of each (key_a, key_b) pair."""
    if baseline.pairwise_only:
        return np.array([baseline.distances(descriptions[a], [descriptions[b]])[0] for a, b in pairs], dtype=np.float64)
    return np.array([float(baseline.distances(descriptions[a], descriptions[b][None])[0]) for a, b in pairs], dtype=np.float64)


def distance_matrix(baseline, queries: Sequence, references: Sequence) -> np.ndarray:
    """(len(queries), len(references)) distances between descriptions."""
    if baseline.pairwise_only:
        return np.stack([baseline.distances(query, list(references)) for query in queries])
    keys = np.stack(list(references))
    return np.stack([baseline.distances(query, keys) for query in queries])
