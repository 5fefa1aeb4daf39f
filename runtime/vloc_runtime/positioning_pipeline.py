"""Detector + PnP over frames: the stage-by-stage pipeline and its two-thread (pipelined) runner.

A frame passes five stages, each timed by the runners:

==========  =====================================================================
``pre``     letterbox + normalise (``Detector.preprocess``)
``infer``   the network (onnxruntime)
``decode``  boxes from the network output: threshold, NMS, back to image pixels
``refine``  each marker's keypoints (square fit, printed bits), ``frame_keypoints``
``pnp``     the pose from the keypoints (consensus + solvePnP), ``solve_frame``
==========  =====================================================================

:func:`run_sequential` runs them one after the other. :func:`run_pipelined` runs ``pre``,
``infer`` and ``decode`` of frame t + 1 on a second thread while the calling thread runs
``refine`` and ``pnp`` of frame t: onnxruntime and most OpenCV calls release the GIL, so on
two cores the network and the geometry overlap. :func:`run_parallel` runs whole frames on
several threads at once, so the network of two frames can run side by side too; its pace is
set by the whole frame's CPU time over the cores, where the pipelined runner's is set by its
slower half. All give the same poses, in frame order (the stages are the same calls on the
same inputs; only their timing differs).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.marker_observations import MarkerObservation, observations_from_detections
from vloc_runtime.positioning import FrameKeypoints, MarkerPositioner, PoseEstimate

STAGES = ("pre", "infer", "decode", "refine", "pnp")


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

    def keypoints(self, observations: Sequence[MarkerObservation], context) -> FrameKeypoints:
        _, image_bgr = context
        return self.positioner.frame_keypoints(observations, image_bgr)

    def solve(self, frame: FrameKeypoints) -> PoseEstimate:
        return self.positioner.solve_frame(frame)

    def locate(self, observations: Sequence[MarkerObservation], context) -> PoseEstimate:
        return self.solve(self.keypoints(observations, context))

    def postprocess(self, outputs: list[np.ndarray], context) -> PoseEstimate:
        return self.locate(self.detections(outputs, context), context)

    def __call__(self, image_bgr: np.ndarray) -> PoseEstimate:
        tensor, context = self.preprocess(image_bgr)
        return self.postprocess(self.infer(tensor), context)


@dataclass
class FrameResult:
    """One frame's pose, the wall time of each stage and the CPU time of the thread that ran it (ms, keys :data:`STAGES`).

    ``stage_cpu_ms`` counts only the running thread's CPU: what a stage costs however loaded the
    machine is, except work on other threads (onnxruntime's pool when it has more than 1 thread).
    """

    estimate: PoseEstimate
    stage_ms: dict[str, float] = field(default_factory=dict)
    stage_cpu_ms: dict[str, float] = field(default_factory=dict)


def _clocks() -> tuple[float, float]:
    return time.perf_counter(), time.thread_time()


def _elapsed(names: Sequence[str], marks: list[tuple[float, float]]) -> tuple[dict, dict]:
    """(wall ms, thread CPU ms) per stage from the clock readings taken between the stages."""
    wall = {name: 1e3 * (marks[k + 1][0] - marks[k][0]) for k, name in enumerate(names)}
    cpu = {name: 1e3 * (marks[k + 1][1] - marks[k][1]) for k, name in enumerate(names)}
    return wall, cpu


def _detect(pipeline: PositioningPipeline, image_bgr: np.ndarray) -> tuple[list[MarkerObservation], object, tuple]:
    """The network half of a frame: pre, infer, decode, with their wall and CPU times."""
    marks = [_clocks()]
    tensor, context = pipeline.preprocess(image_bgr)
    marks.append(_clocks())
    outputs = pipeline.infer(tensor)
    marks.append(_clocks())
    observations = pipeline.detections(outputs, context)
    marks.append(_clocks())
    return observations, context, _elapsed(("pre", "infer", "decode"), marks)


def _locate(pipeline: PositioningPipeline, observations, context, times: tuple) -> FrameResult:
    """The geometry half of a frame: refine, pnp."""
    marks = [_clocks()]
    frame = pipeline.keypoints(observations, context)
    marks.append(_clocks())
    estimate = pipeline.solve(frame)
    marks.append(_clocks())
    wall, cpu = _elapsed(("refine", "pnp"), marks)
    return FrameResult(estimate, {**times[0], **wall}, {**times[1], **cpu})


def run_sequential(pipeline: PositioningPipeline, images: Iterable[np.ndarray]) -> Iterator[FrameResult]:
    """Each image through all five stages, one after the other, on the calling thread."""
    for image_bgr in images:
        yield _whole_frame(pipeline, image_bgr)


class _Failure:
    def __init__(self, error: BaseException):
        self.error = error


_END = object()


def run_pipelined(
    pipeline: PositioningPipeline, images: Iterable[np.ndarray], queue_depth: int = 2
) -> Iterator[FrameResult]:
    """Like :func:`run_sequential`, with pre / infer / decode of the next frames on a second thread.

    ``images`` is consumed on that thread too (a generator that reads files overlaps its
    decoding with the geometry of earlier frames); an exception it or the network raises is
    re-raised here, in frame order. At most ``queue_depth`` detected frames wait for the
    geometry. Closing the iterator early stops the thread.
    """
    if queue_depth < 1:
        raise InputError(f"queue_depth {queue_depth}: expected at least 1")
    handoff: queue.Queue = queue.Queue(maxsize=queue_depth)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                handoff.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for image_bgr in images:
                if stop.is_set() or not put(_detect(pipeline, image_bgr)):
                    return
        except BaseException as error:  # handed to the consumer, which raises it in order
            put(_Failure(error))
            return
        put(_END)

    worker = threading.Thread(target=produce, name="vloc-positioning-network", daemon=True)
    worker.start()
    try:
        while True:
            item = handoff.get()
            if item is _END:
                return
            if isinstance(item, _Failure):
                raise item.error
            observations, context, times = item
            yield _locate(pipeline, observations, context, times)
    finally:
        stop.set()
        worker.join()


def _whole_frame(pipeline: PositioningPipeline, image_bgr: np.ndarray) -> FrameResult:
    observations, context, times = _detect(pipeline, image_bgr)
    return _locate(pipeline, observations, context, times)


def run_parallel(pipeline: PositioningPipeline, images: Iterable[np.ndarray], workers: int = 2,
                 in_flight: int | None = None) -> Iterator[FrameResult]:  # fmt: skip
    """Like :func:`run_sequential`, with each frame's five stages on one of ``workers`` threads.

    Frames are handed out in order and their results come back in order; at most ``in_flight``
    frames (default ``2 * workers``) are submitted and not yet returned. The pipeline is shared:
    the detector and positioner keep no per-frame state, and onnxruntime sessions may be run
    from several threads at once (give each run 1 onnxruntime thread, so ``workers`` runs fill
    ``workers`` cores). ``images`` is read on the calling thread; an exception it or a frame
    raises is re-raised in frame order, after the results of the frames before it. Closing the
    iterator early cancels the frames not yet started and waits for the running ones.
    """
    if workers < 1:
        raise InputError(f"workers {workers}: expected at least 1")
    limit = 2 * workers if in_flight is None else in_flight
    if limit < 1:
        raise InputError(f"in_flight {limit}: expected at least 1")
    from concurrent.futures import ThreadPoolExecutor

    pending: deque = deque()
    source_error: BaseException | None = None
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="vloc-positioning") as pool:
        try:
            try:
                for image_bgr in images:
                    pending.append(pool.submit(_whole_frame, pipeline, image_bgr))
                    if len(pending) >= limit:
                        yield pending.popleft().result()
            except Exception as error:  # the frame source failed: the frames read before it come first
                source_error = error
            while pending:
                yield pending.popleft().result()
            if source_error is not None:
                raise source_error
        finally:
            for future in pending:
                future.cancel()
