#!/usr/bin/env python
"""End-to-end speed and localisation of marker positioning on the CPU, sequential and pipelined.

Examples::

    # trained detectors (one ONNX file per input size; the size comes from the file's metadata),
    # each also quantized to INT8 (scripts/bench_deploy.py's recipe), sequential and pipelined
    python scripts/bench_positioning.py --model lightv8n_320.onnx --model lightv8n_256x320.onnx \\
        --model lightv8n_640.onnx --model lightv8n_480x640.onnx --int8 \\
        --data datasets/markers_small --out outputs/bench_positioning.json
    # one command from a checkpoint: exported here at each size, fp32 and int8, both modes
    python scripts/bench_positioning.py --ckpt outputs/detect/lightv8n_cpu/<run>/checkpoints/best.ckpt \\
        --imgsz 320 256x320 640 480x640 --int8 --out outputs/bench_positioning.json
    # plumbing / upper bound on speed: untrained networks exported here (PnP then sees no markers)
    python scripts/bench_positioning.py --untrained lightv8n --imgsz 320 256x320 640 480x640

Every model runs over the frames of the markers test split (decoded into memory first, so
file decoding is not timed) in each ``--modes``:

- ``sequential``: pre, infer, decode, refine, pnp one after the other (onnxruntime on
  ``--threads`` threads);
- ``pipelined``: ``vloc_runtime.positioning_pipeline.run_pipelined``, the network of frame
  t + 1 on a second thread while frame t is refined and solved (onnxruntime on
  ``--pipeline-threads``); its poses are checked to equal the sequential ones.
- ``parallel``: ``run_parallel``, whole frames on ``--workers`` threads at once (onnxruntime on
  ``--pipeline-threads`` per run), results in frame order; poses checked likewise.

Per run: each stage's p50 / p95 / mean wall time, FPS = frames / wall time of the whole run,
the CPU time per frame, the load average before and after (other jobs on the machine slow
every figure: quote it), the share of frames localised (all, and the localisable ones: at
least 4 markers whole in view in the ground-truth labels) with the failures by status, and
the mean error per axis. ``pnp_with_ground_truth_boxes`` times refine + pnp alone on the
labels' boxes. The JSON names each model file and its ``exported_from`` metadata.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.detection import Detector
from vloc_runtime.formats import atomic_write_text, read_camera_yaml, read_markers_csv
from vloc_runtime.marker_observations import localisable_mask, read_marker_labels
from vloc_runtime.model import load_onnx
from vloc_runtime.positioning import KEYPOINT_MODES, MarkerPositioner, localisation_rates
from vloc_runtime.positioning_pipeline import (
    STAGES,
    PositioningPipeline,
    run_parallel,
    run_pipelined,
    run_sequential,
)
from vloc_runtime.trajectory_metrics import json_safe, positioning_report

from vloc_train.data.synth.markers import dataset_patterns

UNTRAINED = {"lightv8n": ("n", "gdetect", "trim"), "lightv8n_single_ghost": ("n", "gdetect_single", "trim"), "yolov8n": ("n", "detect", "full")}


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


def scratch_folder(scratch: Path, name: str) -> Path:
    """A new, empty folder ``scratch/name`` for one input's exports (an existing one is an error, never reused)."""
    folder = scratch / name
    folder.mkdir(parents=True, exist_ok=False)
    return folder


def export_checkpoint(ckpt: Path, imgsz: tuple[int, int], out: Path) -> Path:
    """A trained checkpoint exported at ``imgsz`` (h, w) through the project's exporter (``vloc-export`` does the same)."""
    import torch

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.base import load_module_from_checkpoint

    torch.set_num_threads(1)
    module = load_module_from_checkpoint(ckpt)
    height, width = imgsz
    path = out / f"{Path(ckpt).stem}_{height}x{width}.onnx"
    if path.exists():
        raise FileExistsError(f"{path}: already exported; refusing to overwrite another model's export")
    return export_onnx(module, path, exported_from={"ckpt_path": str(ckpt), "by": "scripts/bench_positioning.py --ckpt"},
                       image_size=(height, width)).path  # fmt: skip


def load_frames(data: Path | None, count: int, camera_size: tuple[int, int]) -> tuple[list[np.ndarray], list[Path]]:
    """Up to ``count`` test-split frames of ``data`` and their paths; random frames when there is no set."""
    if data is not None:
        paths = sorted((data / "images" / "test").glob("*.png"))[:count]
        if paths:
            return [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in paths], paths
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (camera_size[1], camera_size[0], 3), dtype=np.uint8) for _ in range(count)]
    return frames, []


