"""The dark square of one marker in an image: its four corners to a fraction of a pixel.

Inside a detector's box the marker is thresholded (Otsu), its outline becomes a 4-vertex
polygon, each side is refitted as a least-squares line (in undistorted pixels when the lens
distorts) and then moved onto the grey-level edge (mid-level crossings of profiles across
it); the corners are the intersections of the side lines. :func:`diagonal_intersection` gives
the exact projective image of the square's centre.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from vloc_runtime.formats import CameraModel


def signed_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def line_intersection(line_a: np.ndarray, line_b: np.ndarray) -> np.ndarray | None:
    """Intersection of two lines given as (vx, vy, x0, y0)."""
    (ax, ay, px, py), (bx, by, qx, qy) = line_a, line_b
    determinant = ax * (-by) - ay * (-bx)
    if abs(determinant) < 1e-9:
        return None
    s = ((qx - px) * (-by) - (qy - py) * (-bx)) / determinant
    return np.array([px + s * ax, py + s * ay])


def _fit_line(points: np.ndarray, distance: int) -> np.ndarray:
    """``cv2.fitLine`` through ``points`` as ``[dx, dy, x0, y0]`` (float64), ``distance`` a ``cv2.DIST_*``."""
    return cv2.fitLine(points.astype(np.float32), distance, 0, 0.01, 0.01).reshape(4).astype(np.float64)


def _side_intersections(lines: Sequence[np.ndarray]) -> np.ndarray | None:
    """(4, 2) corners of a quadrilateral from its four side lines: corner i lies on sides i - 1 and i.

    None when two neighbouring sides are parallel.
    """
    corners = []
    for index in range(4):
        point = line_intersection(lines[index - 1], lines[index])
        if point is None:
            return None
        corners.append(point)
    return np.asarray(corners)


def diagonal_intersection(corners: np.ndarray) -> np.ndarray:
    """The image of a planar square's centre: where its diagonals cross (projective, unlike the box centre)."""
    c = np.asarray(corners, dtype=np.float64)
    point = line_intersection(np.r_[c[2] - c[0], c[0]], np.r_[c[3] - c[1], c[1]])
    return c.mean(axis=0) if point is None else point


