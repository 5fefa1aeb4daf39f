"""Image folders as the runtime commands read them: sorted file names, known suffixes, a progress bar."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np

from vloc_runtime.subcommands import CommandError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

Item = TypeVar("Item")


def list_images(directory: Path, pattern: str = "*", error: type[Exception] = CommandError) -> list[Path]:
    """Image files in ``directory`` matching the glob ``pattern``, sorted by name; ``error`` if there are none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise error(f"{directory}: image folder not found")
    images = sorted(p for p in directory.glob(pattern) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        matching = f" matching {pattern!r}" if pattern != "*" else ""
        raise error(f"{directory}: no images{matching} ({', '.join(IMAGE_SUFFIXES)})")
    return images


def progress(items: Sequence[Item], description: str, minimum: int = 20) -> Iterable[Item]:
    """A transient progress bar on stderr (stdout may carry results) when rich is installed and it is worth it."""
    if len(items) < minimum or not sys.stderr.isatty():
        return items
    try:  # rich is not a runtime dependency
        from rich.console import Console
        from rich.progress import track
    except ImportError:
        return items
    return track(items, description=description, transient=True, console=Console(stderr=True))


def image_to_tensor(image_bgr: np.ndarray, input_size: tuple[int, int], interpolation: int) -> np.ndarray:
    """BGR (or grey) uint8 (H, W[, 3]) -> RGB float32 (3, h, w) in [0, 1], resized to ``input_size`` (h, w)."""
    if image_bgr.ndim == 2:
        image_bgr = cv2.cvtColor(image_bgr, cv2.COLOR_GRAY2BGR)
    height, width = input_size
    if image_bgr.shape[:2] != (height, width):
        image_bgr = cv2.resize(image_bgr, (width, height), interpolation=interpolation)
    rgb = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)
