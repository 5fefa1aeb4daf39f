"""Loop correction: turn accepted loop closures into a corrected camera trajectory, online.

A *loop constraint* says "at frame t the camera was at ``keyframe_pose @ relative``", where
``keyframe_pose`` is a georeferenced keyframe of the learning pass and ``relative`` the
keyframe-to-current motion recovered by place verification (or ``None`` when the loop was
accepted on the embedding alone; then the measured pose is the keyframe's own pose).

Three correctors share one interface (``start``, ``add_odometry``, ``add_loop``); each returns
the corrected pose of the frame just processed, using only frames <= t (online):

- ``none``: the visual odometry as it is.
- ``reset`` (seed 000's): on a loop, the pose jumps to the measured pose and the odometry
  continues from there.
- ``graph``: a GTSAM Pose3 pose graph solved incrementally with ISAM2 -- a tight prior on the
  first pose, a ``BetweenFactorPose3`` per VO step, and a ``PriorFactorPose3`` on frame t for
  each loop (the keyframe poses are fixed, so this is the same as a between factor to a fixed
  keyframe variable). Loop factors use a robust noise model (Cauchy by default) so that one
  false loop, far from where the odometry says the camera is, gets almost no weight.
  A VO step's factor joins the frame the motion was measured from (the odometry's reference
  frame, which may lie several frames back after degenerate steps) to the new frame. A
  degenerate VO step (no motion measured; the odometry held its pose) still gets a between
  factor from the previous frame -- the motion the VO integrated for it, i.e. none -- with a
  weak noise model (1 m, 30 deg), which keeps the graph connected and lets the next measured
  step or loop place the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vloc_runtime.errors import InputError, MissingDependencyError

CORRECTIONS = ("none", "reset", "graph")
ROBUST_KERNELS = ("cauchy", "huber", "geman_mcclure", "none")


@dataclass(frozen=True)
class LoopConstraint:
    """A loop closure accepted at ``frame`` against keyframe ``keyframe`` of the map."""

    frame: int
    keyframe: int
    keyframe_pose: np.ndarray
    relative: np.ndarray | None = None

    @property
    def measured_pose(self) -> np.ndarray:
        """Camera-to-world pose of the current frame the loop implies."""
        pose = np.asarray(self.keyframe_pose, dtype=np.float64)
        return pose @ self.relative if self.relative is not None else pose.copy()

    @property
    def verified(self) -> bool:
        return self.relative is not None


@dataclass(frozen=True)
class GraphNoise:
    """Standard deviations of the pose-graph factors (metres and degrees, per axis)."""

    # 10 % of the flights' 0.5 m step: loose enough that a VO with a scale error of that size
    # does not hold the online estimate away from the loops (docs/localization.md).
    odometry_m: float = 0.05
    odometry_deg: float = 1.0
    degenerate_m: float = 1.0
    degenerate_deg: float = 30.0
    verified_loop_m: float = 0.05
    verified_loop_deg: float = 2.0
    # Unverified loops say only "near this keyframe": the localization pass flies up to LSR/2
    # along and 0.15 m across the learning path, so the position is known to a few decimetres.
    unverified_loop_m: float = 0.2
    unverified_loop_deg: float = 10.0
    robust: str = "cauchy"
    robust_parameter: float = 5.0


def _check_pose(pose: np.ndarray, what: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise InputError(f"{what}: expected a finite 4x4 pose matrix, got shape {pose.shape}")
    return pose


class NoCorrection:
    """The odometry unchanged: pose_t = pose_{t-1} @ motion_t."""

    mode = "none"

    def __init__(self) -> None:
        self._pose: np.ndarray | None = None
        self.frames = 0

    def start(self, initial_pose: np.ndarray) -> np.ndarray:
        self._pose = _check_pose(initial_pose, "initial pose").copy()
        self.frames = 1
        return self._pose.copy()

    def _require_started(self) -> np.ndarray:
        if self._pose is None:
            raise InputError("corrector used before start(initial_pose)")
        return self._pose

    def add_odometry(self, motion: np.ndarray, reliable: bool = True, since: int | None = None) -> np.ndarray:
        """Append one frame; returns its corrected pose.

        ``motion`` = T_since^-1 T_this, measured from frame ``since`` (default: the previous
        frame). The frames between ``since`` and this one were degenerate VO steps that held
        the pose of ``since`` (or a loop re-anchored it), so the motion applies to the pose now
        held: pose_t = pose_{t-1} @ motion.
        """
        self._pose = self._require_started() @ _check_pose(motion, "odometry motion")
        self.frames += 1
        return self._pose.copy()

    def add_loop(self, constraint: LoopConstraint) -> np.ndarray:
        self._require_started()
        return self._pose.copy()

    @property
    def pose(self) -> np.ndarray:
        return self._require_started().copy()


class ResetCorrector(NoCorrection):
    """Seed 000's correction: snap to the loop's measured pose and carry on from it."""

    mode = "reset"

    def add_loop(self, constraint: LoopConstraint) -> np.ndarray:
        self._require_started()
        if constraint.frame != self.frames - 1:
            raise InputError(f"reset: a loop for frame {constraint.frame} arrived at frame {self.frames - 1}")
        self._pose = _check_pose(constraint.measured_pose, "loop pose")
        return self._pose.copy()


def _import_gtsam():
    try:
        import gtsam
    except ImportError as error:
        raise MissingDependencyError(
            f"--correction graph needs GTSAM ({error}); install it with: pip install vloc-runtime[graph]"
        ) from None
    return gtsam


class PoseGraphCorrector:
    """Online GTSAM pose graph (ISAM2): odometry between factors, robust loop priors.

    The pose reported for frame t is ISAM2's estimate of x_t right after frame t's factors
    (its odometry step and, if any, its loop) were added: it uses no later frame.
    """

    mode = "graph"

    def __init__(self, noise: GraphNoise = GraphNoise(), relinearize_iterations: int = 3):
        if noise.robust not in ROBUST_KERNELS:
            raise InputError(f"robust kernel {noise.robust!r}: expected one of {', '.join(ROBUST_KERNELS)}")
        self.gtsam = _import_gtsam()
        self.noise = noise
        self.relinearize_iterations = relinearize_iterations
        params = self.gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.001)
        params.relinearizeSkip = 1
        self.isam = self.gtsam.ISAM2(params)
        self.frames = 0
        self._estimate: np.ndarray | None = None
        self._odometry = self._diagonal(noise.odometry_deg, noise.odometry_m)
        self._degenerate = self._diagonal(noise.degenerate_deg, noise.degenerate_m)
        self._loop = {
            True: self._robust(self._diagonal(noise.verified_loop_deg, noise.verified_loop_m)),
            False: self._robust(self._diagonal(noise.unverified_loop_deg, noise.unverified_loop_m)),
        }

    def _diagonal(self, sigma_deg: float, sigma_m: float):
        # Pose3's tangent space is (rotation, translation).
        sigmas = np.array([math.radians(sigma_deg)] * 3 + [sigma_m] * 3)
        return self.gtsam.noiseModel.Diagonal.Sigmas(sigmas)

    def _robust(self, base):
        estimators = self.gtsam.noiseModel.mEstimator
        kernel = {"cauchy": estimators.Cauchy, "huber": estimators.Huber, "geman_mcclure": estimators.GemanMcClure}
        if self.noise.robust == "none":
            return base
        return self.gtsam.noiseModel.Robust.Create(kernel[self.noise.robust].Create(self.noise.robust_parameter), base)

    @staticmethod
    def _key(frame: int) -> int:
        return int(frame)

    def _solve(self, graph, values, iterations: int = 1) -> np.ndarray:
        self.isam.update(graph, values)
        for _ in range(iterations - 1):
            self.isam.update()
        self._estimate = self.isam.calculateEstimatePose3(self._key(self.frames - 1)).matrix()
        return self._estimate.copy()

    def start(self, initial_pose: np.ndarray) -> np.ndarray:
        initial_pose = _check_pose(initial_pose, "initial pose")
        graph, values = self.gtsam.NonlinearFactorGraph(), self.gtsam.Values()
        anchor = self.gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4] * 6))
        graph.add(self.gtsam.PriorFactorPose3(self._key(0), self.gtsam.Pose3(initial_pose), anchor))
        values.insert(self._key(0), self.gtsam.Pose3(initial_pose))
        self.frames = 1
        return self._solve(graph, values)

    def _require_started(self) -> np.ndarray:
        if self._estimate is None:
            raise InputError("corrector used before start(initial_pose)")
        return self._estimate

    def add_odometry(self, motion: np.ndarray, reliable: bool = True, since: int | None = None) -> np.ndarray:
        """A between factor from frame ``since`` (default: the previous frame) to a new frame; its online estimate."""
        self._require_started()
        motion = _check_pose(motion, "odometry motion")
        since = self.frames - 1 if since is None else int(since)
        if not 0 <= since < self.frames:
            raise InputError(f"graph: odometry since frame {since}, but frames 0..{self.frames - 1} exist")
        graph, values = self.gtsam.NonlinearFactorGraph(), self.gtsam.Values()
        noise = self._odometry if reliable else self._degenerate
        key_since, key_this = self._key(since), self._key(self.frames)
        graph.add(self.gtsam.BetweenFactorPose3(key_since, key_this, self.gtsam.Pose3(motion), noise))
        origin = self._estimate if since == self.frames - 1 else self.isam.calculateEstimatePose3(key_since).matrix()
        values.insert(key_this, self.gtsam.Pose3(origin @ motion))
        self.frames += 1
        return self._solve(graph, values)

    def add_loop(self, constraint: LoopConstraint) -> np.ndarray:
        self._require_started()
        if constraint.frame != self.frames - 1:
            raise InputError(f"graph: a loop for frame {constraint.frame} arrived at frame {self.frames - 1}")
        graph = self.gtsam.NonlinearFactorGraph()
        measured = self.gtsam.Pose3(_check_pose(constraint.measured_pose, "loop pose"))
        graph.add(self.gtsam.PriorFactorPose3(self._key(constraint.frame), measured, self._loop[constraint.verified]))
        return self._solve(graph, self.gtsam.Values(), self.relinearize_iterations)

    @property
    def pose(self) -> np.ndarray:
        return self._require_started().copy()

    def smoothed(self) -> np.ndarray:
        """(N, 4, 4) estimate of every frame given all factors so far (offline, for inspection)."""
        estimate = self.isam.calculateEstimate()
        return np.stack([estimate.atPose3(self._key(frame)).matrix() for frame in range(self.frames)])


def make_corrector(mode: str, noise: GraphNoise = GraphNoise()) -> NoCorrection | ResetCorrector | PoseGraphCorrector:
    """The corrector for ``mode`` (one of :data:`CORRECTIONS`)."""
    if mode == "none":
        return NoCorrection()
    if mode == "reset":
        return ResetCorrector()
    if mode == "graph":
        return PoseGraphCorrector(noise)
    raise InputError(f"correction {mode!r}: expected one of {', '.join(CORRECTIONS)}")
