"""Seeded procedural noise: the raw material of every ground texture."""

from __future__ import annotations

import cv2
import numpy as np


def value_noise(rng: np.random.Generator, height: int, width: int, cell_px: float) -> np.ndarray:
    """Smooth noise in [-1, 1] whose features are about ``cell_px`` pixels across."""
    cells_y = max(2, int(np.ceil(height / cell_px)) + 1)
    cells_x = max(2, int(np.ceil(width / cell_px)) + 1)
    lattice = rng.uniform(-1.0, 1.0, size=(cells_y, cells_x)).astype(np.float32)
    if cell_px <= 1.0:
        return cv2.resize(lattice, (width, height), interpolation=cv2.INTER_NEAREST)
    return cv2.resize(lattice, (width, height), interpolation=cv2.INTER_CUBIC)


def fractal_noise(
    rng: np.random.Generator,
    height: int,
    width: int,
    largest_px: float,
    smallest_px: float = 1.0,
    persistence: float = 0.6,
) -> np.ndarray:
    """Sum of octaves from ``largest_px`` down to ``smallest_px``, normalised to about [-1, 1].

    The finest octaves matter: they give ORB/SIFT corners to track at close range.
    """
    total = np.zeros((height, width), np.float32)
    amplitude, weight, cell = 1.0, 0.0, float(largest_px)
    while cell >= smallest_px * 0.999:
        total += amplitude * value_noise(rng, height, width, cell)
        weight += amplitude
        amplitude *= persistence
        cell /= 2.0
    return total / max(weight, 1e-6)
