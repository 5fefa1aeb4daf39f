"""Image folders as the project reads them (sorted file names, known suffixes) and images as network input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.subcommands import CommandError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def list_images(
    directory: Path, pattern: str = "*", error: type[Exception] = CommandError, required: bool = True
) -> list[Path]:
    """Image files in ``directory`` matching the glob ``pattern`` (``**/*``: every subfolder too), sorted by path.

    ``error(message)`` is raised when the folder does not exist, and when it holds no images unless
    ``required`` is False (then the list is empty).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise error(f"{directory}: image folder not found")
    images = sorted(p for p in directory.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images and required:
        matching = f" matching {pattern!r}" if pattern != "*" else ""
        raise error(f"{directory}: no images{matching} ({', '.join(IMAGE_SUFFIXES)})")
    return images


def image_to_tensor(image_bgr: np.ndarray, input_size: tuple[int, int], interpolation: int) -> np.ndarray:
    """BGR (or grey) uint8 (H, W[, 3]) -> RGB float32 (3, h, w) in [0, 1], resized to ``input_size`` (h, w)."""
    if image_bgr.ndim == 2:
        image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    height, width = input_size
    if image_bgr.shape[:2] != (height, width):
        image_bgr = cv2.resize(image_bgr, (width, height), interpolation=interpolation)
    rgb = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)