def refine_marker_quad(
    grey: np.ndarray,
    box_xyxy: Sequence[float],
    margin: float = 0.15,
    camera: CameraModel | None = None,
    sub_pixel: str = "edges",
    max_margin: float = 0.4,
) -> np.ndarray | None:
    """The 4 image corners of the dark marker square inside ``box_xyxy`` (clockwise on screen), or None.

    The order starts at an arbitrary corner: which physical corner is first is decided
    by the caller from the pose geometry. With ``camera``, the sides are fitted as straight
    lines in undistorted pixels (lens distortion bends them in the image) and the corners
    are mapped back into the distorted image.
    """
    height, width = grey.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box_xyxy)
    pad_x, pad_y = margin * (x1 - x0) + 2, margin * (y1 - y0) + 2
    left, top = max(int(math.floor(x0 - pad_x)), 0), max(int(math.floor(y0 - pad_y)), 0)
    right, bottom = min(int(math.ceil(x1 + pad_x)), width), min(int(math.ceil(y1 + pad_y)), height)
    if right - left < 8 or bottom - top < 8:
        return None
    roi = grey[top:bottom, left:right]
    _, binary = cv2.threshold(roi, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    # The outer outline of the dark border; the white data cells inside are holes, ignored.
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    box_area = max((x1 - x0) * (y1 - y0), 1.0)

    def inside_crop(candidate: np.ndarray) -> bool:
        bx, by, bw, bh = cv2.boundingRect(candidate)
        return bx > 0 and by > 0 and bx + bw < roi.shape[1] and by + bh < roi.shape[0]

    # Ground darker than the threshold joins the black border into one blob that reaches the
    # crop's edge; the marker, inside its white quiet zone, is the largest blob that does not.
    enclosed = [c for c in contours if inside_crop(c) and cv2.contourArea(c) >= 0.25 * box_area]
    contour = max(enclosed or contours, key=cv2.contourArea)
    if cv2.contourArea(contour) < 0.25 * box_area:
        return None
    # A marker cut by the image border: its outline runs along the border there, and the
    # polygon's corners on it are not the marker's corners (they lie outside the image).
    touches = contour.reshape(-1, 2) + np.array([left, top])
    if (
        touches[:, 0].min() <= 0
        or touches[:, 1].min() <= 0
        or touches[:, 0].max() >= width - 1
        or touches[:, 1].max() >= height - 1
    ):
        return None
    hull = cv2.convexHull(contour)
    perimeter = cv2.arcLength(hull, True)
    quad = None
    for fraction in (0.02, 0.04, 0.06, 0.08, 0.1):
        approx = cv2.approxPolyDP(hull, fraction * perimeter, True)
        if len(approx) == 4:
            quad = approx.reshape(4, 2).astype(np.float64)
            break
    if quad is None:
        return None
    offset = np.array([left, top], dtype=np.float64)
    contour_points = contour.reshape(-1, 2).astype(np.float64)
    distorted = camera is not None and bool(np.any(np.asarray(camera.distortion_coefficients) != 0))
    if distorted:
        contour_points = _undistort_pixels(contour_points + offset, camera) - offset
        quad = _undistort_pixels(quad + offset, camera) - offset
    quad = _fit_sides(contour_points, quad)
    if quad is None:
        return None
    if distorted:
        quad = _distort_pixels(quad + offset, camera) - offset
    if signed_area(quad) < 0:
        quad = quad[::-1].copy()
    roi_height, roi_width = roi.shape[:2]
    inside = (
        (quad[:, 0] >= 0) & (quad[:, 1] >= 0) & (quad[:, 0] <= roi_width - 1) & (quad[:, 1] <= roi_height - 1)
    )
    if not np.all(inside):
        # The fitted square leaves its crop: the box cut the marker, or this is not its outline.
        if margin < max_margin:
            return refine_marker_quad(grey, box_xyxy, max_margin, camera, sub_pixel, max_margin)
        return None
    if sub_pixel == "edges":
        edged = _refine_edges(roi.astype(np.float32), quad, camera if distorted else None, offset)
        if edged is not None:
            quad = edged
    elif sub_pixel == "corners":
        side = min(np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1))
        window = int(np.clip(side / 8, 2, 6))
        refined = cv2.cornerSubPix(
            roi,
            quad.reshape(-1, 1, 2).astype(np.float32),
            (window, window),
            (-1, -1),
            (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01),
        ).reshape(4, 2)
        # cornerSubPix can wander off on a blurred corner; keep the line-fit corner then.
        moved = np.linalg.norm(refined - quad, axis=1)
        quad = np.where((moved < 0.5 * window)[:, None], refined, quad)
    # A box that cuts into the marker (detectors are a few pixels off) puts the fitted
    # corners on the crop's edge; look again with a wider crop.
    near_edge = (
        ((quad[:, 0] < 1.5) & (left > 0)) | ((quad[:, 1] < 1.5) & (top > 0))
        | ((quad[:, 0] > roi.shape[1] - 2.5) & (right < width)) | ((quad[:, 1] > roi.shape[0] - 2.5) & (bottom < height))
    )  # fmt: skip
    if near_edge.any() and margin < max_margin:
        wider = refine_marker_quad(grey, box_xyxy, max_margin, camera, sub_pixel, max_margin)
        if wider is not None:
            return wider
    return quad + np.array([left, top], dtype=np.float64)


