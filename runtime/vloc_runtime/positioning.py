"""Camera position in the world from markers seen in one image (seed 002's PnP stage).

Each detected marker (class id = marker id in ``markers.csv``) gives image keypoints
that are matched to its known world keypoints, and ``cv2.solvePnP`` turns the 2D-3D
correspondences into the camera pose; the camera centre is C = -R^T t.

Keypoint sources (``keypoints=``):

- ``box-centre``: one point per marker, the box centre matched to the marker centre, as
  the paper does. Needs 4 markers, and is biased under oblique views: the box centre is
  not the image of the marker centre.
- ``refined`` (default): inside each box (+15 % margin, +40 % when the box cuts the marker)
  the marker's dark square is found (Otsu threshold, largest outer contour, 4-vertex
  polygon of its hull), then each side is moved onto the image edge: grey-level profiles
  across it give the mid-level crossing to a fraction of a pixel, a line is fitted to them
  in undistorted pixels, and the corners are the line intersections mapped back through
  the distortion. Its 4 corners and the diagonal intersection (the exact projective image
  of the centre) give 5 points per marker. With the markers' printed bits (``patterns``)
  the data cells are read through the fitted square: a clear match gives the corner order
  and the marker's id (a detector that confuses two markers is corrected; its class stays
  where the bits are illegible). Otherwise each marker's corner labelling (one of 4 cyclic
  shifts) comes from the geometry: a first pose from the marker centres (4+ markers) or,
  with 2-3 markers, each of the 4 labellings of the largest marker, whose own pose
  predicts the others'.
- ``label-corners``: the 4 corners + centre given with the observation (ground-truth
  labels or a keypoint head), in the documented order; isolates geometry.

Flag choice: coplanar world points -> IPPE (both of its solutions are ranked, and the one
with the camera above the ground and in front of the markers wins); otherwise SQPNP; then
Levenberg-Marquardt refinement (``solvePnPRefineLM``). With 5 or more markers RANSAC
(AP3P minimal samples) first rejects outlier markers (a wrong class id puts a marker at
the wrong place); from 3 markers on, a leave-one-out check drops a marker that disagrees
with all the others (an occluder fused with its border).

Degenerate frames get a status and no pose; the caller goes on with the next frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import CameraModel, FormatError, Marker
from vloc_runtime.geometry import rotation_to_quaternion

# Levenberg-Marquardt stops after 20 steps or when the update is tiny (OpenCV's default, explicit).
_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 1e-10)

KEYPOINT_MODES = ("box-centre", "refined", "label-corners")

STATUS_OK = "ok"
STATUS_NO_MARKERS = "no_markers"
STATUS_UNKNOWN_MARKER = "unknown_marker"
STATUS_TOO_FEW_POINTS = "too_few_points"
STATUS_COLLINEAR = "collinear"
STATUS_AMBIGUOUS = "ambiguous_orientation"
STATUS_PNP_FAILED = "pnp_failed"
STATUS_BEHIND_GROUND = "behind_ground"
STATUS_INCONSISTENT = "inconsistent"
STATUSES = (
    STATUS_OK,
    STATUS_NO_MARKERS,
    STATUS_UNKNOWN_MARKER,
    STATUS_TOO_FEW_POINTS,
    STATUS_COLLINEAR,
    STATUS_AMBIGUOUS,
    STATUS_PNP_FAILED,
    STATUS_BEHIND_GROUND,
    STATUS_INCONSISTENT,
)


@dataclass(frozen=True)
class MarkerObservation:
    """One marker in one image: its id, its box in pixels and, when known, its 5 keypoints (4 corners, centre)."""

    marker_id: int
    box_xyxy: np.ndarray
    score: float = 1.0
    keypoints: np.ndarray | None = None  # (5, 2) pixels, documented corner order, then the centre
    detected_id: int | None = None  # the detector's class when the printed pattern showed another id


@dataclass
class PoseEstimate:
    """The result for one frame. ``position`` is the camera centre in the world frame (metres)."""

    status: str
    position: np.ndarray | None = None
    quaternion: np.ndarray | None = None  # camera-to-world rotation, x y z w
    rvec: np.ndarray | None = None
    tvec: np.ndarray | None = None
    markers_used: list[int] = field(default_factory=list)
    num_points: int = 0
    num_inliers: int = 0
    reprojection_error_px: float = math.nan
    method: str = ""
    message: str = ""
    unknown_marker_ids: list[int] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.status == STATUS_OK


def camera_centre(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """C = -R^T t for OpenCV's world-to-camera (rvec, tvec)."""
    rotation, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return -rotation.T @ np.asarray(tvec, dtype=np.float64).reshape(3)