def machine_load() -> dict:
    """The load average now, and ``uptime``'s line (what the coordinator asked to see with every figure)."""
    try:
        uptime = subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        uptime = None
    return {"load_average_1_5_15min": [round(v, 2) for v in os.getloadavg()], "uptime": uptime}


def _percentiles(values: list[float]) -> dict[str, float]:
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)), "mean": statistics.fmean(values)}


def accuracy_figures(estimates, paths: list[Path], data: Path | None) -> dict:
    """Localised shares (all frames, localisable frames) and the error per axis, when the test split has labels and poses."""
    if data is None or not paths:
        return localisation_rates(estimates)
    flags = localisable_mask([data / "labels" / "test" / f"{p.stem}.txt" for p in paths])
    figures = localisation_rates(estimates, flags)
    poses = data / "poses" / "test.txt"
    if poses.is_file():
        from vloc_runtime.formats import read_trajectory

        truth = read_trajectory(poses).positions[: len(estimates)]
        report = positioning_report([e.position if e.ok else None for e in estimates], truth, {})
        figures.update({key: report[key] for key in ("err_x_cm", "err_y_cm", "err_z_cm", "err_3d_cm")})
    return figures


MODES = ("sequential", "pipelined", "parallel")


def bench_run(pipeline: PositioningPipeline, frames: list[np.ndarray], mode: str, passes: int, warmup: int,
              workers: int = 2) -> tuple[dict, list]:  # fmt: skip
    """One mode over ``passes`` passes of the frames: stage percentiles, FPS, CPU per frame, load; and the first pass's poses."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose from {', '.join(MODES)}")
    runners = {"sequential": run_sequential, "pipelined": run_pipelined, "parallel": functools.partial(run_parallel, workers=workers)}
    runner = runners[mode]
    for _ in runner(pipeline, frames[:warmup]):
        pass
    load_before = machine_load()
    cpu_start, start = time.process_time(), time.perf_counter()
    results = list(runner(pipeline, [frame for _ in range(passes) for frame in frames]))
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    load_after = machine_load()
    stage_ms = {stage: _percentiles([r.stage_ms[stage] for r in results]) for stage in STAGES}
    stage_cpu = {stage: statistics.fmean(r.stage_cpu_ms[stage] for r in results) for stage in STAGES}
    per_frame = [sum(r.stage_ms.values()) for r in results]
    network_cpu = stage_cpu["pre"] + stage_cpu["infer"] + stage_cpu["decode"]
    geometry_cpu = stage_cpu["refine"] + stage_cpu["pnp"]
    # What an idle machine would give, from each thread's own CPU time per stage: one thread does
    # all stages in turn (sequential), the two halves overlap and the slower one sets the pace
    # (pipelined), or whole frames share the workers (parallel; as if the GIL never made them wait).
    # Only valid with onnxruntime on 1 thread (its pool's CPU is not seen by thread_time).
    if mode == "sequential":
        bound = network_cpu + geometry_cpu
    elif mode == "pipelined":
        bound = max(network_cpu, geometry_cpu)
    else:
        bound = (network_cpu + geometry_cpu) / min(workers, os.cpu_count() or 1)
    return {
        "mode": mode,
        "workers": workers if mode == "parallel" else 1,
        "onnxruntime_threads_note": "fps_from_thread_cpu counts onnxruntime's work only with 1 thread",
        "frames_timed": len(results),
        "fps": len(results) / elapsed,
        "wall_ms_per_frame": 1000.0 * elapsed / len(results),
        "stage_ms": stage_ms,
        "sum_of_stages_ms": _percentiles(per_frame),
        "stage_thread_cpu_ms_mean": stage_cpu,
        "fps_from_thread_cpu": 1000.0 / bound if bound > 0 else None,
        # CPU time of all this process's threads: what the frames cost, whatever else runs on the machine.
        "cpu_ms_per_frame": 1000.0 * cpu / len(results),
        "load_before": load_before,
        "load_after": load_after,
    }, [r.estimate for r in results[: len(frames)]]


def same_poses(first: list, second: list) -> bool:
    """Equal statuses, and bit-equal positions where localised."""
    return len(first) == len(second) and all(
        a.status == b.status and (not a.ok or np.array_equal(a.position, b.position)) for a, b in zip(first, second)
    )


def bench_model(path: Path, positioner: MarkerPositioner, frames: list[np.ndarray], paths: list[Path], data: Path | None,
                modes: list[str], threads: int, pipeline_threads: int, passes: int, warmup: int,
                low_score: float | None = None, workers: int = 2) -> list[dict]:  # fmt: skip
    """Every mode for one ONNX file; rows carry the file, its size, precision and provenance.

    ``low_score``: the detector keeps boxes down to that score and the positioner counts those
    under the model's threshold only where their printed bits are read (``pnp --low-score``).
    """
    rows, reference = [], None
    for mode in modes:
        ort_threads = threads if mode == "sequential" else pipeline_threads
        model = load_onnx(path, "detect", threads=ort_threads)  # onnxruntime ignores OMP_NUM_THREADS: set its pool
        detector = Detector(model)
        if low_score is not None:
            positioner = MarkerPositioner(positioner.camera, positioner.markers, positioner.keypoints,
                                          patterns=positioner.patterns, verified_below_score=detector.conf_threshold)  # fmt: skip
            detector.conf_threshold = low_score
        pipeline = PositioningPipeline(detector, positioner)
        # Frames side by side each get one OpenCV thread, as each gets one onnxruntime thread.
        cv2.setNumThreads(1 if mode == "parallel" else threads)
        figures, estimates = bench_run(pipeline, frames, mode, passes, warmup, workers)
        row = {
            "model": str(path),
            "imgsz": list(model.input_size),  # [height, width] of the network input
            "precision": str(model.metadata.get("quantization", "fp32")),
            "exported_from": model.metadata.get("exported_from"),
            "onnxruntime_threads": ort_threads,
            "low_score": low_score,
            **figures,
            "localisation": accuracy_figures(estimates, paths, data),
        }
        if reference is None:
            reference = estimates
        else:
            row["same_poses_as_" + modes[0]] = same_poses(reference, estimates)
        rows.append(row)
        stages = " + ".join(f"{s} {row['stage_ms'][s]['p50']:.2f}" for s in STAGES)
        rate = row["localisation"]
        print(f"{Path(path).name} {row['imgsz'][0]}x{row['imgsz'][1]} {row['precision']} {mode} (ort {ort_threads} thr): "
              f"{row['fps']:.1f} FPS (from thread CPU {row['fps_from_thread_cpu'] or 0:.1f}), p50 {stages} ms; localised {rate['localised']}/{rate['frames']}"
              + (f", localisable {rate['localised_localisable']}/{rate['localisable_frames']}" if "localisable_frames" in rate else "")
              + f"; load {row['load_before']['load_average_1_5_15min']}", file=sys.stderr)  # fmt: skip
    return rows


def bench_pnp_on_labels(data: Path, positioner: MarkerPositioner, repeats: int = 3) -> dict | None:
    """Refine + PnP alone with the ground-truth boxes of the test split (real marker counts per frame)."""
    paths = sorted((data / "images" / "test").glob("*.png"))
    if not paths:
        return None
    camera = positioner.camera
    frames = [
        (
            cv2.imread(str(p), cv2.IMREAD_COLOR),
            read_marker_labels(data / "labels" / "test" / f"{p.stem}.txt", camera.image_width, camera.image_height),
        )
        for p in paths
    ]
    refine, pnp, cpu, markers = [], [], [], []
    load_before = machine_load()
    for _ in range(repeats):
        for image, observations in frames:
            start, cpu_start = time.perf_counter(), time.process_time()
            keypoints = positioner.frame_keypoints(observations, image)
            middle = time.perf_counter()
            positioner.solve_frame(keypoints)
            end = time.perf_counter()
            refine.append(1000.0 * (middle - start))
            pnp.append(1000.0 * (end - middle))
            cpu.append(1000.0 * (time.process_time() - cpu_start))
            markers.append(len(observations))
    return {"refine_ms": _percentiles(refine), "pnp_ms": _percentiles(pnp), "cpu_ms_mean": statistics.fmean(cpu),
            "markers_per_frame_mean": statistics.fmean(markers), "frames": len(frames), "repeats": repeats,
            "load_before": load_before, "load_after": machine_load()}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, action="append", default=[], help="detector ONNX file (repeatable)")
    parser.add_argument("--untrained", choices=sorted(UNTRAINED), action="append", default=[], help="export this variant untrained")
    parser.add_argument("--ckpt", type=Path, action="append", default=[],
                        help="trained checkpoint, exported here at every --imgsz (repeatable)")  # fmt: skip
    parser.add_argument("--imgsz", type=parse_size, nargs="+", default=[(320, 320), (640, 640)],
                        help="input sizes for --untrained and --ckpt: N (square) or HxW (default 320 640)")  # fmt: skip
    parser.add_argument("--int8", action="store_true",
                        help="also time each model quantized to INT8 (scripts/bench_deploy.py's recipe, calibrated on the train split)")  # fmt: skip
    parser.add_argument("--data", type=Path, default=Path("datasets/markers_small"), help="markers dataset (camera.yaml, markers.csv, test images)")
    parser.add_argument("--keypoints", choices=KEYPOINT_MODES[:2], default="refined", help="PnP keypoints (default refined)")
    parser.add_argument("--low-score", type=float, metavar="S",
                        help="detector boxes down to score S, those under the model's threshold counted only where their bits are read")  # fmt: skip
    parser.add_argument("--modes", nargs="+", choices=MODES, default=["sequential", "pipelined"],
                        help="runners to time (default sequential pipelined; parallel = whole frames on --workers threads)")  # fmt: skip
    parser.add_argument("--workers", type=int, default=2, help="threads of the parallel mode, one frame each (default 2)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime and OpenCV threads, sequential mode (default 2)")
    parser.add_argument("--pipeline-threads", type=int, default=1,
                        help="onnxruntime threads in pipelined and parallel modes (default 1: the other core runs the geometry / the other frame)")  # fmt: skip
    parser.add_argument("--frames", type=int, default=60, help="test frames (default 60, the small set's whole split)")
    parser.add_argument("--passes", type=int, default=2, help="timed passes over the frames per run (default 2)")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_positioning.json"))
    args = parser.parse_args(argv)
    if not args.model and not args.untrained and not args.ckpt:
        parser.error("give --model FILE.onnx, --ckpt CHECKPOINT or --untrained VARIANT")
    for path in args.ckpt:
        if not path.is_file():
            parser.error(f"--ckpt {path}: no such file")
    for path in args.model:
        if not path.is_file():
            parser.error(f"--model {path}: no such file")

    cv2.setNumThreads(args.threads)
    data = args.data if (args.data / "camera.yaml").is_file() else None
    if data is not None:
        camera = read_camera_yaml(data / "camera.yaml")
        markers = read_markers_csv(data / "markers.csv")
    else:
        print(f"{args.data}: no markers dataset; timing PnP on random frames (it will report no_markers)", file=sys.stderr)
        from vloc_runtime.formats import CameraModel, Marker

        camera = CameraModel.from_intrinsics(500, 500, 320, 240, 640, 480)
        markers = {0: Marker(0, 0, 0, 0, 0.5, 0)}
    # The markers' printed bits, as positioning_table.py and `vloc-runtime pnp --patterns` use them.
    patterns = dataset_patterns(data) if data is not None else None
    positioner = MarkerPositioner(camera, markers, args.keypoints, patterns=patterns)
    frames, paths = load_frames(data, args.frames, (camera.image_width, camera.image_height))

    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load_at_start = machine_load()
    models = list(args.model)
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        for variant in args.untrained:
            for size in args.imgsz:
                models.append(export_untrained(variant, size, Path(scratch)))
        # One folder per input file: two checkpoints (or models) with the same file name, e.g. two
        # runs' best.ckpt, must not overwrite each other's exports.
        for index, ckpt in enumerate(args.ckpt):
            folder = scratch_folder(Path(scratch), f"ckpt{index}")
            for size in args.imgsz:
                models.append(export_checkpoint(ckpt, size, folder))
        if args.int8:
            from bench_deploy import quantize_int8

            if data is None:
                parser.error("--int8 calibrates on the markers set's train split: give --data")
            models += [quantize_int8(path, scratch_folder(Path(scratch), f"int8_{index}") / f"{Path(path).stem}.int8.onnx", data / "images" / "train")
                       for index, path in enumerate(list(models))]  # fmt: skip
        for path in models:
            rows = bench_model(path, positioner, frames, paths, data, args.modes, args.threads, args.pipeline_threads,
                               args.passes, args.warmup, args.low_score, args.workers)  # fmt: skip
            for row in rows:
                if str(path).startswith(scratch):
                    made = "untrained export" if "untrained" in Path(path).name else "export of --ckpt"
                    if row["precision"] == "int8":
                        made = "int8 of an fp32 file above"
                    exported = row.get("exported_from")
                    source = exported.get("ckpt_path") if isinstance(exported, dict) else None
                    row["model"] = f"{Path(path).name} (made by this script: {made}" + (f" {source})" if source else ")")
            results += rows
    report = {
        "started_utc": started,
        "load_at_start": load_at_start,
        "load_at_end": machine_load(),
        "pnp_with_ground_truth_boxes": bench_pnp_on_labels(data, positioner) if data is not None else None,
        "keypoints": args.keypoints,
        "threads": args.threads,
        "pipeline_threads": args.pipeline_threads,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "machine": platform.platform(),
        "processor": platform.processor(),
        "data": str(args.data),
        "frames": len(frames),
        "command": " ".join(["python", "scripts/bench_positioning.py", *(sys.argv[1:] if argv is None else argv)]),
        "results": results,
        "goal": {"fps_at_320": 100, "fps_at_640": 25, "localised_share_localisable": 0.97, "paper_fps_gpu": 62},
    }
    atomic_write_text(args.out, json.dumps(json_safe(report), indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
