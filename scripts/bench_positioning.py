#!/usr/bin/env python
"""End-to-end speed of marker positioning: pre + infer + post + PnP, per frame, on the CPU.

Examples::

    # trained detectors (one ONNX file per input size; the size comes from the file's metadata)
    python scripts/bench_positioning.py --model lightv8n_320.onnx --model lightv8n_640.onnx \\
        --data datasets/markers --out outputs/bench_positioning.json
    # plumbing / upper bound on speed: untrained networks exported here at 320 and 640
    python scripts/bench_positioning.py --untrained lightv8n --untrained yolov8n --imgsz 320 640
    # rectangular inputs for a 640 x 480 camera (HxW; each a multiple of the largest stride)
    python scripts/bench_positioning.py --untrained lightv8n --imgsz 320 256x320 640 480x640

Each stage is timed separately over real frames of the markers test split (letterbox
pre-processing, onnxruntime inference, decoding + NMS, PnP with the chosen keypoints);
FPS = 1000 / (mean pre + mean infer + mean post + mean PnP). The JSON names each model
file and its ``exported_from`` metadata (which checkpoint / training command made it).
Timings depend on the machine's load: say where a figure was measured.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.detection import Detector
from vloc_runtime.formats import atomic_write_text, read_camera_yaml, read_markers_csv
from vloc_runtime.model import load_onnx
from vloc_runtime.positioning import KEYPOINT_MODES, MarkerPositioner
from vloc_runtime.positioning_pipeline import PositioningPipeline

from vloc_train.data.synth.markers import dataset_patterns

UNTRAINED = {"lightv8n": ("n", "gdetect", "trim"), "yolov8n": ("n", "detect", "full")}


def parse_size(text: str) -> tuple[int, int]:
    """``320`` -> (320, 320); ``256x320`` -> (256, 320) (height x width)."""
    parts = text.lower().split("x")
    try:
        size = tuple(int(part) for part in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or HxW, got {text!r}") from None
    if len(size) not in (1, 2) or min(size) <= 0:
        raise argparse.ArgumentTypeError(f"expected N or HxW, got {text!r}")
    return (size[0], size[0]) if len(size) == 1 else size


def export_untrained(variant: str, imgsz: int | tuple[int, int], out: Path, num_classes: int = 13) -> Path:
    """Export a randomly initialised detector at ``imgsz`` (int or (h, w)) through the project's exporter (speed only)."""
    import torch

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.base import VlocModule
    from vloc_train.models.blocks import fuse_model
    from vloc_train.models.yolov8 import DecodedDetector, build_yolov8

    scale, head, structure = UNTRAINED[variant]
    height, width = (imgsz, imgsz) if isinstance(imgsz, int) else imgsz

    class UntrainedDetector(VlocModule):
        task = "detect"

        def __init__(self) -> None:
            super().__init__()
            torch.manual_seed(0)
            self.network = build_yolov8(num_classes, scale, head, structure)

        def export_model(self) -> torch.nn.Module:
            return DecodedDetector(fuse_model(self.network.eval()))

        def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
            return torch.rand(batch_size, 3, height, width)

        def export_output_names(self) -> list[str]:
            return ["predictions"]

        def export_metadata(self) -> dict[str, str]:
            return {
                "class_names": json.dumps([f"marker_{i}" for i in range(num_classes)]),
                "strides": json.dumps([8, 16] if structure == "trim" else [8, 16, 32]),
                "conf_threshold": "0.25",
                "iou_threshold": "0.7",
            }

    path = out / (f"{variant}_untrained_{height}.onnx" if height == width else f"{variant}_untrained_{height}x{width}.onnx")
    export_onnx(
        UntrainedDetector(),
        path,
        exported_from={"untrained": variant, "note": "random weights, for timing only"},
    )
    return path


def _frames(data: Path | None, count: int, camera_size: tuple[int, int]) -> list[np.ndarray]:
    if data is not None:
        paths = sorted((data / "images" / "test").glob("*.png"))[:count]
        if paths:
            return [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in paths]
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (camera_size[1], camera_size[0], 3), dtype=np.uint8) for _ in range(count)]


def bench_model(
    path: Path,
    positioner: MarkerPositioner,
    frames: list[np.ndarray],
    warmup: int,
    iterations: int,
    threads: int = 2,
) -> dict:
    model = load_onnx(path, "detect", threads=threads)  # onnxruntime ignores OMP_NUM_THREADS: set its pool
    pipeline = PositioningPipeline(Detector(model), positioner)
    stages: dict[str, list[float]] = {"pre": [], "infer": [], "post": [], "pnp": []}
    statuses: dict[str, int] = {}
    cpu_ms: list[float] = []  # CPU time of all this process's threads, immune to waiting for a core
    for step in range(warmup + iterations):
        image = frames[step % len(frames)]
        c0 = time.process_time()
        t0 = time.perf_counter()
        tensor, context = pipeline.preprocess(image)
        t1 = time.perf_counter()
        outputs = pipeline.infer(tensor)
        t2 = time.perf_counter()
        observations = pipeline.detections(outputs, context)
        t3 = time.perf_counter()
        estimate = pipeline.locate(observations, context)
        t4 = time.perf_counter()
        c4 = time.process_time()
        if step >= warmup:
            cpu_ms.append(1000.0 * (c4 - c0))
            for key, value in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                stages[key].append(1000.0 * value)
            statuses[estimate.status] = statuses.get(estimate.status, 0) + 1
    means = {key: statistics.fmean(values) for key, values in stages.items()}
    total = sum(means.values())
    return {
        "model": str(path),
        "imgsz": list(model.input_size),  # [height, width] of the network input
        "precision": str(model.metadata.get("quantization", "fp32")),
        "exported_from": model.metadata.get("exported_from"),
        "latency_ms_pre": means["pre"],
        "latency_ms_infer": means["infer"],
        "latency_ms_post": means["post"],
        "latency_ms_pnp": means["pnp"],
        "latency_ms_total": total,
        "latency_ms_total_median": statistics.median(sum(v) for v in zip(*stages.values())),
        "fps": 1000.0 / total,
        "cpu_ms_per_frame": statistics.fmean(cpu_ms),
        # On a loaded machine the wall clock also counts time spent waiting for a core; CPU
        # time spread over the threads estimates the wall time of an idle machine.
        "fps_estimate_idle_machine": 1000.0 / (statistics.fmean(cpu_ms) / threads),
        "frames_timed": iterations,
        "pnp_status_counts": statuses,
    }