def _spread(points: np.ndarray) -> np.ndarray:
    """Singular values of the centred points: how far they extend along their principal axes."""
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred, compute_uv=False)


def are_collinear(points: np.ndarray, tolerance: float = 1e-3) -> bool:
    """True when the points lie (nearly) on one line: the second principal extent is tiny next to the first."""
    values = _spread(np.asarray(points, dtype=np.float64))
    return values.size < 2 or values[0] <= 0 or values[1] <= tolerance * values[0]


def are_coplanar(points: np.ndarray, tolerance: float = 1e-6) -> bool:
    values = _spread(np.asarray(points, dtype=np.float64))
    return values.size < 3 or values[2] <= tolerance * max(values[0], 1e-12)


def _signed_area(polygon: np.ndarray) -> float:
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _line_intersection(line_a: np.ndarray, line_b: np.ndarray) -> np.ndarray | None:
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
        point = _line_intersection(lines[index - 1], lines[index])
        if point is None:
            return None
        corners.append(point)
    return np.asarray(corners)


def diagonal_intersection(corners: np.ndarray) -> np.ndarray:
    """The image of a planar square's centre: where its diagonals cross (projective, unlike the box centre)."""
    c = np.asarray(corners, dtype=np.float64)
    point = _line_intersection(np.r_[c[2] - c[0], c[0]], np.r_[c[3] - c[1], c[1]])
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
    if _signed_area(quad) < 0:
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


def read_marker_patterns(path: str | Path) -> dict[int, np.ndarray]:
    """Marker id -> (N, N) data bits (1 = white) from a JSON file ``{"patterns": {"<id>": [[...], ...]}}``.

    Row 0 is the marker's top edge, the one from its first corner to its second (the
    documented corner order); the black border around the data cells is implied.
    """
    import json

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


@dataclass(frozen=True)
class _MarkerPoints:
    marker: Marker
    centre: np.ndarray  # (2,)
    corners: np.ndarray | None  # (4, 2) clockwise on screen, first corner unknown (refined) or known (labels)
    corners_ordered: bool


