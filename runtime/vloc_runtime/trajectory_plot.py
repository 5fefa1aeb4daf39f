"""Top view (x east, y north) of trajectories and loop events, drawn with OpenCV (the runtime has no matplotlib).

Equal scale on both axes, a metre grid with labelled lines, one colour per path with a legend,
loop queries marked where they happened (filled green dot: accepted loop, with a line to the
matched keyframe; grey ring: query without an accepted loop).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vloc_runtime.formats import atomic_write_bytes

# BGR colours for the usual paths; others cycle through the rest.
PATH_COLOURS = {"truth": (60, 60, 60), "vo": (40, 40, 220), "corrected": (200, 120, 20), "map": (200, 200, 200)}
_OTHER_COLOURS = ((30, 150, 30), (160, 40, 160), (20, 140, 200), (120, 80, 40))
_ACCEPTED = (40, 170, 40)
_QUERIED = (150, 150, 150)


@dataclass(frozen=True)
class LoopMark:
    """Where a query happened (the estimate at that moment) and, if accepted, the matched keyframe's position."""

    position: tuple[float, float]
    accepted: bool
    keyframe_position: tuple[float, float] | None = None


def _grid_step(span_m: float) -> float:
    """A 1-2-5 step giving about 5-10 grid lines over the span."""
    raw = max(span_m, 1e-6) / 8
    magnitude = 10 ** math.floor(math.log10(raw))
    for factor in (1, 2, 5, 10):
        if raw <= factor * magnitude:
            return factor * magnitude
    return 10 * magnitude


def draw_top_view(
    paths: Mapping[str, np.ndarray],
    loops: Sequence[LoopMark] = (),
    title: str = "",
    size_px: int = 900,
    margin_px: int = 60,
) -> np.ndarray:
    """BGR image of the (N, >=2) x/y ``paths`` (drawn in order, later on top) and the ``loops``."""
    points = [np.asarray(p, dtype=np.float64)[:, :2] for p in paths.values() if len(p)]
    points += [np.array([m.position]) for m in loops]
    points += [np.array([m.keyframe_position]) for m in loops if m.keyframe_position is not None]
    everything = np.concatenate(points) if points else np.zeros((1, 2))
    everything = everything[np.all(np.isfinite(everything), axis=1)]
    if not len(everything):
        everything = np.zeros((1, 2))
    low, high = everything.min(axis=0), everything.max(axis=0)
    span = float(max(high - low)) or 1.0
    low, high = (low + high) / 2 - span * 0.55, (low + high) / 2 + span * 0.55
    scale = (size_px - 2 * margin_px) / (span * 1.1)
    image = np.full((size_px, size_px, 3), 255, np.uint8)

    def pixel(xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = margin_px + (xy[:, 0] - low[0]) * scale
        v = size_px - margin_px - (xy[:, 1] - low[1]) * scale
        return np.round(np.column_stack([u, v])).astype(np.int32)

    step = _grid_step(span * 1.1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for axis in (0, 1):
        value = math.ceil(low[axis] / step) * step
        while value <= high[axis]:
            a = np.array([value, low[1]]) if axis == 0 else np.array([low[0], value])
            b = np.array([value, high[1]]) if axis == 0 else np.array([high[0], value])
            pa, pb = pixel(a)[0], pixel(b)[0]
            cv2.line(image, tuple(int(c) for c in pa), tuple(int(c) for c in pb), (230, 230, 230), 1, cv2.LINE_AA)
            label = f"{value:g}"
            anchor = (int(pa[0]) - 12, size_px - margin_px + 20) if axis == 0 else (6, int(pa[1]) + 4)
            cv2.putText(image, label, anchor, font, 0.4, (110, 110, 110), 1, cv2.LINE_AA)
            value += step
    cv2.putText(image, "x [m] east", (size_px // 2 - 40, size_px - 12), font, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
    cv2.putText(image, "y [m] north", (6, margin_px - 12), font, 0.45, (90, 90, 90), 1, cv2.LINE_AA)

    for mark in loops:
        if mark.accepted and mark.keyframe_position is not None and np.all(np.isfinite(mark.position)):
            a, b = pixel(mark.position)[0], pixel(mark.keyframe_position)[0]
            cv2.line(image, tuple(int(c) for c in a), tuple(int(c) for c in b), (150, 210, 150), 1, cv2.LINE_AA)
    legend = []
    for index, (name, path) in enumerate(paths.items()):
        colour = PATH_COLOURS.get(name, _OTHER_COLOURS[index % len(_OTHER_COLOURS)])
        xy = np.asarray(path, dtype=np.float64)[:, :2]
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy):
            # The truth is drawn wider so a corrected path lying on it leaves it visible.
            width = 5 if name == "truth" else 2
            cv2.polylines(image, [pixel(xy).reshape(-1, 1, 2)], False, colour, width, cv2.LINE_AA)
            cv2.circle(image, tuple(int(c) for c in pixel(xy[0])[0]), 5, colour, 1, cv2.LINE_AA)
        legend.append((name, colour))
    for mark in loops:
        if not np.all(np.isfinite(mark.position)):
            continue
        centre = tuple(int(c) for c in pixel(mark.position)[0])
        if mark.accepted:
            cv2.circle(image, centre, 4, _ACCEPTED, -1, cv2.LINE_AA)
        else:
            cv2.circle(image, centre, 4, _QUERIED, 1, cv2.LINE_AA)
    if loops:
        legend += [("accepted loop", _ACCEPTED), ("query, no loop", _QUERIED)]
    top = 44
    if legend:
        cv2.rectangle(image, (size_px - 200, top - 16), (size_px - 8, top + 18 * len(legend) - 8), (255, 255, 255), -1)
        cv2.rectangle(image, (size_px - 200, top - 16), (size_px - 8, top + 18 * len(legend) - 8), (200, 200, 200), 1)
    for row, (name, colour) in enumerate(legend):
        y = top + 18 * row
        cv2.line(image, (size_px - 190, y - 4), (size_px - 165, y - 4), colour, 3, cv2.LINE_AA)
        cv2.putText(image, name, (size_px - 158, y), font, 0.45, (40, 40, 40), 1, cv2.LINE_AA)
    if title:
        # Shrink a long title (e.g. two folder paths) to the image width.
        font_scale = 0.5
        while font_scale > 0.3 and cv2.getTextSize(title, font, font_scale, 1)[0][0] > size_px - 20:
            font_scale -= 0.02
        cv2.putText(image, title, (10, 20), font, font_scale, (20, 20, 20), 1, cv2.LINE_AA)
    return image


def write_top_view(path: str | os.PathLike, paths: Mapping[str, np.ndarray], loops: Sequence[LoopMark] = (),
                   title: str = "", size_px: int = 900) -> None:
    """Draw :func:`draw_top_view` and write it as a PNG, atomically."""
    ok, encoded = cv2.imencode(".png", draw_top_view(paths, loops, title, size_px))
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the PNG")
    atomic_write_bytes(path, encoded.tobytes())