def bench_pnp_on_labels(data: Path, positioner: MarkerPositioner, repeats: int = 3) -> dict | None:
    """PnP cost alone with the ground-truth boxes of the test split (real marker counts per frame)."""
    from vloc_runtime.positioning import read_marker_labels

    paths = sorted((data / "images" / "test").glob("*.png"))
    if not paths:
        return None
    camera = positioner.camera
    frames = [
        (
            cv2.imread(str(p), cv2.IMREAD_COLOR),
            read_marker_labels(
                data / "labels" / "test" / f"{p.stem}.txt", camera.image_width, camera.image_height
            ),
        )
        for p in paths
    ]
    timings, cpu, markers = [], [], []
    for _ in range(repeats):
        for image, observations in frames:
            start, cpu_start = time.perf_counter(), time.process_time()
            positioner.estimate(observations, image)
            timings.append(1000.0 * (time.perf_counter() - start))
            cpu.append(1000.0 * (time.process_time() - cpu_start))
            markers.append(len(observations))
    return {"latency_ms_pnp_mean": statistics.fmean(timings), "latency_ms_pnp_p95": float(np.percentile(timings, 95)),
            "cpu_ms_pnp_mean": statistics.fmean(cpu),
            "markers_per_frame_mean": statistics.fmean(markers), "frames": len(frames)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--model", type=Path, action="append", default=[], help="detector ONNX file (repeatable)"
    )
    parser.add_argument(
        "--untrained",
        choices=sorted(UNTRAINED),
        action="append",
        default=[],
        help="export this variant untrained",
    )
    parser.add_argument(
        "--imgsz",
        type=parse_size,
        nargs="+",
        default=[(320, 320), (640, 640)],
        help="input sizes for --untrained: N (square) or HxW (default 320 640)",
    )
    parser.add_argument(
        "--data",
        type=Path,
        default=Path("datasets/markers"),
        help="markers dataset (camera.yaml, markers.csv, test images)",
    )
    parser.add_argument(
        "--keypoints", choices=KEYPOINT_MODES[:2], default="refined", help="PnP keypoints (default refined)"
    )
    parser.add_argument(
        "--threads", type=int, default=2, help="CPU threads for OpenCV and onnxruntime (default 2)"
    )
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_positioning.json"))
    args = parser.parse_args(argv)
    if not args.model and not args.untrained:
        parser.error("give --model FILE.onnx or --untrained VARIANT")

    # onnxruntime reads this when it creates its thread pool; OpenCV is set directly.
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    cv2.setNumThreads(args.threads)
    if args.data.is_dir() and (args.data / "camera.yaml").is_file():
        camera = read_camera_yaml(args.data / "camera.yaml")
        markers = read_markers_csv(args.data / "markers.csv")
    else:
        print(
            f"{args.data}: no markers dataset; timing PnP on random frames (it will report no_markers)",
            file=sys.stderr,
        )
        from vloc_runtime.formats import CameraModel, Marker

        camera = CameraModel.from_intrinsics(500, 500, 320, 240, 640, 480)
        markers = {0: Marker(0, 0, 0, 0, 0.5, 0)}
    # The markers' printed bits, as positioning_table.py and `vloc-runtime pnp --patterns` use them.
    patterns = dataset_patterns(args.data) if args.data.is_dir() else None
    positioner = MarkerPositioner(camera, markers, args.keypoints, patterns=patterns)
    frames = _frames(args.data if args.data.is_dir() else None, 50, (camera.image_width, camera.image_height))

    models = list(args.model)
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.untrained:
            for size in args.imgsz:
                models.append(export_untrained(variant, size, Path(scratch)))
        results = []
        for path in models:
            result = bench_model(path, positioner, frames, args.warmup, args.iterations, args.threads)
            if args.untrained and str(path).startswith(scratch):
                result["model"] = Path(path).name + " (untrained, exported by this script)"
            results.append(result)
            print(f"{result['model']}: imgsz {result['imgsz']} {result['precision']} -> {result['fps']:.1f} FPS "
                  f"(idle-machine estimate {result['fps_estimate_idle_machine']:.1f}) "
                  f"(pre {result['latency_ms_pre']:.2f} + infer {result['latency_ms_infer']:.2f} + post "
                  f"{result['latency_ms_post']:.2f} + pnp {result['latency_ms_pnp']:.2f} ms)", file=sys.stderr)  # fmt: skip
    pnp_on_labels = bench_pnp_on_labels(args.data, positioner) if args.data.is_dir() else None
    report = {
        "pnp_with_ground_truth_boxes": pnp_on_labels,
        "keypoints": args.keypoints,
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "machine": platform.platform(),
        "processor": platform.processor(),
        "load_average_1_5_15min": list(os.getloadavg()),  # other work on the machine slows every figure
        "data": str(args.data),
        "results": results,
        "goal": {"fps_at_320": 100, "fps_at_640": 25, "paper_fps_gpu": 62},
    }
    atomic_write_text(args.out, json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