class MarkerPositioner:
    """Markers in, camera pose out. Thread-compatible: keeps no per-frame state."""

    def __init__(
        self,
        camera: CameraModel,
        markers: dict[int, Marker],
        keypoints: str = "refined",
        ransac_min_markers: int = 5,
        ransac_threshold_px: float = 6.0,
        min_points: int = 4,
        outlier_marker_px: float = 3.0,
        max_reprojection_px: float = 3.0,
        patterns: dict[int, np.ndarray] | None = None,
        identify_markers: bool = True,
    ):
        if keypoints not in KEYPOINT_MODES:
            raise ValueError(f"keypoints {keypoints!r}: expected one of {', '.join(KEYPOINT_MODES)}")
        self.camera = camera
        self.markers = markers
        self.keypoints = keypoints
        self.ransac_min_markers = ransac_min_markers
        self.ransac_threshold_px = ransac_threshold_px
        self.min_points = max(4, min_points)
        self.outlier_marker_px = outlier_marker_px
        self.max_reprojection_px = max_reprojection_px
        # Printed data bits per marker id: read from the image, they fix each marker's corner
        # order, so a single marker is enough for a pose.
        self.patterns = patterns or {}
        # With patterns, a detection's marker id is read from its bits where they are legible:
        # a detector that confuses two markers then costs nothing (its class is kept otherwise).
        self.identify_markers = identify_markers
        self._matrix = np.asarray(camera.camera_matrix, dtype=np.float64)
        self._distortion = np.asarray(camera.distortion_coefficients, dtype=np.float64).reshape(-1, 1)

    # ---- keypoints -------------------------------------------------------------------

    def _identify(
        self, observation: MarkerObservation, grey: np.ndarray
    ) -> tuple[MarkerObservation, tuple[np.ndarray | None, int | None]]:
        """The detection's refined square and corner shift, and the observation under the id its printed bits show."""
        quad = refine_marker_quad(grey, np.asarray(observation.box_xyxy, dtype=np.float64), camera=self.camera)
        if quad is None:
            return observation, (None, None)
        decoded = decode_marker(grey, quad, self.patterns)
        if decoded is None or decoded[0] not in self.markers:
            return observation, (quad, None)
        if decoded[0] != observation.marker_id:
            observation = replace(observation, marker_id=decoded[0], detected_id=observation.marker_id)
        return observation, (quad, decoded[1])

    def _marker_points(
        self,
        observation: MarkerObservation,
        grey: np.ndarray | None,
        square: tuple[np.ndarray | None, int | None] | None = None,
    ) -> _MarkerPoints:
        """``square``: the refined square and corner shift :meth:`_identify` found (None: not looked for yet)."""
        marker = self.markers[observation.marker_id]
        box = np.asarray(observation.box_xyxy, dtype=np.float64)
        box_centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
        if self.keypoints == "label-corners":
            if observation.keypoints is None:
                raise ValueError(
                    "keypoints='label-corners' needs observations with keypoints (ground-truth labels)"
                )
            keypoints = np.asarray(observation.keypoints, dtype=np.float64).reshape(5, 2)
            return _MarkerPoints(marker, keypoints[4], keypoints[:4], True)
        if self.keypoints == "refined" and grey is not None:
            quad, shift = square if square is not None else (refine_marker_quad(grey, box, camera=self.camera), None)
            if quad is not None:
                if shift is None:
                    bits = self.patterns.get(marker.id)
                    shift = decode_corner_shift(grey, quad, bits) if bits is not None else None
                if shift is not None:
                    return _MarkerPoints(
                        marker, diagonal_intersection(quad), np.roll(quad, -shift, axis=0), True
                    )
                return _MarkerPoints(marker, diagonal_intersection(quad), quad, False)
        return _MarkerPoints(marker, box_centre, None, False)

    # ---- PnP ---------------------------------------------------------------------

    def _solve(
        self, object_points: np.ndarray, image_points: np.ndarray, refine: bool = True
    ) -> tuple[np.ndarray, np.ndarray, str] | None:
        """Best pose for the points (camera above ground, points in front), LM-refined; None when none qualifies.

        ``refine=False`` skips Levenberg-Marquardt: enough to rank hypotheses (corner labellings,
        leave-one-out), and several times cheaper.
        """
        planar = are_coplanar(object_points)
        flag_name = "SOLVEPNP_IPPE" if planar else "SOLVEPNP_SQPNP"
        flag = getattr(cv2, flag_name)
        try:
            count, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                object_points, image_points, self._matrix, self._distortion, flags=flag
            )
        except cv2.error:
            return None
        candidates = []
        for rvec, tvec in zip(rvecs[:count], tvecs[:count]):
            rvec, tvec = rvec.reshape(3, 1).astype(np.float64), tvec.reshape(3, 1).astype(np.float64)
            error = self._reprojection_rms(object_points, image_points, rvec, tvec)
            candidates.append((not self._physically_valid(object_points, rvec, tvec), error, rvec, tvec))
        if not candidates:
            return None
        # IPPE's two solutions differ by a flip; rank them first, then polish only the winner.
        candidates.sort(key=lambda item: (item[0], item[1]))
        _, _, rvec, tvec = candidates[0]
        if refine:
            rvec, tvec = cv2.solvePnPRefineLM(
                object_points, image_points, self._matrix, self._distortion, rvec, tvec, _LM_CRITERIA
            )
        return rvec.reshape(3), tvec.reshape(3), f"{flag_name}+LM" if refine else flag_name

    def _physically_valid(self, object_points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> bool:
        rotation, _ = cv2.Rodrigues(rvec)
        depths = (object_points @ rotation.T + tvec.reshape(1, 3))[:, 2]
        centre = camera_centre(rvec, tvec)
        ground = float(np.min(object_points[:, 2]))
        return bool(np.all(depths > 0) and centre[2] > ground)

    def _reprojection_rms(
        self, object_points: np.ndarray, image_points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray
    ) -> float:
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, self._matrix, self._distortion)
        residual = projected.reshape(-1, 2) - image_points.reshape(-1, 2)
        return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))

    def _project(self, points: np.ndarray, rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        projected, _ = cv2.projectPoints(
            points.astype(np.float64), rvec, tvec, self._matrix, self._distortion
        )
        return projected.reshape(-1, 2)

    @staticmethod
    def _correspondences(
        points: Sequence[_MarkerPoints], shifts: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        world, image = [], []
        for marker_points, shift in zip(points, shifts):
            world.append(marker_points.marker.center.reshape(1, 3))
            image.append(marker_points.centre.reshape(1, 2))
            if marker_points.corners is not None:
                world.append(marker_points.marker.corners_world())
                image.append(np.roll(marker_points.corners, -shift, axis=0))
        return np.vstack(world).astype(np.float64), np.vstack(image).astype(np.float64)

    def _choose_corner_shifts(self, points: list[_MarkerPoints]) -> list[int] | None:
        """Which detected corner is the marker's first (top-left) corner, for each marker with unordered corners."""
        unordered = [i for i, p in enumerate(points) if p.corners is not None and not p.corners_ordered]
        shifts = [0] * len(points)
        if not unordered:
            return shifts
        if len(points) >= 4:
            centres_world = np.array([p.marker.center for p in points])
            centres_image = np.array([p.centre for p in points])
            if not are_collinear(centres_world):
                first = self._solve(centres_world, centres_image, refine=False)
                if first is not None:
                    rvec, tvec, _ = first
                    for index in unordered:
                        predicted = self._project(points[index].marker.corners_world(), rvec, tvec)
                        costs = [
                            np.sum((np.roll(points[index].corners, -s, axis=0) - predicted) ** 2)
                            for s in range(4)
                        ]
                        shifts[index] = int(np.argmin(costs))
                    return shifts
        if len(unordered) == len(points) == 1:
            return None  # one symmetric square: four equally good poses
        # Hypothesise the labelling of the largest marker (4 choices); its pose alone predicts
        # the others' corners, which fixes their labelling; keep the hypothesis that fits best.
        # 4 solves instead of 4^k for k markers.
        anchor = max(unordered, key=lambda i: abs(_signed_area(points[i].corners)))
        best, best_error = None, math.inf
        for anchor_shift in range(4):
            anchor_image = np.roll(points[anchor].corners, -anchor_shift, axis=0)
            first = self._solve(points[anchor].marker.corners_world(), anchor_image, refine=False)
            if first is None:
                continue
            trial = list(shifts)
            trial[anchor] = anchor_shift
            for index in unordered:
                if index == anchor:
                    continue
                predicted = self._project(points[index].marker.corners_world(), first[0], first[1])
                costs = [
                    np.sum((np.roll(points[index].corners, -s, axis=0) - predicted) ** 2) for s in range(4)
                ]
                trial[index] = int(np.argmin(costs))
            world, image = self._correspondences(points, trial)
            solved = self._solve(world, image, refine=False)
            if solved is None or not self._physically_valid(world, *(v.reshape(3, 1) for v in solved[:2])):
                continue
            error = self._reprojection_rms(world, image, solved[0], solved[1])
            if error < best_error:
                best, best_error = trial, error
        return best

    # ---- the frame -------------------------------------------------------------------

    def estimate(
        self, observations: Sequence[MarkerObservation], image_bgr: np.ndarray | None = None
    ) -> PoseEstimate:
        """Pose from one frame's marker observations (``image_bgr`` is needed for ``refined`` keypoints)."""
        if not observations:
            return PoseEstimate(STATUS_NO_MARKERS, message="no markers detected")
        grey = None
        if image_bgr is not None and self.keypoints == "refined":
            grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
        # Each observation with its refined square and shift when the ids are read from the bits
        # (the square is then found once per detection), else with None.
        if grey is not None and self.patterns and self.identify_markers:
            candidates = [self._identify(observation, grey) for observation in observations]
        else:
            candidates = [(observation, None) for observation in observations]
        unknown = sorted({o.marker_id for o, _ in candidates if o.marker_id not in self.markers})
        # One observation per marker id: a duplicate id is a false detection, keep the most confident.
        by_id: dict[int, tuple[MarkerObservation, tuple[np.ndarray | None, int | None] | None]] = {}
        for observation, square in candidates:
            if observation.marker_id in self.markers:
                kept = by_id.get(observation.marker_id)
                if kept is None or observation.score > kept[0].score:
                    by_id[observation.marker_id] = (observation, square)
        note = f"marker id(s) {unknown} not in markers.csv; ignored" if unknown else ""
        if not by_id:
            return PoseEstimate(STATUS_UNKNOWN_MARKER, message=note, unknown_marker_ids=unknown)
        points = [self._marker_points(by_id[i][0], grey, by_id[i][1]) for i in sorted(by_id)]
        used = [p.marker.id for p in points]
        relabelled = [f"{by_id[i][0].detected_id}->{i}" for i in sorted(by_id) if by_id[i][0].detected_id is not None]
        if relabelled:
            note = "; ".join(t for t in (note, f"marker id read from its pattern: {', '.join(relabelled)}") if t)

        def degenerate(status: str, message: str) -> PoseEstimate:
            text = "; ".join(t for t in (message, note) if t)
            return PoseEstimate(status, markers_used=used, message=text, unknown_marker_ids=unknown)

        shifts = self._choose_corner_shifts(points)
        if shifts is None:
            if len(points) == 1:
                return degenerate(
                    STATUS_AMBIGUOUS, "one marker without orientation: its 4 rotations fit equally well"
                )
            return degenerate(STATUS_PNP_FAILED, "no corner labelling gave a valid pose")
        world, image = self._correspondences(points, shifts)
        if len(world) < self.min_points:
            return degenerate(STATUS_TOO_FEW_POINTS, f"{len(world)} usable point(s), need {self.min_points}")
        if are_collinear(world):
            return degenerate(STATUS_COLLINEAR, f"the {len(points)} markers' points lie on one line")

        inlier_mask = np.ones(len(world), dtype=bool)
        method_prefix = ""
        if len(points) >= self.ransac_min_markers:
            inlier_mask, used = self._ransac_markers(points, shifts, world, image)
            method_prefix = "RANSAC+"
            if inlier_mask is None:
                return degenerate(STATUS_PNP_FAILED, "RANSAC found no consistent marker set")
        world_in, image_in = world[inlier_mask], image[inlier_mask]
        if len(world_in) < self.min_points or are_collinear(world_in):
            return degenerate(STATUS_TOO_FEW_POINTS, "too few consistent points after RANSAC")
        solved = self._solve(world_in, image_in)
        if solved is None:
            return degenerate(STATUS_PNP_FAILED, "solvePnP found no solution")
        # A marker whose keypoints disagree with the others (an occluder fused with its border,
        # a misread box) is dropped and the pose solved again, also below the RANSAC count:
        # each marker is checked against the pose of all the others (leave one out).
        owners = np.concatenate([np.full(1 + (0 if p.corners is None else 4), p.marker.id) for p in points])
        for _ in range(2):
            kept_ids = sorted(set(owners[inlier_mask].tolist()))
            # Markers that agree to within a pixel need no check (and it costs a solve per marker).
            if (
                len(kept_ids) < 3
                or self._reprojection_rms(world[inlier_mask], image[inlier_mask], *solved[:2]) <= 1.0
            ):
                break
            worst, worst_residual = None, 0.0
            for marker_id in kept_ids:
                others = inlier_mask & (owners != marker_id)
                if others.sum() < self.min_points or are_collinear(world[others]):
                    continue
                pose = self._solve(world[others], image[others])
                if pose is None:
                    continue
                held_out = inlier_mask & (owners == marker_id)
                residual = self._reprojection_rms(world[held_out], image[held_out], pose[0], pose[1])
                remaining = self._reprojection_rms(world[others], image[others], pose[0], pose[1])
                # Drop only a marker that stands out against a set that agrees well without it.
                if (
                    residual > max(self.outlier_marker_px, 4.0 * remaining)
                    and remaining <= 0.5 * self.outlier_marker_px
                ):
                    if residual > worst_residual:
                        worst, worst_residual = marker_id, residual
            if worst is None:
                break
            final = self._solve(
                world[inlier_mask & (owners != worst)], image[inlier_mask & (owners != worst)]
            )
            if final is None:
                break
            inlier_mask = inlier_mask & (owners != worst)
            solved = final
            used = [i for i in used if i != worst]
            method_prefix += "drop+"
        world_in, image_in = world[inlier_mask], image[inlier_mask]
        rvec, tvec, method = solved
        error = self._reprojection_rms(world_in, image_in, rvec, tvec)
        position = camera_centre(rvec, tvec)
        rotation, _ = cv2.Rodrigues(rvec.reshape(3, 1))
        estimate = PoseEstimate(
            STATUS_OK,
            position=position,
            quaternion=rotation_to_quaternion(rotation.T),
            rvec=rvec,
            tvec=tvec,
            markers_used=used,
            num_points=len(world),
            num_inliers=int(inlier_mask.sum()),
            reprojection_error_px=error,
            method=method_prefix + method,
            message=note,
            unknown_marker_ids=unknown,
        )
        if error > self.max_reprojection_px:
            estimate.status = STATUS_INCONSISTENT
            estimate.message = "; ".join(
                t
                for t in (
                    f"reprojection RMS {error:.2f} px > {self.max_reprojection_px} px: keypoints disagree",
                    note,
                )
                if t
            )
        if not self._physically_valid(world_in, rvec.reshape(3, 1), tvec.reshape(3, 1)):
            estimate.status = STATUS_BEHIND_GROUND
            estimate.message = "; ".join(
                t for t in ("pose puts the camera below the ground or the markers behind it", note) if t
            )
        return estimate

    def _ransac_markers(
        self, points: list[_MarkerPoints], shifts: list[int], world: np.ndarray, image: np.ndarray
    ) -> tuple[np.ndarray | None, list[int]]:
        """Inlier mask over points and the ids of the markers kept; a marker stays only if its centre is an inlier."""
        ok, _, _, inliers = cv2.solvePnPRansac(
            world,
            image,
            self._matrix,
            self._distortion,
            iterationsCount=200,
            reprojectionError=self.ransac_threshold_px,
            confidence=0.999,
            # 4-point minimal samples (AP3P + a check point): EPnP's 5-point samples of a few
            # coplanar, slightly biased box centres often yield no model at all.
            flags=cv2.SOLVEPNP_AP3P,
        )
        if not ok or inliers is None:
            return None, []
        point_inlier = np.zeros(len(world), dtype=bool)
        point_inlier[inliers.reshape(-1)] = True
        mask = np.zeros(len(world), dtype=bool)
        kept = []
        start = 0
        for marker_points in points:
            count = 1 + (0 if marker_points.corners is None else 4)
            block = point_inlier[start : start + count]
            # Keep a marker only if most of its points agree: its keypoints stand or fall together.
            if block.mean() >= 0.5:
                mask[start : start + count] = True
                kept.append(marker_points.marker.id)
            start += count
        return mask, kept


def read_marker_labels(path: Path, image_width: int, image_height: int) -> list[MarkerObservation]:
    """Ground-truth markers from a YOLO label file (``cls cx cy w h`` [+ ``x y v`` x 5]), in pixels.

    Keypoints are kept only when all 5 are labelled and visible (v > 0).
    """
    path = Path(path)
    if not path.is_file():
        return []
    observations = []
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        fields = text.split()
        if not fields:
            continue
        if len(fields) not in (5, 5 + 15):
            raise FormatError(
                path,
                f"expected 5 values (cls cx cy w h) or 20 (+ x y v for 5 keypoints), found {len(fields)}",
                number,
            )
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise FormatError(path, f"non-numeric value in {text.strip()!r}", number) from None
        if values[0] != int(values[0]) or values[0] < 0:
            raise FormatError(path, f"class {fields[0]!r} is not a non-negative integer", number)
        cx, cy, w, h = (
            values[1] * image_width,
            values[2] * image_height,
            values[3] * image_width,
            values[4] * image_height,
        )
        box = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
        keypoints = None
        if len(values) == 20:
            triples = np.asarray(values[5:], dtype=np.float64).reshape(5, 3)
            if np.all(triples[:, 2] > 0):
                keypoints = triples[:, :2] * np.array([image_width, image_height])
        observations.append(MarkerObservation(int(values[0]), box, 1.0, keypoints))
    return observations


def observations_from_detections(
    boxes_xyxy: np.ndarray, scores: np.ndarray, class_ids: np.ndarray
) -> list[MarkerObservation]:
    """A detector's boxes (class id = marker id) as marker observations."""
    return [
        MarkerObservation(int(c), np.asarray(b, dtype=np.float64), float(s))
        for b, s, c in zip(
            np.asarray(boxes_xyxy).reshape(-1, 4),
            np.asarray(scores).reshape(-1),
            np.asarray(class_ids).reshape(-1),
        )
    ]


class PositioningPipeline:
    """Detector + PnP with the runtime's pipeline shape (preprocess / infer / postprocess), so each stage can be timed.

    ``detector`` is a ``vloc_runtime.detection.Detector`` (anything with ``preprocess``,
    ``infer``, ``postprocess`` whose result has ``boxes_xyxy``, ``scores``, ``class_ids``).
    """

    def __init__(self, detector, positioner: MarkerPositioner):
        self.detector = detector
        self.positioner = positioner

    def preprocess(self, image_bgr: np.ndarray):
        tensor, context = self.detector.preprocess(image_bgr)
        return tensor, (context, image_bgr)

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        return self.detector.infer(tensor)

    def detections(self, outputs: list[np.ndarray], context) -> list[MarkerObservation]:
        detector_context, _ = context
        result = self.detector.postprocess(outputs, detector_context)
        return observations_from_detections(result.boxes_xyxy, result.scores, result.class_ids)

    def locate(self, observations: Sequence[MarkerObservation], context) -> PoseEstimate:
        _, image_bgr = context
        return self.positioner.estimate(observations, image_bgr)

    def postprocess(self, outputs: list[np.ndarray], context) -> PoseEstimate:
        return self.locate(self.detections(outputs, context), context)

    def __call__(self, image_bgr: np.ndarray) -> PoseEstimate:
        tensor, context = self.preprocess(image_bgr)
        return self.postprocess(self.infer(tensor), context)
