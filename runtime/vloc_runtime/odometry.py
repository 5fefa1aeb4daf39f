"""Monocular visual odometry over nearly planar ground, with metric scale from the camera's altitude.

Per frame:

1. **Tracking.** Corners are followed with pyramidal KLT
   (``cv2.calcOpticalFlowPyrLK``) from the previous frame, kept only when tracking them back
   lands within ``fb_max_error_px`` of where they started (forward-backward check). Every
   track remembers where it was in the *reference* frame, the last frame whose pose was
   integrated; motion is always measured reference -> current on undistorted pixels
   (``cv2.undistortPoints`` iterated, with the camera's distortion). KLT starts each point where the
   previous step's image motion (a homography) moves it, a constant-velocity guess, and again
   from no motion if that loses the tracks. When fewer than ``min_tracks`` survive (a sudden
   90-degree turn, a blurred frame), ORB features of the reference frame and this frame are
   matched instead (ratio test; ``recover_with_features``): their rough homography warps this
   frame onto the reference, where KLT follows fresh reference corners to sub-pixel accuracy;
   the step says ``tracking="orb"``.
   After an integrated step the tracks are topped up with new corners
   (``cv2.goodFeaturesToTrack``, kept ``min_corner_distance_px`` from the surviving ones).
2. **Motion** (``OdometryConfig.method``):

   - ``homography`` (default): ``cv2.findHomography`` (RANSAC), ``cv2.decomposeHomographyMat``
     gives up to four (R, t/d, n); the solutions that put the reference points in front of
     the plane are kept and the one whose plane normal is closest to the ground's normal
     seen from the current pose estimate wins (within ``max_normal_angle_deg``). The metric
     translation is t/d times d, the reference camera's height above z = 0 from the scale
     source.
   - ``essential``: ``cv2.findEssentialMat`` (RANSAC) + ``cv2.recoverPose`` (cheirality), which
     triangulates the inliers with a unit baseline; the scale is the altitude over the reference
     camera's distance to the plane fitted through those points. A planar scene fits two
     essential matrices equally well, so a candidate counts only if it explains the inliers
     (Sampson distance), puts ``cheirality_ratio`` of them in front of both cameras and its
     plane's normal is within ``max_normal_angle_deg`` of the expected ground; otherwise
     five-point samples of the inliers are re-solved until one does.

3. **Degenerate steps** are reported and never integrated: the pose is held and the status
   says why. ``few_tracks`` (fewer than ``min_tracks`` survived, ORB recovery included: the
   reference restarts at this frame, the motion since the last integrated frame is lost),
   ``low_parallax`` (median track displacement below ``min_parallax_px``: the reference is
   kept, so the motion accumulates until it is measurable), ``pure_rotation`` (the measured
   rotation explains the motion to within ``min_parallax_px`` -- the decomposition's rotation, or
   when no decomposition is valid the rotation closest to the homography: translation is
   unobservable; the reference is kept), ``few_inliers`` and ``no_solution`` (no model, or no
   physically valid decomposition: the reference restarts).

World frame: the frame of ``initial_pose`` (camera-to-world), whose plane z = 0 is the
ground. ``pose_t = pose_{t-1} @ relative_t`` with ``relative_t = T_{t-1}^-1 T_t``.
Without an initial pose the camera starts above the origin, looking straight down (nadir:
camera x = world x, camera y = world -y), at the scale source's first altitude.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.altitude import AltimeterCSV, FixedAltitude, ScaleSource
from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, FormatError, atomic_write_text
from vloc_runtime.geometry import undistort_points_iterated

__all__ = [
    "METHODS",
    "RESTARTS_REFERENCE",
    "STATUSES",
    "AltimeterCSV",
    "FixedAltitude",
    "OdometryConfig",
    "OdometryStep",
    "VisualOdometry",
    "nadir_pose",
    "run_odometry",
    "undistort_pixels",
    "write_odometry_csv",
]

METHODS = ("homography", "essential")
DEGENERATE = ("few_tracks", "few_inliers", "low_parallax", "pure_rotation", "no_solution")
# statuses after which this frame becomes the reference; the others keep the earlier reference frame
RESTARTS_REFERENCE = ("init", "ok", "few_tracks", "few_inliers", "no_solution")
STATUSES = ("init", "ok", *DEGENERATE)
CSV_COLUMNS = ("frame", "timestamp", "status", "tracks", "inliers", "parallax_px", "ms")

_WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class OdometryConfig:
    """Tracking, estimation and degeneracy settings; pixels are those of the camera's image size."""

    method: str = "homography"
    max_corners: int = 400
    redetect_below: int = 250  # top the tracks up to max_corners when fewer survive an integrated step
    corner_quality: float = 0.001  # relative to the strongest corner: low-texture ground (water) still yields tracks
    min_corner_distance_px: float = 12.0
    klt_window_px: int = 15
    klt_levels: int = 3
    klt_iterations: int = 20
    fb_max_error_px: float = 0.5
    min_tracks: int = 40
    min_inliers: int = 30
    min_parallax_px: float = 3.0
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.999
    ransac_max_iterations: int = 2000
    max_normal_angle_deg: float = 30.0  # the measured plane normal (H or triangulated) vs the expected ground
    recover_with_features: bool = True  # when KLT keeps fewer than min_tracks, match ORB against the reference
    recovery_features: int = 1500
    cheirality_ratio: float = 0.9  # essential: share of the RANSAC inliers a candidate must put in front of both cameras
    essential_resamples: int = 20

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"odometry method {self.method!r}: expected one of {', '.join(METHODS)}")
        positive_ints = ("max_corners", "min_tracks", "min_inliers", "klt_window_px", "klt_iterations", "ransac_max_iterations",
                         "essential_resamples", "recovery_features")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"odometry {name} = {value!r}: expected a positive integer")
        if not isinstance(self.klt_levels, (int, np.integer)) or self.klt_levels < 0:
            raise InputError(f"odometry klt_levels = {self.klt_levels!r}: expected a non-negative integer")
        if not 0 <= self.redetect_below <= self.max_corners:
            raise InputError(f"odometry redetect_below = {self.redetect_below}: expected 0..max_corners ({self.max_corners})")
        if self.min_inliers < 4:
            raise InputError(f"odometry min_inliers = {self.min_inliers}: a motion model needs at least 4 (homography) points")
        for name in ("corner_quality", "min_corner_distance_px", "fb_max_error_px", "ransac_threshold_px"):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value <= 0:
                raise InputError(f"odometry {name} = {value!r}: expected a positive number")
        if not math.isfinite(self.min_parallax_px) or self.min_parallax_px < 0:
            raise InputError(f"odometry min_parallax_px = {self.min_parallax_px!r}: expected a non-negative number")
        if not 0 < self.ransac_confidence < 1:
            raise InputError(f"odometry ransac_confidence = {self.ransac_confidence!r}: expected a number in (0, 1)")
        if not 0 < self.cheirality_ratio <= 1:
            raise InputError(f"odometry cheirality_ratio = {self.cheirality_ratio!r}: expected a number in (0, 1]")
        if not 0 < self.max_normal_angle_deg <= 90:
            raise InputError(f"odometry max_normal_angle_deg = {self.max_normal_angle_deg!r}: expected (0, 90]")


