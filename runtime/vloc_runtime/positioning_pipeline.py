"""Detector + PnP over frames: the stage-by-stage pipeline and its two-thread (pipelined) runner."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vloc_runtime.marker_observations import MarkerObservation, observations_from_detections
from vloc_runtime.positioning import MarkerPositioner, PoseEstimate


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
