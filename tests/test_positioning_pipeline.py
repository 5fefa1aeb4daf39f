"""The pipelined and frame-parallel positioning runners: the same poses as the sequential one, in order; errors and early stops."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_pnp import MARKERS, POSES, look_at, project_observations, render_markers
from vloc_runtime.detection import Detections
from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel
from vloc_runtime.positioning import MarkerPositioner, localisation_rates
from vloc_runtime.positioning_pipeline import (
    STAGES,
    PositioningPipeline,
    run_parallel,
    run_pipelined,
    run_sequential,
)

CAMERA = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)


class ScriptedDetector:
    """A stand-in for ``Detector``: each frame's true boxes, after a varying delay in ``infer`` (as a network's).

    The frame is recognised by its pixels (each rendered frame differs), so the answer cannot
    come from call order: a runner that mixed frames up would get another frame's boxes.
    """

    def __init__(self, frames: list[np.ndarray], poses: list[np.ndarray]):
        self.by_frame = {frame.tobytes(): index for index, frame in enumerate(frames)}
        self.boxes = [project_observations(pose, CAMERA) for pose in poses]
        self.infer_threads: set[str] = set()

    def preprocess(self, image_bgr: np.ndarray):
        return np.array([self.by_frame[image_bgr.tobytes()]]), None

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        self.infer_threads.add(threading.current_thread().name)
        time.sleep(0.002 * (int(tensor[0]) % 3))
        return [tensor]

    def postprocess(self, outputs: list[np.ndarray], context) -> Detections:
        observations = self.boxes[int(outputs[0][0])]
        return Detections(
            np.array([o.box_xyxy for o in observations]),
            np.full(len(observations), 0.9),
            np.array([o.marker_id for o in observations]),
            [str(i) for i in range(10)],
        )


@pytest.fixture(scope="module")
def scene():
    poses = POSES + [look_at(np.array([0.5, -2.0, 5.0]), np.array([0.2, 0.1, 0.0]))]
    frames = [render_markers(pose, CAMERA, seed=index) for index, pose in enumerate(poses)]
    return frames, poses


RUNNERS = {
    "pipelined": (run_pipelined, "vloc-positioning-network"),
    "parallel": (lambda pipeline, images, **kw: run_parallel(pipeline, images, workers=3, **kw), "vloc-positioning_"),
}


@pytest.mark.parametrize("runner_name", sorted(RUNNERS))
def test_threaded_runners_give_the_sequential_poses_in_order(scene, runner_name: str) -> None:
    frames, poses = scene
    detector = ScriptedDetector(frames, poses)
    pipeline = PositioningPipeline(detector, MarkerPositioner(CAMERA, MARKERS, "refined"))
    order = [0, 1, 2, 3, 2, 0, 3, 1]  # repeats, so a frame's result cannot be told by position alone
    runner, thread_prefix = RUNNERS[runner_name]
    sequential = list(run_sequential(PositioningPipeline(ScriptedDetector(frames, poses), pipeline.positioner), [frames[i] for i in order]))
    pipelined = list(runner(pipeline, [frames[i] for i in order]))
    assert len(pipelined) == len(sequential) == len(order)
    for index, (a, b) in zip(order, zip(sequential, pipelined)):
        assert a.estimate.status == b.estimate.status == "ok"
        assert np.array_equal(a.estimate.position, b.estimate.position)
        assert np.array_equal(a.estimate.quaternion, b.estimate.quaternion)
        assert a.estimate.markers_used == b.estimate.markers_used
        assert np.linalg.norm(b.estimate.position - poses[index][:3, 3]) < 0.05
        assert set(b.stage_ms) == set(STAGES) and all(v >= 0 for v in b.stage_ms.values())
    # The network ran on the runner's own threads, not the caller's (the parallel runner: on more than one).
    own = {name for name in detector.infer_threads if name.startswith(thread_prefix)}
    assert own and threading.current_thread().name not in detector.infer_threads
    assert runner_name == "pipelined" or len(own) > 1
    assert localisation_rates([r.estimate for r in pipelined], [True] * 4 + [False] * 4)["localised_localisable"] == 4


@pytest.mark.parametrize("runner_name", sorted(RUNNERS))
def test_threaded_runners_reraise_an_error_of_the_frame_source_in_order(scene, runner_name: str) -> None:
    frames, poses = scene
    pipeline = PositioningPipeline(ScriptedDetector(frames, poses), MarkerPositioner(CAMERA, MARKERS, "refined"))

    def source():
        yield frames[0]
        yield frames[1]
        raise OSError("frame 2: unreadable")

    received = []
    with pytest.raises(OSError, match="frame 2: unreadable"):
        for result in RUNNERS[runner_name][0](pipeline, source()):
            received.append(result)
    assert len(received) == 2


def test_closing_the_pipelined_runner_early_stops_its_thread(scene) -> None:
    frames, poses = scene
    pipeline = PositioningPipeline(ScriptedDetector(frames, poses), MarkerPositioner(CAMERA, MARKERS, "refined"))
    before = {t.name for t in threading.enumerate()}
    runner = run_pipelined(pipeline, (frames[i % 4] for i in range(1000)), queue_depth=1)
    next(runner)
    runner.close()
    assert "vloc-positioning-network" not in {t.name for t in threading.enumerate()} - before
    with pytest.raises(InputError, match="queue_depth 0"):
        next(run_pipelined(pipeline, frames, queue_depth=0))


def test_closing_the_parallel_runner_early_leaves_no_thread_and_bad_sizes_are_refused(scene) -> None:
    frames, poses = scene
    pipeline = PositioningPipeline(ScriptedDetector(frames, poses), MarkerPositioner(CAMERA, MARKERS, "refined"))
    runner = run_parallel(pipeline, (frames[i % 4] for i in range(1000)), workers=2)
    next(runner)
    runner.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("vloc-positioning_")]
    with pytest.raises(InputError, match="workers 0"):
        next(run_parallel(pipeline, frames, workers=0))
    with pytest.raises(InputError, match="in_flight 0"):
        next(run_parallel(pipeline, frames, in_flight=0))


@pytest.mark.slow
def test_pnp_command_pipeline_matches_sequential_with_an_exported_detector(tmp_path: Path, capsys) -> None:
    """``vloc-runtime pnp --pipeline`` writes the same poses.csv as the sequential run (onnxruntime, 1 thread)."""
    import json

    from test_pnp import _scene_command, _scripts
    from vloc_runtime import cli

    _scripts()
    from bench_positioning import export_untrained

    model = export_untrained("lightv8n", 320, tmp_path)
    root, command = _scene_command(tmp_path, POSES)
    outputs = {}
    for name, extra in (("sequential", []), ("pipelined", ["--pipeline"]), ("parallel", ["--workers", "2"])):
        code = cli.main([*command, "--model", str(model), "--threads", "1", "--truth", str(root / "poses" / "test.txt"),
                         "--out", str(tmp_path / name), *extra])  # fmt: skip
        assert code == 0
        report = json.loads(capsys.readouterr().out)
        assert report["pipelined"] is (name == "pipelined") and set(report["stage_ms"]) == set(STAGES)
        assert report["workers"] == (2 if name == "parallel" else 1)
        assert report["localisable_frames"] == 3  # every rendered frame shows its 6 markers whole
        outputs[name] = (tmp_path / name / "poses.csv").read_text()
    assert outputs["sequential"] == outputs["pipelined"] == outputs["parallel"]


def test_bench_positioning_times_both_modes_and_reports_the_load(scene) -> None:
    """scripts/bench_positioning.py's run: stage percentiles, FPS, load; the pipelined poses equal the sequential ones."""
    from test_pnp import _scripts

    _scripts()
    from bench_positioning import bench_run, same_poses

    frames, poses = scene
    pipeline = PositioningPipeline(ScriptedDetector(frames, poses), MarkerPositioner(CAMERA, MARKERS, "refined"))
    sequential, first = bench_run(pipeline, frames, "sequential", passes=2, warmup=1)
    pipelined, second = bench_run(pipeline, frames, "pipelined", passes=2, warmup=1)
    parallel, third = bench_run(pipeline, frames, "parallel", passes=2, warmup=1)
    assert sequential["frames_timed"] == pipelined["frames_timed"] == parallel["frames_timed"] == 2 * len(frames)
    assert same_poses(first, third) and parallel["workers"] == 2
    for figures in (sequential, pipelined, parallel):
        assert set(figures["stage_ms"]) == set(STAGES) and figures["fps"] > 0
        assert all(s["p50"] <= s["p95"] for s in figures["stage_ms"].values())
        assert len(figures["load_before"]["load_average_1_5_15min"]) == 3
    assert len(first) == len(frames) and same_poses(first, second) and all(e.ok for e in first)
    assert not same_poses(first, second[::-1])


def test_bench_positioning_keeps_two_checkpoints_of_the_same_file_name_apart(tmp_path: Path) -> None:
    """Two runs' ``best.ckpt`` are two models: each row is timed on its own checkpoint's export."""
    import json

    from test_export_rect import detect_checkpoint
    from test_pnp import _scripts

    _scripts()
    import bench_positioning

    checkpoints = []
    for run in ("run_a", "run_b"):
        (tmp_path / run).mkdir()
        checkpoints.append(detect_checkpoint(tmp_path / run / "best.ckpt"))
    out = tmp_path / "bench.json"
    code = bench_positioning.main([*(arg for ckpt in checkpoints for arg in ("--ckpt", str(ckpt))), "--imgsz", "128", "--modes", "sequential",
                                   "--frames", "2", "--passes", "1", "--warmup", "0", "--data", str(tmp_path / "no_set"), "--out", str(out)])  # fmt: skip
    assert code in (0, None)
    rows = json.loads(out.read_text())["results"]
    assert [row["exported_from"]["ckpt_path"] for row in rows] == [str(ckpt) for ckpt in checkpoints]
    assert len({row["model"] for row in rows}) == 2
