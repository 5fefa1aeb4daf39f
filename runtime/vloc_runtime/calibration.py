"""Camera calibration from chessboard or ChArUco images: Zhang's method with LM refinement (OpenCV).

``cv2.calibrateCamera`` starts from Zhang's closed-form homography solution and refines
intrinsics, distortion and every view's pose jointly with Levenberg-Marquardt. This
module finds the board in each image (sub-pixel corners), runs the calibration and
reports the overall RMS and the per-view reprojection error. An image where the board is
not found is listed with the reason, never dropped silently.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import CameraModel

PATTERNS = ("chessboard", "charuco")

# Sub-pixel corner refinement: stop after 30 iterations or when a corner moves < 0.001 px.
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
# ChArUco interpolation needs a few corners per view for a homography; below 6 the view's pose is weak.
MIN_CHARUCO_CORNERS = 6


class CalibrationError(ValueError):
    """The images or board description cannot give a calibration; the message says why."""


@dataclass(frozen=True)
class BoardSpec:
    """The calibration target.

    ``chessboard``: ``columns`` x ``rows`` are the INNER corners per row and column, as
    OpenCV's ``patternSize`` (the classic 9x6 board has 10x7 squares). ``charuco``:
    ``columns`` x ``rows`` are SQUARES, as ``cv2.aruco.CharucoBoard``; ``marker_size``
    and ``dictionary`` (an OpenCV name such as ``DICT_6X6_250``) describe the markers.
    Sizes are in metres, so the calibrated extrinsics are in metres too.
    """

    pattern: str
    columns: int
    rows: int
    square_size: float
    marker_size: float | None = None
    dictionary: str | None = None

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise CalibrationError(f"pattern {self.pattern!r}: expected one of {', '.join(PATTERNS)}")
        if self.columns < 2 or self.rows < 2:
            raise CalibrationError(f"board {self.columns}x{self.rows}: need at least 2 in each direction")
        if not (self.square_size > 0 and math.isfinite(self.square_size)):
            raise CalibrationError(f"square size {self.square_size}: expected a positive length in metres")
        if self.pattern == "charuco":
            if self.marker_size is None or not (0 < self.marker_size < self.square_size):
                raise CalibrationError(
                    f"marker size {self.marker_size}: a ChArUco board needs 0 < marker size < square size ({self.square_size})"
                )
            if not self.dictionary:
                raise CalibrationError("a ChArUco board needs --dictionary (e.g. DICT_6X6_250)")
            aruco_dictionary(self.dictionary)


def parse_board_size(text: str) -> tuple[int, int]:
    """``"9x6"`` -> (9, 6)."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match:
        raise CalibrationError(f"board {text!r}: expected COLSxROWS such as 9x6")
    return int(match.group(1)), int(match.group(2))


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """An OpenCV predefined ArUco dictionary by name (``DICT_6X6_250``)."""
    key = name.upper() if name.upper().startswith("DICT_") else f"DICT_{name.upper()}"
    if not hasattr(cv2.aruco, key):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise CalibrationError(
            f"dictionary {name!r} is not an OpenCV ArUco dictionary; choose from {', '.join(known)}"
        )
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def chessboard_object_points(columns: int, rows: int, square_size: float) -> np.ndarray:
    """(columns*rows, 3) board-frame corner positions on z = 0, in findChessboardCorners' order."""
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2)
    return np.column_stack([grid * square_size, np.zeros(len(grid))]).astype(np.float32)


@dataclass
class ViewDetection:
    """The board found (or not) in one image."""

    path: Path
    image_size: tuple[int, int] | None  # (width, height)
    object_points: np.ndarray | None = None  # (N, 3) float32, board frame
    image_points: np.ndarray | None = None  # (N, 1, 2) float32, pixels
    reason: str = ""

    @property
    def found(self) -> bool:
        return self.image_points is not None


class BoardDetector:
    """Finds the board's corners to sub-pixel accuracy in a grey image."""

    def __init__(self, spec: BoardSpec):
        self.spec = spec
        if spec.pattern == "charuco":
            board = cv2.aruco.CharucoBoard(
                (spec.columns, spec.rows),
                spec.square_size,
                float(spec.marker_size),
                aruco_dictionary(spec.dictionary),
            )
            self._board = board
            self._charuco = cv2.aruco.CharucoDetector(board)
        else:
            self._object_points = chessboard_object_points(spec.columns, spec.rows, spec.square_size)

    def detect(self, path: Path) -> ViewDetection:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            return ViewDetection(path, None, reason="not a readable image")
        size = (grey.shape[1], grey.shape[0])
        if self.spec.pattern == "chessboard":
            return self._detect_chessboard(path, grey, size)
        return self._detect_charuco(path, grey, size)

    def _detect_chessboard(self, path: Path, grey: np.ndarray, size: tuple[int, int]) -> ViewDetection:
        pattern = (self.spec.columns, self.spec.rows)
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(grey, pattern, flags=flags)
        if not found:
            return ViewDetection(path, size, reason=f"{pattern[0]}x{pattern[1]} inner corners not found")
        corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), _SUBPIX_CRITERIA)
        return ViewDetection(path, size, self._object_points.copy(), corners.astype(np.float32))

    def _detect_charuco(self, path: Path, grey: np.ndarray, size: tuple[int, int]) -> ViewDetection:
        # CharucoDetector already refines the interpolated chessboard corners to sub-pixel accuracy.
        charuco_corners, charuco_ids, _, marker_ids = self._charuco.detectBoard(grey)
        count = 0 if charuco_ids is None else len(charuco_ids)
        if count < MIN_CHARUCO_CORNERS:
            markers = 0 if marker_ids is None else len(marker_ids)
            return ViewDetection(
                path,
                size,
                reason=f"{count} ChArUco corners ({markers} markers) found; need at least {MIN_CHARUCO_CORNERS}",
            )
        object_points, image_points = self._board.matchImagePoints(charuco_corners, charuco_ids)
        return ViewDetection(
            path,
            size,
            object_points.reshape(-1, 3).astype(np.float32),
            image_points.reshape(-1, 1, 2).astype(np.float32),
        )


