"""The seed-000 localization system: visual odometry corrected by Siamese loop closures against a keyframe map.

Per frame of a flight (see docs/localization.md):

1. **Odometry.** :class:`vloc_runtime.odometry.VisualOdometry` measures the motion since its
   reference frame (metric scale from the altitude).
2. **Correction bookkeeping.** The motion goes into the corrector
   (:mod:`vloc_runtime.loop_correction`): ``none``, ``reset`` or the GTSAM ``graph``. An
   integrated VO step becomes a factor from the VO's reference frame to this frame; a
   degenerate one (no motion measured) a weak factor from the previous frame.
3. **Query** (not with ``none``), every ``csr_m`` metres of VO-estimated travel (the frame
   nearest each CSR mark):
   the frame's Siamese embedding is searched in the map (``search_k`` nearest keyframes);
   candidates farther than ``search_radius_m`` from the current corrected position are
   dropped (the drift between two corrections is bounded, so a match across the map is a
   false one), so are those above the distance threshold. The best ``top_k`` survivors are
   verified in embedding-distance order (:mod:`vloc_runtime.place_verification`); the first
   that passes gives the camera's metric pose. With ``refine`` (default) the keyframe nearest
   that pose is verified as well (it overlaps the frame most, so its pose is the more precise)
   and replaces the first if it passes. The result becomes a loop constraint at the metric pose
   (keyframe pose composed with the verified relative pose). Without verification the best survivor is accepted and the
   constraint is the keyframe's own pose.
4. **Re-anchoring.** After an accepted loop the odometry continues from the corrected pose
   (``VisualOdometry.set_pose``), in both ``reset`` and ``graph`` modes.

Outputs per frame: the VO-alone pose (the VO's own motion integrated from the initial pose,
never corrected), the corrected pose (online: uses frames <= t only), the odometry step and,
on query frames, a :class:`LoopEvent`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from vloc_runtime.embedding import embedding_distance
from vloc_runtime.errors import InputError
from vloc_runtime.loop_correction import CORRECTIONS, GraphNoise, LoopConstraint, make_corrector
from vloc_runtime.place_verification import Features, PlaceVerifier, Verification

# Statuses after which H1's odometry restarts its reference at the current frame (the others keep it).
_RESTARTING = ("init", "ok", "few_tracks", "few_inliers", "no_solution")

LOOP_COLUMNS = (
    "frame", "image", "timestamp", "travelled_m", "candidates", "keyframe", "keyframe_image", "embedding_distance",
    "matches", "inliers", "reprojection_px", "verified", "accepted", "reason", "correction_m",
)  # fmt: skip


@dataclass(frozen=True)
class LocalizationConfig:
    """How often to query, which candidates to consider, and how to correct."""

    correction: str = "graph"
    csr_m: float = 0.5
    search_k: int = 20
    top_k: int = 3
    search_radius_m: float | None = 3.0
    distance_threshold: float = math.inf
    verify: bool = True
    refine: bool = True
    noise: GraphNoise = field(default_factory=GraphNoise)

    def __post_init__(self) -> None:
        if self.correction not in CORRECTIONS:
            raise InputError(f"correction {self.correction!r}: expected one of {', '.join(CORRECTIONS)}")
        if not (math.isfinite(self.csr_m) and self.csr_m > 0):
            raise InputError(f"CSR {self.csr_m!r}: expected a positive number of metres")
        if self.search_k < 1 or self.top_k < 1:
            raise InputError(f"search_k {self.search_k} and top_k {self.top_k}: expected positive integers")
        if self.search_radius_m is not None and not self.search_radius_m > 0:
            raise InputError(f"search radius {self.search_radius_m!r}: expected a positive number of metres (or none)")
        if math.isnan(self.distance_threshold):
            raise InputError("distance threshold is NaN: the model carries none; pass one")


@dataclass(frozen=True)
class LoopEvent:
    """One query: what the map answered, what verification said, and what the correction did."""

    frame: int
    image: str
    timestamp: float
    travelled_m: float
    candidates: int
    keyframe: int = -1
    keyframe_image: str = ""
    embedding_distance: float = math.nan
    verification: Verification | None = None
    accepted: bool = False
    reason: str = ""
    correction_m: float = 0.0
    position: tuple[float, float, float] = (math.nan, math.nan, math.nan)

    def row(self) -> list[str]:
        check = self.verification

        def number(value: float, digits: int = 6) -> str:
            return "" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"

        return [
            str(self.frame), self.image, f"{self.timestamp:.6f}", f"{self.travelled_m:.4f}", str(self.candidates),
            str(self.keyframe), self.keyframe_image, number(self.embedding_distance),
            str(check.matches) if check else "", str(check.inliers) if check else "",
            number(check.reprojection_px, 4) if check else "", str(int(bool(check and check.accepted))),
            str(int(self.accepted)), self.reason, f"{self.correction_m:.4f}",
        ]  # fmt: skip


@dataclass(frozen=True)
class FrameResult:
    frame: int
    timestamp: float
    step: object  # vloc_runtime.odometry.OdometryStep
    vo_pose: np.ndarray
    corrected_pose: np.ndarray
    loop: LoopEvent | None


@dataclass
class CostCounters:
    """CPU seconds (``time.process_time``) spent in each part, and how often each ran."""

    odometry_s: float = 0.0
    embedding_s: float = 0.0
    search_s: float = 0.0
    verification_s: float = 0.0
    correction_s: float = 0.0
    queries: int = 0
    verifications: int = 0

    def as_dict(self) -> dict[str, float]:
        total = self.odometry_s + self.embedding_s + self.search_s + self.verification_s + self.correction_s
        return {
            "cpu_s_odometry": self.odometry_s, "cpu_s_embedding": self.embedding_s, "cpu_s_search": self.search_s,
            "cpu_s_verification": self.verification_s, "cpu_s_correction": self.correction_s, "cpu_s_total": total,
            "network_calls": self.queries, "verifications": self.verifications,
        }  # fmt: skip


class LocalizationSystem:
    """VO + keyframe map + verification + correction, one frame at a time.

    ``odometry``: a :class:`~vloc_runtime.odometry.VisualOdometry` whose initial pose is set;
    ``embed``: image -> embedding (a :class:`~vloc_runtime.embedding.SiameseEmbedder`);
    ``keyframe_map``: a :class:`~vloc_runtime.keyframe_map.KeyframeMap`; ``keyframe_image``:
    keyframe index -> its BGR image (for verification); ``altitude_at``: timestamp -> the
    scale source's altitude (a sanity check of verified poses), or None.
    """

    def __init__(
        self,
        odometry,
        embed: Callable[[np.ndarray], np.ndarray],
        keyframe_map,
        keyframe_image: Callable[[int], np.ndarray] | None,
        verifier: PlaceVerifier | None,
        config: LocalizationConfig = LocalizationConfig(),
        altitude_at: Callable[[float], float] | None = None,
    ):
        if config.verify and (verifier is None or keyframe_image is None):
            raise InputError("verification is on but no verifier / keyframe images were given")
        if len(keyframe_map.image_ids) == 0:
            raise InputError("the keyframe map is empty")
        self.odometry = odometry
        self.embed = embed
        self.map = keyframe_map
        self.keyframe_image = keyframe_image
        self.verifier = verifier
        self.config = config
        self.altitude_at = altitude_at
        self.corrector = make_corrector(config.correction, config.noise)
        self.costs = CostCounters()
        self._map_positions = np.asarray(keyframe_map.positions, dtype=np.float64)
        self._map_poses = np.asarray(keyframe_map.poses, dtype=np.float64)
        self._keyframe_features: dict[int, Features] = {}
        self._frame = -1
        self._vo_pose: np.ndarray | None = None
        self._reference_frame = 0
        self._travelled = 0.0
        self._next_query = config.csr_m

    def _features_of_keyframe(self, index: int) -> Features:
        if index not in self._keyframe_features:
            self._keyframe_features[index] = self.verifier.features(self.keyframe_image(index))
        return self._keyframe_features[index]

    def process(self, image_bgr: np.ndarray, timestamp: float, name: str = "") -> FrameResult:
        """Run one frame through odometry, (maybe) a map query, and the correction."""
        self._frame += 1
        frame = self._frame
        clock = time.process_time()
        before = self.odometry.pose
        step = self.odometry.process(image_bgr, timestamp)
        self.costs.odometry_s += time.process_time() - clock
        motion = np.linalg.inv(before) @ step.pose

        clock = time.process_time()
        if frame == 0:
            self._vo_pose = step.pose.copy()
            corrected = self.corrector.start(step.pose)
        else:
            self._vo_pose = self._vo_pose @ motion
            if step.status == "ok":
                corrected = self.corrector.add_odometry(step.relative, True, self._reference_frame)
            else:
                corrected = self.corrector.add_odometry(motion, False)
        # The frame the odometry's next measurement starts from: its own record when it keeps one.
        reference = int(getattr(step, "reference_frame", -1))
        if reference >= 0:
            self._reference_frame = reference
        elif step.status in _RESTARTING:
            self._reference_frame = frame
        self.costs.correction_s += time.process_time() - clock

        step_length = float(np.linalg.norm(motion[:3, 3])) if frame else 0.0
        self._travelled += step_length
        event = None
        # Without a correction there is nothing to query for: ``none`` is the VO alone, at its cost.
        due = self.config.correction != "none" and self._travelled + step_length / 2 >= self._next_query
        if frame > 0 and due:
            while self._next_query <= self._travelled + step_length / 2:
                self._next_query += self.config.csr_m
            event = self._query(frame, image_bgr, timestamp, name, corrected)
            if event.accepted:
                corrected = self.corrector.pose
                self.odometry.set_pose(corrected)
        return FrameResult(frame, float(timestamp), step, self._vo_pose.copy(), corrected.copy(), event)

    def _query(self, frame: int, image_bgr: np.ndarray, timestamp: float, name: str, estimate: np.ndarray) -> LoopEvent:
        config = self.config
        self.costs.queries += 1
        clock = time.process_time()
        embedding = self.embed(image_bgr)
        self.costs.embedding_s += time.process_time() - clock
        clock = time.process_time()
        matches = self.map.search(embedding, k=min(config.search_k, len(self.map.image_ids)))
        candidates = []
        for match in matches:
            if match.distance > config.distance_threshold:
                continue
            if config.search_radius_m is not None:
                offset = self._map_positions[match.index, :2] - estimate[:2, 3]
                if float(np.hypot(*offset)) > config.search_radius_m:
                    continue
            candidates.append(match)
        candidates = candidates[: config.top_k]
        self.costs.search_s += time.process_time() - clock
        base = {"frame": frame, "image": name, "timestamp": float(timestamp), "travelled_m": self._travelled,
                "candidates": len(candidates), "position": tuple(float(v) for v in estimate[:3, 3])}  # fmt: skip
        if not candidates:
            best = matches[0] if matches else None
            reason = "no keyframe within the threshold and radius" if best else "empty map answer"
            return LoopEvent(**base, keyframe=best.index if best else -1, keyframe_image=self._image_id(best),
                             embedding_distance=best.distance if best else math.nan, reason=reason)  # fmt: skip
        chosen, verification = candidates[0], None
        if config.verify:
            clock = time.process_time()
            current = self.verifier.features(image_bgr)
            altitude = self.altitude_at(timestamp) if self.altitude_at is not None else None
            for candidate in candidates:
                self.costs.verifications += 1
                check = self.verifier.verify(current, self._features_of_keyframe(candidate.index),
                                             self._map_poses[candidate.index], altitude)  # fmt: skip
                if verification is None or check.accepted:
                    chosen, verification = candidate, check
                if check.accepted:
                    break
            if verification.accepted and config.refine:
                chosen, verification = self._refine(chosen, verification, current, altitude, embedding)
            self.costs.verification_s += time.process_time() - clock
            if not verification.accepted:
                return LoopEvent(**base, keyframe=chosen.index, keyframe_image=self._image_id(chosen),
                                 embedding_distance=chosen.distance, verification=verification,
                                 reason=f"verification: {verification.reason}")  # fmt: skip
        relative = verification.relative if verification is not None else None
        constraint = LoopConstraint(frame, chosen.index, self._map_poses[chosen.index], relative)
        clock = time.process_time()
        corrected = self.corrector.add_loop(constraint)
        self.costs.correction_s += time.process_time() - clock
        moved = float(np.linalg.norm(corrected[:3, 3] - estimate[:3, 3]))
        reason = "verified loop" if relative is not None else "embedding match (unverified)"
        return LoopEvent(**base, keyframe=chosen.index, keyframe_image=self._image_id(chosen),
                         embedding_distance=chosen.distance, verification=verification, accepted=True,
                         reason=reason, correction_m=moved)  # fmt: skip

    def _refine(self, chosen, verification: Verification, current: Features, altitude: float | None,
                embedding: np.ndarray):  # fmt: skip
        """Re-verify against the keyframe nearest the verified position, if another: it overlaps most.

        The embedding's best keyframe can be a metre or two from the camera (a neighbour seen
        with less overlap, so a less precise pose); the verified pose says which keyframe was
        taken closest to here. Its pose replaces the first only if it verifies too.
        """
        offsets = self._map_positions[:, :2] - verification.current_pose[:2, 3]
        nearest = int(np.argmin(np.einsum("ij,ij->i", offsets, offsets)))
        if nearest == chosen.index:
            return chosen, verification
        self.costs.verifications += 1
        check = self.verifier.verify(current, self._features_of_keyframe(nearest), self._map_poses[nearest], altitude)
        if not check.accepted:
            return chosen, verification
        stored = getattr(self.map, "embeddings", None)
        distance = math.nan if stored is None else float(embedding_distance(embedding, stored[nearest], self.map.distance)[0])
        return type(chosen)(nearest, self.map.image_ids[nearest], distance), check

    def _image_id(self, match) -> str:
        return "" if match is None else str(self.map.image_ids[match.index])