def _refine_edges(
    roi: np.ndarray, quad: np.ndarray, camera: CameraModel | None, offset: np.ndarray
) -> np.ndarray | None:
    """Move each side onto the image edge: the mid-level crossing of intensity profiles across it.

    The contour of a thresholded blob runs through the centres of its boundary pixels, about
    half a pixel inside the true edge, and shifts further with the threshold. Sampling the
    grey levels across each side and taking where they cross halfway between the dark border
    and the white quiet zone locates the edge to a small fraction of a pixel. Lines are fitted
    in undistorted pixels when ``camera`` is given.
    """
    starts, ends = quad, np.roll(quad, -1, axis=0)
    lengths = np.linalg.norm(ends - starts, axis=1)
    if lengths.min() < 6:
        return None
    directions = (ends - starts) / lengths[:, None]
    normals = np.column_stack([-directions[:, 1], directions[:, 0]])
    outward = np.sign(np.sum(normals * ((starts + ends) / 2 - quad.mean(axis=0)), axis=1))
    normals *= np.where(outward == 0, 1.0, outward)[:, None]
    # Stay within the black border (1/6 of the side) and the white quiet zone around it.
    reach = float(np.clip(0.12 * lengths.min(), 1.5, 4.0))
    steps = np.linspace(-reach, reach, int(round(2 * reach / 0.25)) + 1)
    along = np.linspace(0.15, 0.85, max(6, int(lengths.mean() / 2)))
    # All four sides in one remap: (4 sides, samples along, steps across).
    bases = starts[:, None, :] + along[None, :, None] * (ends - starts)[:, None, :]
    samples = bases[:, :, None, :] + steps[None, None, :, None] * normals[:, None, None, :]
    count = len(along)
    profiles = cv2.remap(
        roi, samples[..., 0].reshape(4 * count, -1).astype(np.float32), samples[..., 1].reshape(4 * count, -1).astype(np.float32),
        cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE,
    ).astype(np.float64)  # fmt: skip
    third = max(len(steps) // 3, 1)
    dark = profiles[:, :third].mean(axis=1)
    bright = profiles[:, -third:].mean(axis=1)
    level = (dark + bright) / 2
    above = profiles >= level[:, None]
    first = np.argmax(above, axis=1)
    # A clear dark-to-light step (not occluded, not glare) that starts dark.
    usable = (bright - dark >= 20) & above.any(axis=1) & (first > 0)
    rows = np.nonzero(usable)[0]
    k = first[rows]
    before, after = profiles[rows, k - 1], profiles[rows, k]
    fraction = (level[rows] - before) / np.maximum(after - before, 1e-6)
    shift = steps[k - 1] + fraction * (steps[k] - steps[k - 1])
    side_of_row = rows // count
    edge_points = bases.reshape(-1, 2)[rows] + shift[:, None] * normals[side_of_row]
    if camera is not None and len(edge_points):
        edge_points = _undistort_pixels(edge_points + offset, camera) - offset
    lines = []
    for side in range(4):
        points = edge_points[side_of_row == side]
        if len(points) < 3:
            return None
        lines.append(_fit_line(points, cv2.DIST_HUBER))
    corners = _side_intersections(lines)
    if corners is None:
        return None
    if camera is not None:
        corners = _distort_pixels(corners + offset, camera) - offset
    if np.max(np.linalg.norm(corners - quad, axis=1)) > 3.0:
        return None  # the edges disagree with the outline: keep the outline
    return corners


def _undistort_pixels(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Distorted pixel coordinates -> ideal pinhole pixel coordinates of the same camera matrix."""
    matrix = np.asarray(camera.camera_matrix, dtype=np.float64)
    undistorted = cv2.undistortPoints(
        points.reshape(-1, 1, 2), matrix, camera.distortion_coefficients, None, None, matrix,
        (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 20, 1e-6),
    )  # fmt: skip
    return undistorted.reshape(-1, 2)


def _distort_pixels(points: np.ndarray, camera: CameraModel) -> np.ndarray:
    matrix = np.asarray(camera.camera_matrix, dtype=np.float64)
    normalised = np.column_stack(
        [(points[:, 0] - matrix[0, 2]) / matrix[0, 0], (points[:, 1] - matrix[1, 2]) / matrix[1, 1]]
    )
    rays = np.column_stack([normalised, np.ones(len(points))])
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), matrix, camera.distortion_coefficients)
    return projected.reshape(-1, 2)


def _fit_sides(contour: np.ndarray, quad: np.ndarray) -> np.ndarray | None:
    """Refit each side of ``quad`` as a least-squares line through the contour points near it."""
    lines = []
    for index in range(4):
        start, end = quad[index], quad[(index + 1) % 4]
        direction = end - start
        length = float(np.linalg.norm(direction))
        if length < 3:
            return None
        direction /= length
        normal = np.array([-direction[1], direction[0]])
        relative = contour - start
        along = relative @ direction
        across = np.abs(relative @ normal)
        # Leave out the rounded ends near the corners; keep points hugging the side.
        keep = (along > 0.15 * length) & (along < 0.85 * length) & (across < max(2.0, 0.05 * length))
        if keep.sum() < 3:
            lines.append(np.r_[direction, start])
            continue
        lines.append(_fit_line(contour[keep], cv2.DIST_L2))
    corners = _side_intersections(lines)
    if corners is None:
        return None
    if np.max(np.linalg.norm(corners - quad, axis=1)) > 0.25 * np.max(
        np.linalg.norm(quad - quad.mean(axis=0), axis=1)
    ):
        return quad
    return corners