@dataclass
class OdometryStep:
    """What one frame did. ``pose`` is camera-to-world after the frame; ``relative`` = T_prev^-1 T_this."""

    frame: int
    timestamp: float
    pose: np.ndarray
    relative: np.ndarray | None
    status: str
    tracks: int
    inliers: int
    parallax_px: float
    ms: float
    # the frame the next measurement starts from after this step: this frame after "init", "ok" and the
    # restarting statuses, an earlier one while "low_parallax" / "pure_rotation" hold it. An "ok" step's
    # ``relative`` was measured from the previous step's reference_frame (whose pose was held since).
    reference_frame: int = -1
    # "klt" (tracks followed from the previous frame) or "orb" (KLT lost them; ORB matches against the reference)
    tracking: str = "klt"

    @property
    def integrated(self) -> bool:
        return self.status == "ok"


def undistort_pixels(points: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    """Raw (N, 2) pixels -> undistorted pixels of the same camera matrix, iterated to 1e-9 (not OpenCV's default 5 steps)."""
    return undistort_points_iterated(points, camera_matrix, distortion, camera_matrix, iterations=20, epsilon=1e-9)


def nadir_pose(altitude_m: float) -> np.ndarray:
    """Camera-to-world pose above the origin at ``altitude_m``, optical axis straight down, image top = north."""
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    pose[2, 3] = float(altitude_m)
    return pose


def _validated_pose(pose: np.ndarray, what: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise InputError(f"{what}: expected a finite 4x4 camera-to-world matrix, got shape {pose.shape}")
    rotation = pose[:3, :3]
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-6 or np.linalg.det(rotation) < 0:
        raise InputError(f"{what}: the upper-left 3x3 block is not a rotation")
    if np.abs(pose[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-12:
        raise InputError(f"{what}: the last row must be 0 0 0 1")
    return pose.copy()


def _fit_plane(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit normal n and offset d of the least-squares plane n . X = d through the central 80 % of the points."""
    depth = points[:, 2]
    low, high = np.percentile(depth, [10, 90])
    central = points[(depth >= low) & (depth <= high)]
    if len(central) < 3:
        central = points
    centroid = central.mean(axis=0)
    normal = np.linalg.svd(central - centroid, full_matrices=False)[2][2]
    return normal, float(normal @ centroid)


def _relative_from_motion(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """X_cur = R X_ref + t (OpenCV's two-view convention) -> the current camera in the reference frame."""
    relative = np.eye(4)
    relative[:3, :3] = rotation.T
    relative[:3, 3] = -rotation.T @ translation.reshape(3)
    return relative


class VisualOdometry:
    """Frame-by-frame monocular odometry; see the module docstring for the method and the statuses."""

    def __init__(
        self,
        camera: CameraModel,
        scale: ScaleSource,
        config: OdometryConfig = OdometryConfig(),
        initial_pose: np.ndarray | None = None,
    ):
        if not hasattr(scale, "altitude_at"):
            raise InputError(f"scale source {scale!r}: expected FixedAltitude or AltimeterCSV (an altitude_at method)")
        self.camera = camera
        self.scale = scale
        self.config = config
        self._camera_matrix = np.asarray(camera.camera_matrix, dtype=np.float64)
        self._camera_matrix_inv = np.linalg.inv(self._camera_matrix)
        self._distortion = np.asarray(camera.distortion_coefficients, dtype=np.float64).reshape(-1)
        self._initial_pose = None if initial_pose is None else _validated_pose(initial_pose, "initial_pose")
        self._pose: np.ndarray | None = self._initial_pose
        self._frame = -1
        self._last_timestamp = -math.inf
        self._previous_grey: np.ndarray | None = None
        self._previous_points = np.zeros((0, 2), np.float32)  # raw pixels in the previous frame
        self._reference_points = np.zeros((0, 2), np.float64)  # undistorted pixels in the reference frame
        self._previous_undistorted = np.zeros((0, 2), np.float64)  # the same points, undistorted
        self._reference_timestamp = math.nan
        self._reference_frame = -1
        self._flow_prior = np.eye(3)  # previous -> current image motion (undistorted pixels), KLT's guess
        self._reference_grey: np.ndarray | None = None
        self._orb = None  # created on the first recovery
        self._matcher = None
        self._klt_criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(config.klt_iterations), 0.01)
        self._window = (int(config.klt_window_px), int(config.klt_window_px))

    # -- public state ---------------------------------------------------------------------------------------

    @property
    def pose(self) -> np.ndarray:
        """Current camera-to-world pose (a copy)."""
        if self._pose is None:
            raise InputError("the odometry has no pose yet: process a frame or give an initial_pose")
        return self._pose.copy()

    def set_pose(self, pose: np.ndarray) -> None:
        """Re-anchor the current pose (e.g. a loop correction); later motion integrates from it.

        Tracks and the reference frame are kept: motion measured from the reference frame (whose
        pose is the one being held) is applied to the new anchor.
        """
        self._pose = _validated_pose(pose, "set_pose")

    # -- the per-frame step ----------------------------------------------------------------------------------

    def process(self, image_bgr: np.ndarray, timestamp: float) -> OdometryStep:
        """Track, estimate and integrate one frame (BGR or grey uint8 of the camera's size)."""
        start = time.perf_counter()
        grey = self._grey(image_bgr)
        timestamp = float(timestamp)
        if not math.isfinite(timestamp) or timestamp <= self._last_timestamp:
            raise InputError(f"frame {self._frame + 1}: timestamp {timestamp!r} must be finite and after "
                             f"{self._last_timestamp!r}")
        self.scale.altitude_at(timestamp)  # the scale source must cover every frame: refuse before any state changes
        self._frame += 1
        self._last_timestamp = timestamp
        if self._previous_grey is None:
            if self._pose is None:
                self._pose = nadir_pose(self.scale.altitude_at(timestamp))
            self._restart_reference(grey, np.zeros((0, 2), np.float32), timestamp)
            return self._step(timestamp, None, "init", len(self._previous_points), 0, 0.0, start)

        current_raw, current, reference, previous = self._track(grey)
        tracking = "klt"
        if len(current_raw) < self.config.min_tracks and self.config.recover_with_features:
            # KLT lost the scene (a sudden turn, a blur): match ORB features against the reference frame instead
            matched = self._match_reference(grey)
            if len(matched[0]) > len(current_raw):
                (current_raw, current, reference), previous, tracking = matched, None, "orb"
        tracks = len(current_raw)
        if tracks < self.config.min_tracks:
            self._flow_prior = np.eye(3)
            self._restart_reference(grey, current_raw, timestamp)
            return self._step(timestamp, None, "few_tracks", tracks, 0, math.nan, start, tracking)
        reference_is_previous = self._reference_frame == self._frame - 1 and tracking == "klt"
        parallax = float(np.median(np.linalg.norm(current - reference, axis=1)))
        if parallax < self.config.min_parallax_px:
            self._flow_prior = self._fit_flow(previous, current)
            self._hold_reference(grey, current_raw, current, reference)
            return self._step(timestamp, None, "low_parallax", tracks, 0, parallax, start, tracking)

        altitude = self.scale.altitude_at(self._reference_timestamp)
        if self.config.method == "homography":
            status, relative, inlier_mask, homography = self._homography_motion(reference, current, altitude)
        else:
            status, relative, inlier_mask = self._essential_motion(reference, current, altitude)
            homography = None
        inliers = int(inlier_mask.sum()) if inlier_mask is not None else 0
        if homography is None or not reference_is_previous:
            homography = self._fit_flow(previous, current)
        self._flow_prior = homography
        if status == "ok":
            assert relative is not None
            self._pose = self._pose @ relative
            self._restart_reference(grey, current_raw[inlier_mask], timestamp, current[inlier_mask])
            return self._step(timestamp, relative, "ok", tracks, inliers, parallax, start, tracking)
        if status == "pure_rotation":  # ORB-recovered tracks also pair the reference frame with this one
            self._hold_reference(grey, current_raw, current, reference)
        else:
            self._restart_reference(grey, current_raw, timestamp, current)
        return self._step(timestamp, None, status, tracks, inliers, parallax, start, tracking)

    # -- pieces ---------------------------------------------------------------------------------------------

    def _grey(self, image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
            raise InputError(f"frame {self._frame + 1}: expected a uint8 grey or BGR image, got {image.dtype} "
                             f"{image.shape}")
        height, width = image.shape[:2]
        if (width, height) != (self.camera.image_width, self.camera.image_height):
            raise InputError(f"frame {self._frame + 1}: image is {width}x{height} but the camera is "
                             f"{self.camera.image_width}x{self.camera.image_height}")
        if image.ndim == 2:
            return image
        if image.shape[2] == 1:
            return image[:, :, 0]
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)

    def _undistort(self, points: np.ndarray) -> np.ndarray:
        return undistort_pixels(points, self._camera_matrix, self._distortion)

    def _distort(self, undistorted: np.ndarray) -> np.ndarray:
        """Undistorted pixels back to raw pixels through the camera's distortion (for KLT's initial guesses)."""
        rays = np.column_stack([undistorted, np.ones(len(undistorted))]) @ self._camera_matrix_inv.T
        raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self._camera_matrix, self._distortion)
        return raw.reshape(-1, 2)

    def _fit_flow(self, previous: np.ndarray | None, current: np.ndarray) -> np.ndarray:
        """Previous -> current homography of the tracks (undistorted pixels): the next frame's motion guess."""
        if previous is not None and len(previous) >= 8:
            homography, _ = cv2.findHomography(previous, current, cv2.RANSAC, 3.0, maxIters=200)
            if homography is not None:
                return homography
        return np.eye(3)

    def _track(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Surviving tracks: raw and undistorted pixels in this frame, undistorted in the reference and previous frames.

        KLT starts from where the previous step's image motion (``_flow_prior``, a homography between
        undistorted pixels) moves each point: a constant-velocity guess that keeps fast motion within reach.
        When the motion changed abruptly and the guess loses the tracks, KLT runs again from no motion.
        """
        result = self._klt(grey, self._flow_prior)
        if len(result[0]) < self.config.min_tracks and not np.allclose(self._flow_prior, np.eye(3)):
            retry = self._klt(grey, np.eye(3))
            if len(retry[0]) > len(result[0]):
                result = retry
        return result

    def _klt(self, grey: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        previous = self._previous_points
        empty = np.zeros((0, 2), np.float64)
        if len(previous) == 0:
            return np.zeros((0, 2), np.float32), empty, empty, empty
        guess_undistorted = cv2.perspectiveTransform(self._previous_undistorted.reshape(-1, 1, 2), prior)
        guess = self._distort(guess_undistorted.reshape(-1, 2)).astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        forward, status_f, _ = cv2.calcOpticalFlowPyrLK(
            self._previous_grey, grey, previous.reshape(-1, 1, 2), guess, winSize=self._window,
            maxLevel=self.config.klt_levels, criteria=self._klt_criteria, flags=flags,
        )
        backward, status_b, _ = cv2.calcOpticalFlowPyrLK(
            grey, self._previous_grey, forward, previous.reshape(-1, 1, 2).copy(), winSize=self._window,
            maxLevel=self.config.klt_levels, criteria=self._klt_criteria, flags=flags,
        )
        forward, backward = forward.reshape(-1, 2), backward.reshape(-1, 2)
        keep = (
            (status_f.reshape(-1) == 1)
            & (status_b.reshape(-1) == 1)
            & (np.linalg.norm(backward - previous, axis=1) <= self.config.fb_max_error_px)
            & self._inside(forward)
        )
        current_raw = forward[keep].astype(np.float32)
        return current_raw, self._undistort(current_raw), self._reference_points[keep], self._previous_undistorted[keep]

    def _inside(self, points: np.ndarray) -> np.ndarray:
        width, height = self.camera.image_width, self.camera.image_height
        return (points[:, 0] >= 0) & (points[:, 0] <= width - 1) & (points[:, 1] >= 0) & (points[:, 1] <= height - 1)

    def _match_reference(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Correspondences reference frame -> this frame when KLT lost the tracks.

        ORB matches (Lowe's ratio test) give a rough homography between the raw images; this frame is
        warped onto the reference with it, so that fresh reference corners can be followed by KLT to
        sub-pixel accuracy (ORB keypoints alone are coarser), and mapped back. Returns raw and
        undistorted pixels here and undistorted pixels in the reference (empty when nothing matches).
        """
        empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2)), np.zeros((0, 2)))
        if self._orb is None:
            self._orb = cv2.ORB_create(nfeatures=self.config.recovery_features, fastThreshold=10)
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        keypoints_ref, descriptors_ref = self._orb.detectAndCompute(self._reference_grey, None)
        keypoints_cur, descriptors_cur = self._orb.detectAndCompute(grey, None)
        if descriptors_ref is None or descriptors_cur is None or len(keypoints_ref) < 2 or len(keypoints_cur) < 2:
            return empty
        pairs = self._matcher.knnMatch(descriptors_ref, descriptors_cur, k=2)
        good = [pair[0] for pair in pairs if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance]
        if len(good) < self.config.min_inliers:
            return empty
        matched_ref = np.float32([keypoints_ref[m.queryIdx].pt for m in good])
        matched_cur = np.float32([keypoints_cur[m.trainIdx].pt for m in good])
        rough, mask = cv2.findHomography(matched_ref, matched_cur, cv2.RANSAC, 8.0)
        if rough is None or mask.sum() < self.config.min_inliers:
            return empty
        height, width = grey.shape
        warped = cv2.warpPerspective(grey, rough, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        visible = cv2.warpPerspective(np.full_like(grey, 255), rough, (width, height),
                                      flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
        corners = cv2.goodFeaturesToTrack(
            self._reference_grey, maxCorners=self.config.max_corners, qualityLevel=self.config.corner_quality,
            minDistance=self.config.min_corner_distance_px, mask=cv2.erode(visible, np.ones((15, 15), np.uint8)),
            blockSize=7,
        )
        if corners is None:
            return empty
        forward, status_f, _ = cv2.calcOpticalFlowPyrLK(
            self._reference_grey, warped, corners, None, winSize=self._window, maxLevel=self.config.klt_levels,
            criteria=self._klt_criteria,
        )
        backward, status_b, _ = cv2.calcOpticalFlowPyrLK(
            warped, self._reference_grey, forward, corners.copy(), winSize=self._window,
            maxLevel=self.config.klt_levels, criteria=self._klt_criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        corners, forward, backward = corners.reshape(-1, 2), forward.reshape(-1, 2), backward.reshape(-1, 2)
        current_raw = cv2.perspectiveTransform(forward.reshape(-1, 1, 2), rough).reshape(-1, 2)
        keep = (
            (status_f.reshape(-1) == 1) & (status_b.reshape(-1) == 1)
            & (np.linalg.norm(backward - corners, axis=1) <= self.config.fb_max_error_px) & self._inside(current_raw)
        )
        current_raw = current_raw[keep].astype(np.float32)
        return current_raw, self._undistort(current_raw), self._undistort(corners[keep])

    def _hold_reference(self, grey: np.ndarray, current_raw: np.ndarray, current: np.ndarray,
                        reference: np.ndarray) -> None:
        """Keep the reference frame (and its point coordinates); only the KLT starting points advance."""
        self._previous_grey = grey
        self._previous_points = current_raw
        self._previous_undistorted = current
        self._reference_points = reference

    def _restart_reference(self, grey: np.ndarray, kept_raw: np.ndarray, timestamp: float,
                           kept_undistorted: np.ndarray | None = None) -> None:
        """This frame becomes the reference: keep ``kept_raw`` and top the tracks up with new corners."""
        points = np.asarray(kept_raw, np.float32).reshape(-1, 2)
        undistorted = self._undistort(points) if kept_undistorted is None else kept_undistorted
        if len(points) < self.config.redetect_below or len(points) < self.config.min_tracks:
            wanted = self.config.max_corners - len(points)
            mask = np.full(grey.shape, 255, np.uint8)
            radius = int(math.ceil(self.config.min_corner_distance_px))
            for x, y in np.rint(points).astype(int):
                cv2.circle(mask, (int(x), int(y)), radius, 0, -1)
            corners = cv2.goodFeaturesToTrack(
                grey, maxCorners=wanted, qualityLevel=self.config.corner_quality,
                minDistance=self.config.min_corner_distance_px, mask=mask, blockSize=7,
            ) if wanted > 0 else None
            if corners is not None:
                corners = corners.reshape(-1, 2).astype(np.float32)
                points = np.vstack([points, corners])
                undistorted = np.vstack([undistorted, self._undistort(corners)])
        self._previous_grey = grey
        self._previous_points = points
        self._previous_undistorted = undistorted
        self._reference_points = undistorted
        self._reference_timestamp = timestamp
        self._reference_frame = self._frame
        self._reference_grey = grey

    def _expected_ground_normal(self) -> np.ndarray:
        """The ground plane's normal in the reference camera frame, as OpenCV's n (n . X = d > 0 for the plane)."""
        return -(self._pose[:3, :3].T @ _WORLD_UP)

    def _rotation_compensated_parallax(self, reference: np.ndarray, current: np.ndarray, rotation: np.ndarray) -> float:
        """Median displacement left after rotating the reference points by the measured rotation (pixels)."""
        homogeneous = np.column_stack([reference, np.ones(len(reference))])
        rotated = (self._camera_matrix @ rotation @ self._camera_matrix_inv @ homogeneous.T).T
        rotated = rotated[:, :2] / rotated[:, 2:3]
        return float(np.median(np.linalg.norm(rotated - current, axis=1)))

    def _is_pure_rotation(self, homography: np.ndarray, reference: np.ndarray, current: np.ndarray) -> bool:
        """Whether the rotation closest to the homography alone explains the motion (within min_parallax_px).

        In normalised coordinates H = R + t n^T / d has middle singular value 1; with t -> 0 it becomes R.
        Only asked when no decomposition is valid: over a plane a small translation is partly absorbed by
        the closest rotation, so when a valid decomposition exists its own R is used to compensate.
        """
        normalised = self._camera_matrix_inv @ homography @ self._camera_matrix
        u, singular, vt = np.linalg.svd(normalised / np.sign(np.linalg.det(normalised)))
        rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
        return self._rotation_compensated_parallax(reference, current, rotation) < self.config.min_parallax_px

    def _homography_motion(self, reference: np.ndarray, current: np.ndarray, altitude: float):
        homography, mask = cv2.findHomography(
            reference, current, cv2.RANSAC, self.config.ransac_threshold_px,
            maxIters=self.config.ransac_max_iterations, confidence=self.config.ransac_confidence,
        )
        if homography is None or mask is None:
            return "no_solution", None, None, None
        inliers = mask.reshape(-1).astype(bool)
        if inliers.sum() < self.config.min_inliers:
            return "few_inliers", None, inliers, homography
        _, rotations, translations, normals = cv2.decomposeHomographyMat(homography, self._camera_matrix)
        reference_in = reference[inliers]
        rays = np.column_stack([reference_in, np.ones(len(reference_in))]) @ self._camera_matrix_inv.T
        expected = self._expected_ground_normal()
        best, best_cosine = None, math.cos(math.radians(self.config.max_normal_angle_deg))
        for rotation, translation, normal in zip(rotations, translations, normals):
            normal = normal.reshape(3)
            # the plane must lie in front of the reference camera for (nearly) all its inlier rays
            if np.mean(rays @ normal > 0) < 0.9:
                continue
            cosine = float(normal @ expected / np.linalg.norm(normal))
            if cosine >= best_cosine:
                best, best_cosine = (rotation, translation.reshape(3)), cosine
        if best is None:  # without translation the plane's normal is undefined: no candidate may pass
            rotation_only = self._is_pure_rotation(homography, reference_in, current[inliers])
            return "pure_rotation" if rotation_only else "no_solution", None, inliers, homography
        rotation, translation_over_distance = best
        if self._rotation_compensated_parallax(reference_in, current[inliers], rotation) < self.config.min_parallax_px:
            return "pure_rotation", None, inliers, homography
        return "ok", _relative_from_motion(rotation, translation_over_distance * altitude), inliers, homography

    def _essential_motion(self, reference: np.ndarray, current: np.ndarray, altitude: float):
        try:
            essential, mask = cv2.findEssentialMat(
                reference, current, self._camera_matrix, cv2.RANSAC, self.config.ransac_confidence,
                self.config.ransac_threshold_px, maxIters=self.config.ransac_max_iterations,
            )
        except cv2.error:  # OpenCV 5's five-point solver asserts on exactly degenerate (rotation-only) data
            essential, mask = None, None
        best, ransac_inliers = None, None
        if essential is not None and mask is not None and essential.shape[0] >= 3:
            ransac_inliers = mask.reshape(-1).astype(bool)
            if ransac_inliers.sum() < self.config.min_inliers:
                return "few_inliers", None, ransac_inliers
            wanted = self.config.cheirality_ratio * ransac_inliers.sum()
            best = self._best_essential_pose(essential, reference, current, mask, wanted)
            if best is None:
                best = self._disambiguate_essential(reference, current, ransac_inliers, wanted)
        if best is None:
            # an essential matrix is undefined without translation: is a rotation-only model enough?
            homography, homography_mask = cv2.findHomography(reference, current, cv2.RANSAC,
                                                             self.config.ransac_threshold_px)
            if homography is not None and homography_mask.sum() >= self.config.min_inliers:
                explained = homography_mask.reshape(-1).astype(bool)
                if self._is_pure_rotation(homography, reference[explained], current[explained]):
                    return "pure_rotation", None, explained
            return "no_solution", None, ransac_inliers
        _, rotation, translation, inliers, plane_distance = best
        if self._rotation_compensated_parallax(reference[inliers], current[inliers], rotation) < self.config.min_parallax_px:
            return "pure_rotation", None, inliers
        return "ok", _relative_from_motion(rotation, translation * (altitude / plane_distance)), inliers

    def _best_essential_pose(self, essentials: np.ndarray, reference: np.ndarray, current: np.ndarray,
                             mask: np.ndarray, wanted: float) -> tuple | None:
        """The physically valid candidate among stacked essential matrices, or None.

        Valid: at least ``wanted`` points in front of both cameras (recoverPose's cheirality test) and
        triangulated points on a plane whose normal is within ``max_normal_angle_deg`` of the ground's
        expected normal. The best is the one with the smallest normal angle. Returns (angle, R, unit t,
        inlier mask, distance of the reference camera to that plane in baseline units).
        """
        expected = self._expected_ground_normal()
        limit = math.radians(self.config.max_normal_angle_deg)
        best = None
        for index in range(essentials.shape[0] // 3):  # the five-point solver can return several E
            essential = essentials[3 * index : 3 * index + 3]
            # the candidate must explain the points (Sampson error within the RANSAC threshold), not only
            # put them in front: a noisy five-point root can pass the cheirality test alone
            explained = mask.reshape(-1).astype(bool) & self._epipolar_inliers(essential, reference, current)
            if explained.sum() < max(wanted, self.config.min_inliers):
                continue
            count, rotation, translation, pose_mask, points = cv2.recoverPose(
                essential, reference, current, self._camera_matrix, distanceThresh=1e6,
                mask=explained.astype(np.uint8).reshape(-1, 1),
            )
            inliers = pose_mask.reshape(-1).astype(bool)
            if count < max(wanted, self.config.min_inliers):
                continue
            triangulated = (points[:3, inliers] / points[3, inliers]).T
            normal, distance = _fit_plane(triangulated)
            if normal @ expected < 0:
                normal, distance = -normal, -distance
            angle = math.acos(min(1.0, float(normal @ expected)))
            if angle <= limit and distance > 0 and (best is None or angle < best[0]):
                best = (angle, rotation, translation.reshape(3), inliers, distance)
        return best

    def _epipolar_inliers(self, essential: np.ndarray, reference: np.ndarray, current: np.ndarray) -> np.ndarray:
        """Points whose Sampson distance to ``essential``'s epipolar geometry is within the RANSAC threshold (px)."""
        fundamental = self._camera_matrix_inv.T @ essential @ self._camera_matrix_inv
        first = np.column_stack([reference, np.ones(len(reference))])
        second = np.column_stack([current, np.ones(len(current))])
        lines_second = first @ fundamental.T  # F x1
        lines_first = second @ fundamental  # F^T x2
        algebraic = np.sum(second * lines_second, axis=1)
        gradient = lines_second[:, 0] ** 2 + lines_second[:, 1] ** 2 + lines_first[:, 0] ** 2 + lines_first[:, 1] ** 2
        sampson = algebraic**2 / np.maximum(gradient, 1e-300)
        return sampson <= self.config.ransac_threshold_px**2

    def _disambiguate_essential(self, reference: np.ndarray, current: np.ndarray, ransac_inliers: np.ndarray,
                                wanted: float) -> tuple | None:
        """A planar scene fits two essential matrices equally well and RANSAC may return the wrong one: re-solve
        five-point samples of the inliers (all their roots) until a physically valid candidate turns up."""
        indices = np.flatnonzero(ransac_inliers)
        rng = np.random.default_rng(max(self._frame, 0))  # deterministic per frame
        mask = ransac_inliers.astype(np.uint8).reshape(-1, 1)
        for _ in range(self.config.essential_resamples):
            sample = rng.choice(indices, 5, replace=False)
            try:
                candidates, _ = cv2.findEssentialMat(reference[sample], current[sample], self._camera_matrix, cv2.RANSAC)
            except cv2.error:  # a degenerate sample (OpenCV 5 asserts)
                continue
            if candidates is None or candidates.shape[0] < 3:
                continue
            best = self._best_essential_pose(candidates, reference, current, mask, wanted)
            if best is not None:
                return best
        return None

    def _step(self, timestamp: float, relative: np.ndarray | None, status: str, tracks: int, inliers: int,
              parallax: float, start: float, tracking: str = "klt") -> OdometryStep:
        return OdometryStep(
            frame=self._frame, timestamp=timestamp, pose=self._pose.copy(), relative=relative, status=status,
            tracks=int(tracks), inliers=int(inliers), parallax_px=float(parallax),
            ms=(time.perf_counter() - start) * 1000.0, reference_frame=self._reference_frame, tracking=tracking,
        )


def read_frame(path: str | os.PathLike) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FormatError(path, "cannot decode image (corrupt or not an image)")
    return image


def run_odometry(
    image_paths: Sequence[str | os.PathLike],
    timestamps: Sequence[float],
    camera: CameraModel,
    scale: ScaleSource,
    config: OdometryConfig = OdometryConfig(),
    initial_pose: np.ndarray | None = None,
    progress: bool = True,
) -> list[OdometryStep]:
    """Run the odometry over image files (in the given order) with one timestamp each."""
    from vloc_runtime.progress import progress as progress_bar

    image_paths = [Path(path) for path in image_paths]
    timestamps = [float(stamp) for stamp in timestamps]
    if len(image_paths) != len(timestamps):
        raise InputError(f"{len(image_paths)} images but {len(timestamps)} timestamps; expected one timestamp per image")
    if not image_paths:
        raise InputError("no images to run the odometry on")
    odometry = VisualOdometry(camera, scale, config, initial_pose)
    indices = list(range(len(image_paths)))
    iterator = progress_bar(indices, "visual odometry") if progress else indices
    return [odometry.process(read_frame(image_paths[index]), timestamps[index]) for index in iterator]


def format_odometry_csv(steps: Sequence[OdometryStep]) -> str:
    lines = [",".join(CSV_COLUMNS)]
    for step in steps:
        parallax = "" if not math.isfinite(step.parallax_px) else f"{step.parallax_px:.3f}"
        lines.append(f"{step.frame},{step.timestamp:.9f},{step.status},{step.tracks},{step.inliers},{parallax},{step.ms:.3f}")
    return "\n".join(lines) + "\n"


def write_odometry_csv(path: str | os.PathLike, steps: Sequence[OdometryStep]) -> None:
    """Per-frame CSV ``frame,timestamp,status,tracks,inliers,parallax_px,ms`` (empty parallax: not measured)."""
    atomic_write_text(path, format_odometry_csv(steps))
