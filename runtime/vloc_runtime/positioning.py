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
Levenberg-Marquardt refinement (``solvePnPRefineLM``). Markers with squares are checked
against each other (a consensus of the pose of all markers and of single markers: a wrong
class id, a covered corner or a misfitted square puts a marker out); with box centres only,
RANSAC (AP3P minimal samples, 5 or more markers) and a leave-one-out check (3 or more) do
that job. The keypoint stage (:meth:`MarkerPositioner.frame_keypoints`) and the PnP stage
(:meth:`MarkerPositioner.solve_frame`) can run separately (``positioning_pipeline``).

Degenerate frames get a status and no pose; the caller goes on with the next frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, Marker
from vloc_runtime.geometry import rotation_to_quaternion

# The marker image processing, the printed patterns and the observations live in their own
# modules; their public names are re-exported here, where callers have always found them.
from vloc_runtime.marker_observations import (
    MarkerObservation,
    observations_from_detections,
    read_marker_labels,
)
from vloc_runtime.marker_patterns import decode_corner_shift, decode_marker, read_marker_patterns
from vloc_runtime.marker_square import diagonal_intersection, refine_marker_quad, signed_area

__all__ = [
    "KEYPOINT_MODES", "STATUSES", "MarkerObservation", "MarkerPositioner", "PoseEstimate", "are_collinear",
    "are_coplanar", "camera_centre", "decode_corner_shift", "decode_marker", "diagonal_intersection", "localisation_rates",
    "observations_from_detections", "read_marker_labels", "read_marker_patterns", "refine_marker_quad",
]  # fmt: skip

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


@dataclass(frozen=True)
class MarkerKeypoints:
    """One marker's image points: its centre and, when its square was found, its 4 corners."""

    marker: Marker
    centre: np.ndarray  # (2,)
    corners: np.ndarray | None  # (4, 2) clockwise on screen, first corner unknown (refined) or known (labels)
    corners_ordered: bool


