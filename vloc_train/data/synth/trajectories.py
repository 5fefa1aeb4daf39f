"""Flight paths: the seed-000 scenes (loop 24 m, figure-8 42.5 m, S-shape 22 m) and survey flights.

A path is sampled by arc length at a fixed spacing (0.125 m for the learning pass by
default); the camera heading follows the path tangent; timestamps are distance / speed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from vloc_runtime.formats import Trajectory

from vloc_train.data.synth.camera import camera_pose

SCENE_LENGTHS_M: dict[str, float] = {"loop": 24.0, "figure8": 42.5, "s_shape": 22.0}
DEFAULT_SPEED_M_S = 0.5
LEARNING_SPACING_M = 0.125
LOCALIZATION_SPACING_M = 0.5


@dataclass(frozen=True)
class PathSamples:
    """Samples along a flat path: positions (N, 2), headings (N,) in degrees, arc lengths (N,)."""

    positions: np.ndarray
    headings_deg: np.ndarray
    distances_m: np.ndarray

    def trajectory(self, altitude_m: float, tilt_deg: float = 90.0, speed_m_s: float = DEFAULT_SPEED_M_S,
                   lateral_offsets_m: np.ndarray | None = None) -> Trajectory:
        """Camera-to-world poses at ``altitude_m``; ``lateral_offsets_m`` shifts each sample to the left."""
        poses = []
        for index, ((x, y), heading) in enumerate(zip(self.positions, self.headings_deg)):
            if lateral_offsets_m is not None:
                left = np.radians(heading + 90.0)
                x, y = x + lateral_offsets_m[index] * math.cos(left), y + lateral_offsets_m[index] * math.sin(left)
            poses.append(camera_pose((x, y, altitude_m), float(heading), tilt_deg))
        return Trajectory.from_matrices(self.distances_m / speed_m_s, np.stack(poses))


def _sample(curve: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]], length_m: float,
            spacing_m: float, start_m: float = 0.0, closed: bool = True) -> PathSamples:
    if spacing_m <= 0:
        raise ValueError(f"frame spacing must be positive, got {spacing_m}")
    distances = np.arange(start_m, length_m - (1e-9 if closed else -1e-9), spacing_m)
    x, y, heading = curve(distances)
    return PathSamples(np.column_stack([x, y]), np.degrees(heading) % 360.0, distances)


def loop(centre: tuple[float, float], length_m: float = 24.0, spacing_m: float = LEARNING_SPACING_M,
         start_m: float = 0.0) -> PathSamples:
    """A counter-clockwise circle of circumference ``length_m``, starting south of the centre heading east."""
    radius = length_m / (2 * math.pi)

    def curve(s: np.ndarray):
        angle = -math.pi / 2 + s / radius
        return centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), angle + math.pi / 2

    return _sample(curve, length_m, spacing_m, start_m)


def figure8(centre: tuple[float, float], length_m: float = 42.5, spacing_m: float = LEARNING_SPACING_M,
            start_m: float = 0.0) -> PathSamples:
    """Two tangent circles through ``centre``: west one counter-clockwise, then east one clockwise."""
    radius = length_m / (4 * math.pi)
    half = length_m / 2

    def curve(s: np.ndarray):
        first = s < half
        angle_west = s / radius  # from the west circle's east point, heading north
        angle_east = math.pi - (s - half) / radius  # from the east circle's west point, heading north
        x = np.where(first, centre[0] - radius + radius * np.cos(angle_west), centre[0] + radius + radius * np.cos(angle_east))
        y = np.where(first, centre[1] + radius * np.sin(angle_west), centre[1] + radius * np.sin(angle_east))
        heading = np.where(first, angle_west + math.pi / 2, angle_east - math.pi / 2)
        return x, y, heading

    return _sample(curve, length_m, spacing_m, start_m)


def s_shape(start: tuple[float, float], length_m: float = 22.0, spacing_m: float = LEARNING_SPACING_M,
            start_m: float = 0.0) -> PathSamples:
    """Two half circles (no loop): east then turning left to west, then turning right back to east."""
    radius = length_m / (2 * math.pi)
    half = length_m / 2

    def curve(s: np.ndarray):
        first = s < half
        a1 = -math.pi / 2 + s / radius  # around (start.x, start.y + r), counter-clockwise
        a2 = -math.pi / 2 - (s - half) / radius  # around (start.x, start.y + 3r), clockwise
        x = np.where(first, start[0] + radius * np.cos(a1), start[0] + radius * np.cos(a2))
        y = np.where(first, start[1] + radius + radius * np.sin(a1), start[1] + 3 * radius + radius * np.sin(a2))
        heading = np.where(first, a1 + math.pi / 2, a2 - math.pi / 2)
        return x, y, heading

    return _sample(curve, length_m, spacing_m, start_m, closed=False)


def survey(rng: np.random.Generator, bounds: tuple[float, float, float, float], line_spacing_m: float = 6.0,
           spacing_m: float = LEARNING_SPACING_M, max_length_m: float = 400.0) -> PathSamples:
    """A seeded lawn-mower survey over a random rectangle inside ``bounds`` (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = bounds
    width = rng.uniform(0.4, 0.8) * (x1 - x0)
    height = rng.uniform(0.4, 0.8) * (y1 - y0)
    left = rng.uniform(x0, x1 - width)
    bottom = rng.uniform(y0, y1 - height)
    waypoints = []
    lines = max(2, int(height / line_spacing_m) + 1)
    for k in range(lines):
        y = bottom + k * height / (lines - 1)
        xs = (left, left + width) if k % 2 == 0 else (left + width, left)
        waypoints += [(xs[0], y), (xs[1], y)]
    points = np.asarray(waypoints)
    segments = np.diff(points, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    total = min(float(cumulative[-1]), max_length_m)
    distances = np.arange(0.0, total + 1e-9, spacing_m)
    index = np.clip(np.searchsorted(cumulative, distances, side="right") - 1, 0, len(segments) - 1)
    t = (distances - cumulative[index]) / np.maximum(lengths[index], 1e-9)
    positions = points[index] + segments[index] * t[:, None]
    headings = np.degrees(np.arctan2(segments[index, 1], segments[index, 0])) % 360.0
    return PathSamples(positions, headings, distances)


def scene(name: str, anchor: tuple[float, float], spacing_m: float, start_m: float = 0.0) -> PathSamples:
    """One of the seed-000 scenes by name ('loop', 'figure8', 's_shape') at its default length."""
    makers = {"loop": loop, "figure8": figure8, "s_shape": s_shape}
    if name not in makers:
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(makers)}")
    return makers[name](anchor, SCENE_LENGTHS_M[name], spacing_m, start_m)
