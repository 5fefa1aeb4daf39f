"""Geometric verification of a candidate loop, and the metric keyframe-to-current pose it implies.

The Siamese embedding says "these two images look like the same place"; this module checks it
and measures where the camera is. Steps:

1. ORB features on both images (grey, contrast-equalised with CLAHE so a noon keyframe and an
   evening frame give comparable corners), brute-force Hamming matching with Lowe's ratio test.
2. RANSAC homography (``cv2.findHomography``) between the matched, undistorted pixels: the
   ground seen from a drone is (nearly) a plane, so true matches obey one homography. The
   loop is accepted only with at least ``min_inliers`` inliers making at least
   ``min_inlier_ratio`` of the matches.
3. Metric pose. Each keyframe inlier is cast onto the ground plane z = 0 through the
   keyframe's known, georeferenced camera-to-world pose (ray-plane intersection), which gives
   world points for the current frame's matched pixels; ``cv2.solvePnP`` with the planar
   IPPE solver, refined with Levenberg-Marquardt, gives the current camera's pose in the
   world. The relative pose keyframe -> current is ``inv(keyframe_pose) @ current_pose``.
   The result is refused when the reprojection error is large, or when the recovered height
   disagrees with the scale source's altitude (a wrong plane fit).

So an accepted loop is a metric constraint (where the camera is), not just "same place".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vloc_runtime.formats import CameraModel
from vloc_runtime.geometry import rvec_tvec_to_camera_to_world

# Tilt and sideways translation are strongly coupled seen from above (a narrow valley): allow the
# refinement more iterations than OpenCV's default 20.
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-12)


@dataclass(frozen=True)
class VerificationConfig:
    """Thresholds of the check; defaults tuned on the synthetic flights (docs/localization.md)."""

    max_features: int = 1000
    orb_levels: int = 8
    ratio_test: float = 0.8
    ransac_threshold_px: float = 3.0
    min_inliers: int = 30
    min_inlier_ratio: float = 0.25
    max_reprojection_px: float = 2.0
    pnp_threshold_px: float = 1.0
    max_altitude_error_m: float = 0.75


@dataclass(frozen=True)
class Features:
    """ORB keypoints as undistorted pixel coordinates (N, 2) and their descriptors (N, 32)."""

    points: np.ndarray
    descriptors: np.ndarray | None

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Verification:
    """The outcome of checking one candidate; ``relative`` and ``current_pose`` only when accepted."""

    accepted: bool
    reason: str
    matches: int = 0
    inliers: int = 0
    reprojection_px: float = math.nan
    relative: np.ndarray | None = None
    current_pose: np.ndarray | None = None

    @property
    def inlier_ratio(self) -> float:
        return self.inliers / self.matches if self.matches else 0.0


def _rejected(reason: str, **fields) -> Verification:
    return Verification(accepted=False, reason=reason, **fields)


class PlaceVerifier:
    """ORB + RANSAC homography check and planar-PnP pose of the current frame against a keyframe."""

    def __init__(self, camera: CameraModel, config: VerificationConfig = VerificationConfig()):
        self.camera = camera
        self.config = config
        self._orb = cv2.ORB_create(nfeatures=config.max_features, nlevels=config.orb_levels)
        self._clahe = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8))
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._distorted = bool(np.any(np.asarray(camera.distortion_coefficients) != 0))

    def features(self, image: np.ndarray) -> Features:
        """ORB features of a BGR or grey image, positions undistorted into the ideal pinhole camera."""
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        keypoints, descriptors = self._orb.detectAndCompute(self._clahe.apply(grey), None)
        points = np.array([k.pt for k in keypoints], dtype=np.float64).reshape(-1, 2)
        if self._distorted and len(points):
            points = cv2.undistortPoints(
                points.reshape(-1, 1, 2), self.camera.camera_matrix, self.camera.distortion_coefficients,
                P=self.camera.camera_matrix,
            ).reshape(-1, 2)  # fmt: skip
        return Features(points, descriptors)

    def _match(self, current: Features, keyframe: Features) -> tuple[np.ndarray, np.ndarray]:
        if current.descriptors is None or keyframe.descriptors is None or len(current) < 2 or len(keyframe) < 2:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        pairs = self._matcher.knnMatch(current.descriptors, keyframe.descriptors, k=2)
        good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < self.config.ratio_test * p[1].distance]
        return np.array([m.queryIdx for m in good], dtype=int), np.array([m.trainIdx for m in good], dtype=int)

    def ground_points(self, pixels: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
        """World points on z = 0 seen at undistorted ``pixels`` by a camera at ``camera_to_world``; NaN above the horizon."""
        rays = np.linalg.solve(self.camera.camera_matrix, np.column_stack([pixels, np.ones(len(pixels))]).T).T
        directions = rays @ camera_to_world[:3, :3].T
        centre = camera_to_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = -centre[2] / directions[:, 2]
        points = centre + scale[:, None] * directions
        points[~(scale > 0)] = np.nan
        return points

    def verify(
        self,
        current: Features,
        keyframe: Features,
        keyframe_pose: np.ndarray,
        current_altitude_m: float | None = None,
    ) -> Verification:
        """Check a candidate: current frame features against a keyframe's features and its camera-to-world pose."""
        config = self.config
        current_index, keyframe_index = self._match(current, keyframe)
        matches = len(current_index)
        if matches < max(config.min_inliers, 4):
            return _rejected(f"{matches} matches < {config.min_inliers}", matches=matches)
        current_px = current.points[current_index]
        keyframe_px = keyframe.points[keyframe_index]
        homography, mask = cv2.findHomography(keyframe_px, current_px, cv2.RANSAC, config.ransac_threshold_px)
        if homography is None or mask is None:
            return _rejected("no homography", matches=matches)
        inlier = mask.ravel().astype(bool)
        inliers = int(inlier.sum())
        if inliers < config.min_inliers:
            return _rejected(f"{inliers} inliers < {config.min_inliers}", matches=matches, inliers=inliers)
        if inliers / matches < config.min_inlier_ratio:
            return _rejected(f"inlier ratio {inliers / matches:.2f} < {config.min_inlier_ratio}", matches=matches,
                             inliers=inliers)  # fmt: skip
        keyframe_pose = np.asarray(keyframe_pose, dtype=np.float64)
        world = self.ground_points(keyframe_px[inlier], keyframe_pose)
        finite = np.all(np.isfinite(world), axis=1)
        if finite.sum() < config.min_inliers:
            return _rejected("keyframe rays miss the ground plane", matches=matches, inliers=inliers)
        object_points = np.ascontiguousarray(world[finite])
        image_points = np.ascontiguousarray(current_px[inlier][finite])
        no_distortion = np.zeros(5)
        # The homography's RANSAC band (a few pixels) still lets in points off the plane or on moved
        # objects, and seen from above tilt and sideways translation trade off (at 5 m, 1 degree of
        # tilt is 9 cm): a second, tight RANSAC on the planar PnP keeps only the points that agree
        # to about a pixel, then Levenberg-Marquardt refines on those.
        ok, rvec, tvec, pnp_inliers = cv2.solvePnPRansac(
            object_points, image_points, self.camera.camera_matrix, no_distortion,
            iterationsCount=500, reprojectionError=config.pnp_threshold_px, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP,
        )  # fmt: skip
        if not ok or pnp_inliers is None or len(pnp_inliers) < config.min_inliers:
            found = 0 if pnp_inliers is None else len(pnp_inliers)
            return _rejected(f"planar PnP: {found} points agree < {config.min_inliers}", matches=matches, inliers=inliers)
        keep = pnp_inliers.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(object_points[keep], image_points[keep], self.camera.camera_matrix,
                                          no_distortion, rvec, tvec, _REFINE_CRITERIA)  # fmt: skip
        projected, _ = cv2.projectPoints(object_points[keep], rvec, tvec, self.camera.camera_matrix, no_distortion)
        residuals = np.linalg.norm(projected.reshape(-1, 2) - image_points[keep], axis=1)
        reprojection = float(np.sqrt(np.mean(residuals**2)))
        current_pose = rvec_tvec_to_camera_to_world(rvec, tvec)
        fields = {"matches": matches, "inliers": inliers, "reprojection_px": reprojection}
        if reprojection > config.max_reprojection_px:
            return _rejected(f"reprojection {reprojection:.2f} px > {config.max_reprojection_px}", **fields)
        if current_pose[2, 3] <= 0:
            return _rejected("pose below the ground plane", **fields)
        if current_altitude_m is not None and abs(current_pose[2, 3] - current_altitude_m) > config.max_altitude_error_m:
            return _rejected(f"height {current_pose[2, 3]:.2f} m disagrees with the altitude {current_altitude_m:.2f} m", **fields)
        relative = np.linalg.inv(keyframe_pose) @ current_pose
        return Verification(True, "ok", relative=relative, current_pose=current_pose, **fields)
