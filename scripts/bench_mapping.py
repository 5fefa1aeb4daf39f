"""Speed of the semantic mapper (``vloc-runtime map``): fusion alone and end to end with a segmentation network.

    python scripts/bench_mapping.py --data datasets/seg_paper --sequence test --frames 100 --out outputs/bench_mapping.json

Measured on the frames of a vloc dataset sequence (640x480 for the target: the segmentation
preset at ``--size paper``, or a flight at paper size), with ground-truth masks as the labels:

- ``fusion``: network excluded, frames already decoded in memory. ``serial`` times each frame's
  ``SemanticMapper.integrate`` (exclusions, back-projection, voxel reduction, merge) on one
  thread: per-frame p50 / p95 ms and frames/s = 1000 / mean; ``pipelined`` is the command's
  path (``fuse_frames``: ``--workers`` threads prepare frames, the main thread merges in order)
  as frames/s over the whole run. Target: >= 15 frames/s at 640x480 on 2 cores.
- ``fusion_with_decoding``: the same pipeline reading the PNGs (image, depth, mask) as the
  command does.
- ``end_to_end``: a YOLOv5s + PSPNet export (untrained, random weights: timing only; or
  ``--model``) segments every frame, then the frame is fused. ``serial``: per-frame p50 / p95
  of segment + fuse with onnxruntime on ``--threads`` threads; ``pipelined``: ``fuse_frames``
  with the network inside the workers (each session one thread).

CPU seconds per frame (process time, all threads) are reported beside wall clock, with the load
average: on a shared machine wall clock is what the process got, CPU time what it needed.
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
from vloc_runtime.formats import atomic_write_text, read_camera_yaml, read_trajectory
from vloc_runtime.images import list_images
from vloc_runtime.semantic_map import FrameReader, MapClasses, SemanticMapper, fuse_frames, pair_frames

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_semantic_map import dataset_classes, dataset_sequence  # noqa: E402


def _percentiles(milliseconds: list[float]) -> dict:
    return {"p50_ms": round(float(np.percentile(milliseconds, 50)), 2), "p95_ms": round(float(np.percentile(milliseconds, 95)), 2),
            "mean_ms": round(statistics.fmean(milliseconds), 2), "fps": round(1000.0 / statistics.fmean(milliseconds), 2)}


def _timed_run(function) -> dict:
    wall, cpu = time.perf_counter(), time.process_time()
    frames = function()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"frames": frames, "wall_s": round(wall, 3), "fps": round(frames / wall, 2), "cpu_s": round(cpu, 3),
            "cpu_ms_per_frame": round(1000 * cpu / frames, 2)}


def untrained_yolov5s_psp(out: Path, image_size: tuple[int, int], classes: list[str]) -> Path:
    """Export YOLOv5s + PSPNet with random weights (timing only), as vloc-bench builds it."""
    from hydra import compose, initialize_config_dir

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.run import spine

    with initialize_config_dir(config_dir=str(spine.CONFIG_DIR), version_base="1.3"):
        config = compose(config_name="bench", overrides=["model=yolov5s_psp", f"model.seg_classes={len(classes)}",
                                                          f"model.class_names={json.dumps(classes)}"])
        module = spine.build_module(config)
    module.prepare_untrained_export()
    return export_onnx(module, out, image_size=image_size, exported_from={"untrained": "yolov5s_psp",
                                                                          "note": "random weights, for timing only"}).path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--sequence", default=None)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--voxel-size", type=float, default=0.1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads in the serial end-to-end run")
    parser.add_argument("--model", type=Path, default=None, help="segmentation ONNX (default: an untrained yolov5s_psp export)")
    parser.add_argument("--imgsz", default="256,320", help="input size h,w of the untrained export (default 256,320)")
    parser.add_argument("--skip-network", action="store_true", help="fusion only")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_mapping.json"))
    args = parser.parse_args(argv)

    sequence = dataset_sequence(args.data, args.sequence)
    camera = read_camera_yaml(sequence.camera)
    names, palette, ignore = dataset_classes(sequence)
    classes = MapClasses.create(names, palette, None, ignore)
    trajectory = read_trajectory(sequence.poses)
    frames = pair_frames(list_images(sequence.images), sequence.depth, trajectory, sequence.poses, sequence.masks)[: args.frames]
    poses = trajectory.matrices()[: len(frames)]
    reader = FrameReader(camera, classes)
    decoded = [reader(frame) for frame in frames]
    report: dict = {
        "data": str(args.data), "sequence": sequence.name, "frames": len(frames),
        "resolution": [camera.image_width, camera.image_height], "voxel_size_m": args.voxel_size, "workers": args.workers,
        "machine": {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version(), "opencv_threads": cv2.getNumThreads(),
                    "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"), "load_average_start": list(os.getloadavg())},
    }
    if (camera.image_width, camera.image_height) != (640, 480):
        print(f"note: frames are {camera.image_width}x{camera.image_height}; the target is stated at 640x480", file=sys.stderr)

    # fusion, serial: per-frame latency
    mapper = SemanticMapper(camera, classes, args.voxel_size)
    mapper.integrate(*decoded[0], poses[0])  # warm-up (ray grid, allocations)
    mapper = SemanticMapper(camera, classes, args.voxel_size)
    latencies, cpu_start = [], time.process_time()
    for (image, labels, depth), pose in zip(decoded, poses):
        started = time.perf_counter()
        mapper.integrate(image, labels, depth, pose)
        latencies.append(1000 * (time.perf_counter() - started))
    cpu = time.process_time() - cpu_start
    report["fusion"] = {"serial": {**_percentiles(latencies), "cpu_ms_per_frame": round(1000 * cpu / len(frames), 2)},
                        "voxels": len(mapper.fusion), "points_fused": mapper.statistics.fused}

    def pipelined(read) -> int:
        fuse_frames(SemanticMapper(camera, classes, args.voxel_size), frames, poses, read, args.workers, None)
        return len(frames)

    in_memory = {frame.index: item for frame, item in zip(frames, decoded)}
    report["fusion"]["pipelined"] = _timed_run(lambda: pipelined(lambda frame: in_memory[frame.index]))
    report["fusion_with_decoding"] = _timed_run(lambda: pipelined(reader))
    print(json.dumps({"fusion": report["fusion"], "fusion_with_decoding": report["fusion_with_decoding"]}), file=sys.stderr)

    if not args.skip_network:
        from vloc_runtime.model import load_onnx
        from vloc_runtime.segmentation import Segmenter

        with tempfile.TemporaryDirectory(prefix="bench-mapping-") as scratch:
            height, width = (int(v) for v in args.imgsz.split(","))
            model = args.model or untrained_yolov5s_psp(Path(scratch) / "yolov5s_psp.onnx", (height, width), names)
            serial_segmenter = Segmenter(load_onnx(model, "segment", threads=args.threads))
            serial_segmenter(decoded[0][0])
            mapper = SemanticMapper(camera, classes, args.voxel_size)
            total, segment_ms = [], []
            cpu_start = time.process_time()
            for (image, _, depth), pose in zip(decoded, poses):
                started = time.perf_counter()
                labels = serial_segmenter(image).class_ids
                segmented = time.perf_counter()
                mapper.integrate(image, labels, depth, pose)
                total.append(1000 * (time.perf_counter() - started))
                segment_ms.append(1000 * (segmented - started))
            cpu = time.process_time() - cpu_start
            worker_segmenter = Segmenter(load_onnx(model, "segment", threads=1))
            network_reader = FrameReader(camera, classes, segment=lambda image: worker_segmenter(image).class_ids)
            report["end_to_end"] = {
                "model": "untrained yolov5s_psp export (random weights)" if args.model is None else str(args.model),
                "input_size": list(serial_segmenter.input_size),
                "serial": {**_percentiles(total), "segment": _percentiles(segment_ms), "onnxruntime_threads": args.threads,
                           "cpu_ms_per_frame": round(1000 * cpu / len(frames), 2)},
                "pipelined": {**_timed_run(lambda: pipelined(network_reader)), "onnxruntime_threads_per_worker": 1},
            }
    report["machine"]["load_average_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(report, indent=1) + "\n")
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