@dataclass
class CalibrationResult:
    camera: CameraModel
    rms: float
    per_view_error: dict[str, float]  # image path -> RMS reprojection error of that view, pixels
    used: list[Path]
    not_found: list[tuple[Path, str]]
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)

    def summary(self) -> dict:
        return {
            "rms_px": self.rms,
            "fx": self.camera.fx,
            "fy": self.camera.fy,
            "cx": self.camera.cx,
            "cy": self.camera.cy,
            "distortion_coefficients": [float(v) for v in self.camera.distortion_coefficients],
            "image_width": self.camera.image_width,
            "image_height": self.camera.image_height,
            "views_used": len(self.used),
            "per_view_error_px": self.per_view_error,
            "board_not_found": {str(path): reason for path, reason in self.not_found},
        }


def calibration_flags(
    fix_aspect_ratio: bool = False, zero_tangent: bool = False, rational: bool = False
) -> int:
    flags = 0
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if rational:
        flags |= cv2.CALIB_RATIONAL_MODEL
    return flags


def calibrate(
    images: Sequence[Path],
    spec: BoardSpec,
    flags: int = 0,
    min_views: int = 3,
    on_image: Callable[[ViewDetection], None] | None = None,
) -> CalibrationResult:
    """Detect the board in every image and calibrate; raises CalibrationError with the not-found list if too few views."""
    detector = BoardDetector(spec)
    detections: list[ViewDetection] = []
    for path in images:
        detection = detector.detect(Path(path))
        detections.append(detection)
        if on_image is not None:
            on_image(detection)
    return calibrate_from_detections(detections, flags=flags, min_views=min_views)


def describe_sizes(detections: Sequence[ViewDetection], shown: int = 6) -> str:
    """``640x480 (3 images: a.png, b.png, c.png), 800x600 (1 image: d.png)``, most common size first."""
    by_size: dict[tuple[int, int], list[str]] = {}
    for detection in detections:
        by_size.setdefault(detection.image_size, []).append(detection.path.name)
    parts = []
    for (width, height), names in sorted(by_size.items(), key=lambda item: (-len(item[1]), item[0])):
        listing = ", ".join(names[:shown]) + (f", ... {len(names) - shown} more" if len(names) > shown else "")
        parts.append(f"{width}x{height} ({len(names)} image{'s' if len(names) != 1 else ''}: {listing})")
    return ", ".join(parts)


def calibrate_from_detections(
    detections: Iterable[ViewDetection], flags: int = 0, min_views: int = 3
) -> CalibrationResult:
    detections = list(detections)
    found = [d for d in detections if d.found]
    not_found = [(d.path, d.reason) for d in detections if not d.found]
    if len(found) < min_views:
        listing = "; ".join(f"{p.name}: {r}" for p, r in not_found) or "no images"
        raise CalibrationError(
            f"board found in {len(found)} of {len(detections)} images, need {min_views} ({listing})"
        )
    sizes = {d.image_size for d in found}
    if len(sizes) != 1:
        raise CalibrationError(f"images differ in size: {describe_sizes(found)}; calibrate one camera mode at a time")
    image_size = sizes.pop()
    object_points = [d.object_points for d in found]
    image_points = [d.image_points for d in found]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    initial_matrix = np.eye(3)
    rms, matrix, distortion, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        object_points, image_points, image_size, initial_matrix, None, flags=flags, criteria=criteria
    )
    camera = CameraModel(
        np.asarray(matrix, dtype=np.float64),
        np.asarray(distortion, dtype=np.float64).reshape(-1),
        *image_size,
    )
    per_view_error = {str(d.path): float(e) for d, e in zip(found, np.asarray(per_view).reshape(-1))}
    return CalibrationResult(
        camera,
        float(rms),
        per_view_error,
        [d.path for d in found],
        not_found,
        [r.reshape(3) for r in rvecs],
        [t.reshape(3) for t in tvecs],
    )


def reprojection_errors(result: CalibrationResult, detections: Sequence[ViewDetection]) -> list[float]:
    """Per-view RMS reprojection error recomputed with cv2.projectPoints (a check on calibrateCameraExtended)."""
    errors = []
    found = [d for d in detections if d.found]
    for detection, rvec, tvec in zip(found, result.rvecs, result.tvecs):
        projected, _ = cv2.projectPoints(
            detection.object_points,
            rvec,
            tvec,
            result.camera.camera_matrix,
            result.camera.distortion_coefficients,
        )
        residual = projected.reshape(-1, 2) - detection.image_points.reshape(-1, 2)
        errors.append(float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))))
    return errors


def undistort_preview(image_bgr: np.ndarray, camera: CameraModel, alpha: float = 0.0) -> np.ndarray:
    """The undistorted image next to the original, for a visual check of the calibration."""
    size = (camera.image_width, camera.image_height)
    new_matrix, _ = cv2.getOptimalNewCameraMatrix(
        camera.camera_matrix, camera.distortion_coefficients, size, alpha, size
    )
    undistorted = cv2.undistort(
        image_bgr, camera.camera_matrix, camera.distortion_coefficients, None, new_matrix
    )
    return np.hstack([image_bgr, undistorted])