@dataclass
class FrameKeypoints:
    """One frame's keypoints, the output of :meth:`MarkerPositioner.frame_keypoints` and the input of the solver.

    ``status`` is set when the frame ends before PnP (no markers, only unknown ids).
    """

    points: list[MarkerKeypoints]
    unknown_marker_ids: list[int]
    note: str = ""
    status: str | None = None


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
        consensus_hypotheses: int = 4,
        verified_below_score: float | None = None,
        min_markers: int = 1,
    ):
        if keypoints not in KEYPOINT_MODES:
            raise InputError(f"keypoints {keypoints!r}: expected one of {', '.join(KEYPOINT_MODES)}")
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
        # How many single-marker poses (largest markers first) the consensus tries besides the pose of all.
        self.consensus_hypotheses = consensus_hypotheses
        # Detections scoring below this count only when their printed bits name a marker (refined
        # keypoints with patterns): a detector run at a low threshold then finds faint markers
        # without letting its false boxes in. None: every detection counts.
        if verified_below_score is not None and not (self.patterns and identify_markers and keypoints == "refined"):
            raise InputError("verified_below_score needs refined keypoints, marker patterns and ids read from them")
        self.verified_below_score = verified_below_score
        # A pose from markers with corners needs this many of them agreeing: one square gives a pose
        # (its bits fix the corner order) but a weak one, centimetres to metres off when it is small
        # or seen nearly head-on (the two IPPE solutions are then alike).
        if min_markers < 1:
            raise InputError(f"min_markers {min_markers}: expected at least 1")
        self.min_markers = min_markers
        # One square's two IPPE poses closer than this (px RMS) are a coin toss: no pose from it alone.
        self.ambiguity_px = 0.5
        self._matrix = np.asarray(camera.camera_matrix, dtype=np.float64)
        self._distortion = np.asarray(camera.distortion_coefficients, dtype=np.float64).reshape(-1, 1)

    # ---- keypoints -------------------------------------------------------------------

    def _without_weak_duplicates(self, observations: Sequence[MarkerObservation]) -> list[MarkerObservation]:
        """Below ``verified_below_score``: drop boxes over a stronger box (IoU > 0.5, any class), the same marker again."""
        if self.verified_below_score is None or len(observations) < 2:
            return list(observations)
        from vloc_runtime.detection import box_iou

        order = sorted(range(len(observations)), key=lambda i: -observations[i].score)
        boxes = np.array([o.box_xyxy for o in observations], dtype=np.float64).reshape(-1, 4)
        overlaps = box_iou(boxes, boxes)
        kept: list[int] = []
        for index in order:
            if observations[index].score < self.verified_below_score and kept and overlaps[index, kept].max() > 0.5:
                continue
            kept.append(index)
        return [observations[i] for i in sorted(kept)]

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
    ) -> MarkerKeypoints:
        """``square``: the refined square and corner shift :meth:`_identify` found (None: not looked for yet)."""
        marker = self.markers[observation.marker_id]
        box = np.asarray(observation.box_xyxy, dtype=np.float64)
        box_centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
        if self.keypoints == "label-corners":
            if observation.keypoints is None:
                raise InputError(
                    "keypoints='label-corners' needs observations with keypoints (ground-truth labels)"
                )
            keypoints = np.asarray(observation.keypoints, dtype=np.float64).reshape(5, 2)
            return MarkerKeypoints(marker, keypoints[4], keypoints[:4], True)
        if self.keypoints == "refined" and grey is not None:
            quad, shift = square if square is not None else (refine_marker_quad(grey, box, camera=self.camera), None)
            if quad is not None:
                if shift is None:
                    bits = self.patterns.get(marker.id)
                    shift = decode_corner_shift(grey, quad, bits) if bits is not None else None
                if shift is not None:
                    return MarkerKeypoints(
                        marker, diagonal_intersection(quad), np.roll(quad, -shift, axis=0), True
                    )
                return MarkerKeypoints(marker, diagonal_intersection(quad), quad, False)
        return MarkerKeypoints(marker, box_centre, None, False)

    # ---- PnP ---------------------------------------------------------------------

    def _solve(
        self, object_points: np.ndarray, image_points: np.ndarray, refine: bool = True, planar: bool | None = None
    ) -> tuple[np.ndarray, np.ndarray, str] | None:
        """Best pose for the points (camera above ground, points in front), LM-refined; None when none qualifies.

        ``refine=False`` skips Levenberg-Marquardt: enough to rank hypotheses (corner labellings,
        leave-one-out), and several times cheaper. ``planar``: whether the points are coplanar, when
        the caller knows (a subset of coplanar points is coplanar); found from the points otherwise.
        """
        planar = are_coplanar(object_points) if planar is None else planar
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

    def _flip_ambiguous(self, object_points: np.ndarray, image_points: np.ndarray) -> bool:
        """True when both IPPE poses of one planar square fit its points alike (and both are physically valid).

        A small square, or one seen nearly head-on, has two poses that reproject its corners to
        within a fraction of a pixel of each other, metres apart in camera position; the
        better-fitting one is then a coin toss. "Alike": the second RMS within twice the first,
        or under ``ambiguity_px`` (0.5 px, the size of corner noise).
        """
        try:
            count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
                object_points, image_points, self._matrix, self._distortion, flags=cv2.SOLVEPNP_IPPE
            )
        except cv2.error:
            return False
        valid = [
            float(np.asarray(errors).reshape(-1)[k])
            for k in range(count)
            if self._physically_valid(object_points, rvecs[k].reshape(3, 1), tvecs[k].reshape(3, 1))
        ]
        if len(valid) < 2:
            return False
        best, second = sorted(valid)[:2]
        return second <= max(2.0 * best, self.ambiguity_px)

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
        points: Sequence[MarkerKeypoints], shifts: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        world, image = [], []
        for marker_points, shift in zip(points, shifts):
            world.append(marker_points.marker.center.reshape(1, 3))
            image.append(marker_points.centre.reshape(1, 2))
            if marker_points.corners is not None:
                world.append(marker_points.marker.corners_world())
                image.append(np.roll(marker_points.corners, -shift, axis=0))
        return np.vstack(world).astype(np.float64), np.vstack(image).astype(np.float64)

    def _choose_corner_shifts(self, points: list[MarkerKeypoints]) -> list[int] | None:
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
        anchor = max(unordered, key=lambda i: abs(signed_area(points[i].corners)))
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
        """Pose from one frame's marker observations (``image_bgr`` is needed for ``refined`` keypoints).

        The same as ``solve_frame(frame_keypoints(observations, image_bgr))``: the two stages can be
        timed (or run on different threads) separately.
        """
        return self.solve_frame(self.frame_keypoints(observations, image_bgr))

    def frame_keypoints(
        self, observations: Sequence[MarkerObservation], image_bgr: np.ndarray | None = None
    ) -> FrameKeypoints:
        """The keypoint stage: each known marker's image points (refined squares, ids read from the bits)."""
        if not observations:
            return FrameKeypoints([], [], "no markers detected", STATUS_NO_MARKERS)
        grey = None
        if image_bgr is not None and self.keypoints == "refined":
            grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY) if image_bgr.ndim == 3 else image_bgr
        # Each observation with its refined square and shift when the ids are read from the bits
        # (the square is then found once per detection), else with None.
        if grey is not None and self.patterns and self.identify_markers:
            observations = self._without_weak_duplicates(observations)
            candidates = [self._identify(observation, grey) for observation in observations]
            if self.verified_below_score is not None:
                candidates = [
                    (observation, square)
                    for observation, square in candidates
                    if observation.score >= self.verified_below_score or square[1] is not None
                ]
            if not candidates:
                return FrameKeypoints([], [], "no detection above the score threshold or with legible bits", STATUS_NO_MARKERS)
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
            return FrameKeypoints([], unknown, note, STATUS_UNKNOWN_MARKER)
        points = [self._marker_points(by_id[i][0], grey, by_id[i][1]) for i in sorted(by_id)]
        relabelled = [f"{by_id[i][0].detected_id}->{i}" for i in sorted(by_id) if by_id[i][0].detected_id is not None]
        if relabelled:
            note = "; ".join(t for t in (note, f"marker id read from its pattern: {', '.join(relabelled)}") if t)
        return FrameKeypoints(points, unknown, note)

    def solve_frame(self, frame: FrameKeypoints) -> PoseEstimate:
        """The PnP stage: the camera pose from one frame's keypoints (:meth:`frame_keypoints`)."""
        if frame.status is not None:
            return PoseEstimate(frame.status, message=frame.note, unknown_marker_ids=frame.unknown_marker_ids)
        points, note, unknown = frame.points, frame.note, frame.unknown_marker_ids
        used = [p.marker.id for p in points]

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
        squares = [p for p in points if p.corners is not None]
        if squares and (len(squares) >= 2 or squares[0].corners_ordered) and len(squares) < len(points):
            # Markers whose square was found fix the pose to a fraction of a pixel; a box centre
            # (a detector's box, biased under oblique views) would only pull it: leave those out.
            kept = [k for k, p in enumerate(points) if p.corners is not None]
            points, shifts = [points[k] for k in kept], [shifts[k] for k in kept]
            used = [p.marker.id for p in points]
        world, image = self._correspondences(points, shifts)
        if len(world) < self.min_points:
            return degenerate(STATUS_TOO_FEW_POINTS, f"{len(world)} usable point(s), need {self.min_points}")
        if are_collinear(world):
            return degenerate(STATUS_COLLINEAR, f"the {len(points)} markers' points lie on one line")
        owners = np.concatenate([np.full(1 + (0 if p.corners is None else 4), p.marker.id) for p in points])

        if any(p.corners is not None for p in points):
            # Markers with corners: each one alone fixes a pose, so markers are checked against
            # each other (consensus) instead of points by RANSAC and markers by leave-one-out.
            if len(points) < self.min_markers:
                return degenerate(
                    STATUS_TOO_FEW_POINTS, f"{len(points)} marker(s), need {self.min_markers} (min_markers)"
                )
            found = self._marker_consensus(points, world, image, owners)
            if found is None:
                if self.min_markers > 1:
                    return degenerate(STATUS_INCONSISTENT, f"no {self.min_markers} markers agree on a pose")
                return degenerate(STATUS_PNP_FAILED, "no pose from any marker or from all of them")
            inlier_mask, solved = found
            used = [i for i in used if inlier_mask[owners == i].any()]
            method_prefix = "consensus+" if not inlier_mask.all() else ""
        else:
            found = self._centres_with_outlier_checks(points, world, image, owners, used)
            if isinstance(found, PoseEstimate):
                return degenerate(found.status, found.message)
            inlier_mask, solved, used, method_prefix = found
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

    def _marker_consensus(
        self, points: list[MarkerKeypoints], world: np.ndarray, image: np.ndarray, owners: np.ndarray
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, str]] | None:
        """(inlier point mask, LM-refined pose) of the largest set of markers that agree on one pose.

        Hypotheses: the pose of all points, then the pose of each of up to ``consensus_hypotheses``
        markers with corners alone (largest first, only markers outside the best set so far: one
        inside it leads back to it). Each is re-solved from the markers it explains (every point
        of a marker within ``outlier_marker_px``) until that set stops changing; the set with the
        most markers wins (then the lower RMS); the search stops once every marker agrees. The
        usual frame, whose markers agree, costs two solves and two projections of all points,
        however many markers it has. A marker whose corners are wrong (cut by the image border,
        partly covered, misread) disagrees with the others and is left out.
        """
        marker_ids = np.array([p.marker.id for p in points])
        blocks = owners[:, None] == marker_ids[None, :]  # (points, markers)
        planar = are_coplanar(world)  # every subset of coplanar points is coplanar too: decided once
        with_corners = [k for k, p in enumerate(points) if p.corners is not None]
        by_size = sorted(with_corners, key=lambda k: -abs(signed_area(points[k].corners)))
        best: tuple[int, float, np.ndarray, tuple, int] | None = None
        tried = 0
        for hypothesis in [None, *by_size]:
            if hypothesis is None:
                start = np.ones(len(world), dtype=bool)
            elif best is not None and best[2][blocks[:, hypothesis]].all():
                continue  # a marker of the best set so far would lead back to that set
            elif tried >= self.consensus_hypotheses:
                break
            else:
                start = blocks[:, hypothesis]
                tried += 1
            if start.sum() < self.min_points:
                continue
            solved = self._solve(world[start], image[start], refine=False, planar=planar)
            mask = None  # the markers that agree with ``solved`` (which was solved from them)
            for _ in range(4):
                if solved is None:
                    break
                residual = np.linalg.norm(self._project(world, solved[0], solved[1]) - image, axis=1)
                worst_per_marker = np.where(blocks, residual[:, None], 0.0).max(axis=0)
                inliers = blocks[:, worst_per_marker <= self.outlier_marker_px].any(axis=1)
                if inliers.sum() < self.min_points or are_collinear(world[inliers]):
                    break
                if mask is not None and np.array_equal(inliers, mask):
                    break
                mask, solved = inliers, self._solve(world[inliers], image[inliers], refine=False, planar=planar)
            if solved is None or mask is None:
                continue
            members = blocks[mask].any(axis=0)
            count = int(members.sum())
            if count < self.min_markers:
                continue
            if count == 1 and not points[int(np.argmax(members))].corners_ordered:
                continue  # one square whose first corner is unknown: 4 poses fit it equally well
            if count == 1 and self._flip_ambiguous(world[mask], image[mask]):
                continue  # one square whose two IPPE poses fit alike (small, or seen head-on)
            # More markers first; then more markers whose corner order was read (bits, labels), not guessed.
            ordered = sum(points[k].corners_ordered for k in np.nonzero(members)[0])
            rms = self._reprojection_rms(world[mask], image[mask], solved[0], solved[1])
            if best is None or (count, ordered, -rms) > (best[0], best[4], -best[1]):
                best = (count, rms, mask, solved, ordered)
            if best[0] == len(points):
                break  # every marker agrees: nothing left to find
        if best is None:
            return None
        mask = best[2]
        final = self._solve(world[mask], image[mask], planar=planar)
        return (mask, final) if final is not None else None

    def _centres_with_outlier_checks(
        self, points: list[MarkerKeypoints], world: np.ndarray, image: np.ndarray, owners: np.ndarray, used: list[int]
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, str], list[int], str] | PoseEstimate:
        """One point per marker (box centres): RANSAC from ``ransac_min_markers`` on, then leave-one-out.

        Returns (inlier mask, pose, markers used, method prefix), or a PoseEstimate with the failure status.
        """
        inlier_mask = np.ones(len(world), dtype=bool)
        method_prefix = ""
        if len(points) >= self.ransac_min_markers:
            inlier_mask, used = self._ransac_markers(points, [0] * len(points), world, image)
            method_prefix = "RANSAC+"
            if inlier_mask is None:
                return PoseEstimate(STATUS_PNP_FAILED, message="RANSAC found no consistent marker set")
        world_in, image_in = world[inlier_mask], image[inlier_mask]
        if len(world_in) < self.min_points or are_collinear(world_in):
            return PoseEstimate(STATUS_TOO_FEW_POINTS, message="too few consistent points after RANSAC")
        solved = self._solve(world_in, image_in)
        if solved is None:
            return PoseEstimate(STATUS_PNP_FAILED, message="solvePnP found no solution")
        # A marker that disagrees with the others (a misread box) is dropped and the pose solved
        # again, also below the RANSAC count: each marker is checked against the pose of all the
        # others (leave one out).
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
        return inlier_mask, solved, used, method_prefix

    def _ransac_markers(
        self, points: list[MarkerKeypoints], shifts: list[int], world: np.ndarray, image: np.ndarray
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


def localisation_rates(estimates: Sequence[PoseEstimate], localisable: Sequence[bool] | None = None) -> dict:
    """Localised share of all frames and, given which frames are localisable, of those; failures by status.

    ``localisable`` (one flag per frame, e.g. ``marker_observations.localisable_mask`` of the
    ground-truth labels) marks the frames that show enough markers whole to be solved.
    """
    if localisable is not None and len(localisable) != len(estimates):
        raise InputError(f"{len(localisable)} localisable flags for {len(estimates)} frames")

    def counts(selected: list[PoseEstimate]) -> dict[str, int]:
        found = {status: sum(e.status == status for e in selected) for status in STATUSES}
        return {status: count for status, count in found.items() if count}

    rates: dict = {
        "frames": len(estimates),
        "localised": sum(e.ok for e in estimates),
        "localised_share": sum(e.ok for e in estimates) / len(estimates) if estimates else math.nan,
        "status_counts": counts(list(estimates)),
    }
    if localisable is not None:
        chosen = [e for e, flag in zip(estimates, localisable) if flag]
        rates.update(
            localisable_frames=len(chosen),
            localised_localisable=sum(e.ok for e in chosen),
            localised_share_localisable=sum(e.ok for e in chosen) / len(chosen) if chosen else math.nan,
            status_counts_localisable=counts(chosen),
            status_counts_other=counts([e for e, flag in zip(estimates, localisable) if not flag]),
        )
    return rates
