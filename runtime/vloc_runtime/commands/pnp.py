"""``vloc-runtime pnp``: the UAV's position in the world from markers seen in each image.

Examples::

    # detector + PnP, scored against the split's true poses, grouped by camera angle / altitude
    vloc-runtime pnp --model lightv8n.onnx --camera datasets/markers/camera.yaml \\
        --markers datasets/markers/markers.csv --images datasets/markers/images/test \\
        --truth datasets/markers/poses/test.txt --keypoints refined --out outputs/pnp/lightv8n
    # geometry only: ground-truth boxes (or corners) from the labels instead of a detector
    vloc-runtime pnp --oracle-labels datasets/markers/labels/test --keypoints label-corners ...
    # two threads: the network on frame t+1 while frame t's keypoints and pose are solved (same poses)
    vloc-runtime pnp --model lightv8n.onnx --pipeline --threads 1 ...
    # whole frames on 2 threads at once, each onnxruntime run on 1 thread (same poses, in order)
    vloc-runtime pnp --model lightv8n.onnx --workers 2 --threads 1 ...

Writes ``OUT/trajectory.tum`` (localised frames; timestamp = frame index in sorted
file-name order, as the dataset's poses.txt), ``OUT/poses.csv`` (every frame: status,
position, orientation, markers used, reprojection error, and errors when --truth is
given) and, with --truth, ``OUT/metrics.json``; the JSON summary is printed on stdout. It
holds the share of frames localised, and of the localisable ones (at least 4 markers whole in
view according to the ground-truth labels, ``--labels``, found by themselves in the markers
dataset layout), the failures by status, and each stage's p50 / p95 time.
Frames that cannot be solved (too few markers, collinear markers, unknown ids, a pose
below the ground) get a status and the run goes on.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.formats import (
    FormatError,
    Trajectory,
    atomic_write_text,
    read_camera_yaml,
    read_markers_csv,
    read_trajectory,
    write_tum,
)
from vloc_runtime.images import list_images
from vloc_runtime.marker_observations import localisable_mask
from vloc_runtime.positioning import (
    KEYPOINT_MODES,
    MarkerPositioner,
    PoseEstimate,
    localisation_rates,
    read_marker_labels,
    read_marker_patterns,
)
from vloc_runtime.positioning_pipeline import (
    STAGES,
    FrameResult,
    PositioningPipeline,
    run_parallel,
    run_pipelined,
    run_sequential,
)
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError
from vloc_runtime.trajectory_metrics import json_safe, positioning_report

CSV_COLUMNS = (
    "image", "timestamp", "status", "x", "y", "z", "qx", "qy", "qz", "qw", "markers_used", "num_points",
    "num_inliers", "reprojection_error_px", "method", "message",
)  # fmt: skip
TRUTH_COLUMNS = ("true_x", "true_y", "true_z", "err_x_cm", "err_y_cm", "err_z_cm", "err_3d_cm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__.split("\n\n", 1)[1]
    parser.add_argument(
        "--model",
        type=Path,
        help="exported marker detector (vloc_task=detect); not needed with --oracle-labels",
    )
    parser.add_argument(
        "--camera", type=Path, required=True, help="OpenCV FileStorage camera.yaml (intrinsics + distortion)"
    )
    parser.add_argument(
        "--markers",
        type=Path,
        required=True,
        help="marker map CSV: id,x,y,z,size_m,yaw_deg (class id = marker id)",
    )
    parser.add_argument(
        "--images",
        type=Path,
        required=True,
        metavar="DIR",
        help="folder of images, processed in sorted name order",
    )
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="where trajectory.tum, poses.csv, metrics.json go",
    )
    parser.add_argument(
        "--truth", type=Path, help="true camera-to-world poses (TUM or KITTI), one per image in sorted order"
    )
    parser.add_argument(
        "--keypoints",
        choices=KEYPOINT_MODES,
        default="refined",
        help="refined (default): fit each marker's square inside its box; box-centre: marker centre = box centre (the paper); "
        "label-corners: corners from --oracle-labels (geometry only)",
    )
    parser.add_argument(
        "--patterns",
        type=Path,
        help="marker data bits (JSON, scripts/export_marker_patterns.py): the corner order and the marker id are read "
        "from the image, so one marker suffices and a misclassified marker is corrected "
        "(default: marker_patterns.json next to --markers, if present)",
    )
    parser.add_argument(
        "--trust-detector-ids",
        action="store_true",
        help="with --patterns, use the bits for the corner order only and keep the detector's class as the marker id",
    )
    parser.add_argument(
        "--oracle-labels", type=Path, metavar="DIR", help="YOLO labels to use instead of the detector's boxes"
    )
    parser.add_argument(
        "--labels",
        type=Path,
        metavar="DIR",
        help="ground-truth YOLO pose labels, to count the localisable frames (>= 4 markers whole in view; "
        "default: <set>/labels/<split> next to --images, if present)",
    )
    parser.add_argument(
        "--pipeline",
        action="store_true",
        help="run the network (and image reading) of frame t+1 on a second thread while frame t's keypoints and "
        "pose are solved: the same poses, faster on 2+ cores",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="N",
        help="run whole frames on N threads at once (results in frame order, the same poses); with --threads 1, "
        "N runs of the network fill N cores (default 1: one frame at a time)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        help="onnxruntime intra-op threads (default: its own, all cores; with --pipeline, 1 leaves a core to the "
        "geometry)",
    )
    parser.add_argument(
        "--meta",
        type=Path,
        help="per-image CSV with tilt_deg, altitude_m (default: <set>/meta/<split>.csv if present)",
    )
    parser.add_argument(
        "--altitude-levels",
        type=float,
        nargs="+",
        metavar="M",
        help="nominal altitudes to group by (default: altitudes_m of the set's dataset.yaml)",
    )
    parser.add_argument(
        "--score-threshold", type=float, help="detector confidence threshold (default: the model's metadata)"
    )
    parser.add_argument(
        "--low-score",
        type=float,
        metavar="S",
        help="run the detector down to score S; detections below the usual threshold (the model's or --score-threshold) "
        "count only where the marker's printed bits are read (refined keypoints with patterns): faint markers, no false boxes",
    )
    parser.add_argument(
        "--min-markers",
        type=int,
        default=1,
        help="markers with found squares that must agree on a pose (default 1: one marker whose bits are read gives a "
        "pose; 2 drops those weak single-marker poses)",
    )
    parser.add_argument(
        "--ransac-threshold", type=float, default=6.0, help="RANSAC reprojection threshold in px (default 6)"
    )
    parser.add_argument(
        "--ransac-min-markers", type=int, default=5, help="use RANSAC from this many markers on (default 5)"
    )
    parser.add_argument(
        "--max-reprojection",
        type=float,
        default=3.0,
        help="a pose whose reprojection RMS exceeds this (px) is reported as 'inconsistent' (default 3)",
    )


def default_labels_path(images: Path) -> Path | None:
    """``<set>/images/<split>`` -> ``<set>/labels/<split>`` (the markers dataset layout)."""
    if images.parent.name == "images":
        candidate = images.parent.parent / "labels" / images.name
        return candidate if candidate.is_dir() else None
    return None


def default_meta_path(images: Path) -> Path | None:
    """``<set>/images/<split>`` -> ``<set>/meta/<split>.csv`` (the markers dataset layout)."""
    if images.parent.name == "images":
        candidate = images.parent.parent / "meta" / f"{images.name}.csv"
        return candidate if candidate.is_file() else None
    return None


def dataset_altitude_levels(images: Path) -> list[float] | None:
    """The nominal altitudes (``altitudes_m: [...]``) of a generated set's dataset.yaml, if any."""
    if images.parent.name != "images":
        return None
    path = images.parent.parent / "dataset.yaml"
    if not path.is_file():
        return None
    for line in path.read_text(errors="replace").splitlines():
        match = re.match(r"\s*altitudes_m:\s*\[([^\]]*)\]", line)
        if match:
            try:
                return [float(v) for v in match.group(1).split(",") if v.strip()]
            except ValueError:
                return None
    return None


def read_groups(
    path: Path, images: list[Path], altitude_levels: list[float] | None = None
) -> dict[str, list[object]]:
    """tilt_deg and altitude_m per image from a meta CSV (column ``image`` = file name).

    Altitudes are snapped to the nearest of ``altitude_levels`` (the flight plan's nominal
    heights; the drone never holds them exactly), else rounded to 0.5 m.
    """
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        if "image" not in columns:
            raise FormatError(path, f"missing column image; found {','.join(columns)}", 1)
        rows = {Path(row["image"]).name: row for row in reader}
    groups: dict[str, list[object]] = {}
    for column in ("tilt_deg", "altitude_m"):
        if column not in columns:
            continue
        labels = []
        for image in images:
            row = rows.get(image.name)
            if row is None:
                raise FormatError(path, f"no row for image {image.name}")
            try:
                value = float(row[column])
            except ValueError:
                raise FormatError(
                    path, f"field {column}: {row[column]!r} for {image.name} is not a number"
                ) from None
            if column == "tilt_deg":
                labels.append(round(value))
            elif altitude_levels:
                labels.append(min(altitude_levels, key=lambda level: abs(level - value)))
            else:
                labels.append(round(value * 2) / 2)
        groups[column] = labels
    return groups


def make_detector(model: Path, score_threshold: float | None = None, threads: int | None = None):
    """The runtime's marker detector over an exported ``detect`` ONNX file (metadata checked on load)."""
    from vloc_runtime.detection import Detector
    from vloc_runtime.model import load_onnx

    return Detector(load_onnx(model, "detect", threads=threads), conf_threshold=score_threshold)


def stage_percentiles(results: list[FrameResult]) -> dict[str, dict[str, float]]:
    """p50 / p95 / mean wall time (ms) of each stage over the frames."""
    summary = {}
    for stage in STAGES:
        values = [r.stage_ms[stage] for r in results if stage in r.stage_ms]
        if values:
            summary[stage] = {
                "p50": float(np.percentile(values, 50)),
                "p95": float(np.percentile(values, 95)),
                "mean": float(np.mean(values)),
            }
    return summary


def run(args: argparse.Namespace) -> dict:
    camera = read_camera_yaml(args.camera)
    markers = read_markers_csv(args.markers)
    images = list_images(args.images)
    if args.keypoints == "label-corners" and args.oracle_labels is None:
        raise CommandError(
            "--keypoints label-corners needs --oracle-labels (the label keypoints are the corners)"
        )
    if args.oracle_labels is None and args.model is None:
        raise CommandError("give --model (a detector ONNX file) or --oracle-labels (ground-truth boxes)")
    if args.oracle_labels is not None and not args.oracle_labels.is_dir():
        raise CommandError(f"{args.oracle_labels}: not a directory of YOLO label files")
    if args.pipeline and args.oracle_labels is not None:
        raise CommandError("--pipeline overlaps the detector with the geometry; it needs --model, not --oracle-labels")
    if args.workers < 1:
        raise CommandError(f"--workers {args.workers}: expected at least 1")
    if args.workers > 1 and (args.pipeline or args.oracle_labels is not None):
        raise CommandError("--workers runs whole detector frames in parallel; it needs --model and cannot be combined with --pipeline")
    if args.min_markers < 1:
        raise CommandError(f"--min-markers {args.min_markers}: expected at least 1")
    if args.threads is not None and args.threads < 1:
        raise CommandError(f"--threads {args.threads}: expected at least 1")
    labels_dir = args.labels or default_labels_path(args.images)
    if args.labels is not None and not args.labels.is_dir():
        raise CommandError(f"{args.labels}: not a directory of YOLO label files")
    truth = read_trajectory(args.truth) if args.truth else None
    if truth is not None and len(truth) != len(images):
        raise CommandError(
            f"{args.truth}: {len(truth)} poses for {len(images)} images; expected one pose per image in sorted order"
        )
    meta_path = args.meta or default_meta_path(args.images)
    levels = args.altitude_levels or dataset_altitude_levels(args.images)
    groups = read_groups(meta_path, images, levels) if meta_path else {}

    patterns_path = args.patterns or (args.markers.parent / "marker_patterns.json")
    patterns = read_marker_patterns(patterns_path) if args.patterns or patterns_path.is_file() else None
    if patterns is None and args.keypoints == "refined":
        print(
            f"note: no marker patterns ({patterns_path} is absent): marker ids come from the detector's classes and "
            "each square's corner order from geometry alone, which localises fewer frames; pass --patterns FILE "
            "(scripts/export_marker_patterns.py writes the synthetic world's) to read both from the printed bits",
            file=sys.stderr,
        )
    unknown_patterns = sorted(set(patterns or {}) - set(markers))
    if unknown_patterns:
        raise CommandError(
            f"{patterns_path}: patterns for marker id(s) {unknown_patterns} that {args.markers} does not list"
        )
    detector = None
    if args.oracle_labels is None:
        detector = make_detector(args.model, args.score_threshold, args.threads)
    verified_below = None
    if args.low_score is not None:
        if detector is None or patterns is None or args.keypoints != "refined" or args.trust_detector_ids:
            raise CommandError("--low-score needs --model, refined keypoints and marker patterns whose bits name the markers")
        if not 0 < args.low_score < detector.conf_threshold:
            raise CommandError(f"--low-score {args.low_score}: expected between 0 and the threshold {detector.conf_threshold}")
        verified_below, detector.conf_threshold = detector.conf_threshold, args.low_score
    positioner = MarkerPositioner(
        camera,
        markers,
        args.keypoints,
        verified_below_score=verified_below,
        min_markers=args.min_markers,
        ransac_min_markers=args.ransac_min_markers,
        ransac_threshold_px=args.ransac_threshold,
        max_reprojection_px=args.max_reprojection,
        patterns=patterns,
        identify_markers=not args.trust_detector_ids,
    )
    pipeline = PositioningPipeline(detector, positioner) if detector is not None else None

    def read(path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise CommandError(f"{path}: not a readable image")
        if (image.shape[1], image.shape[0]) != (camera.image_width, camera.image_height):
            raise CommandError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]} but {args.camera} describes "
                f"{camera.image_width}x{camera.image_height}; calibrate this camera mode or resize consistently"
            )
        return image

    results: list[FrameResult] = []
    started = time.perf_counter()
    if pipeline is None:
        for path in progress(images, "pnp", minimum=1):
            label = args.oracle_labels / f"{path.stem}.txt"
            observations = read_marker_labels(label, camera.image_width, camera.image_height)
            results.append(FrameResult(positioner.estimate(observations, read(path))))
    else:
        if args.workers > 1:
            frames = run_parallel(pipeline, (read(path) for path in images), workers=args.workers)
        else:
            runner = run_pipelined if args.pipeline else run_sequential
            # Images are read by the runner's network side (a second thread with --pipeline).
            frames = runner(pipeline, (read(path) for path in images))
        for result in progress(frames, "pnp", minimum=1, total=len(images)):
            results.append(result)
    elapsed = time.perf_counter() - started
    estimates = [r.estimate for r in results]

    args.out.mkdir(parents=True, exist_ok=True)
    localised = [i for i, e in enumerate(estimates) if e.ok]
    trajectory = Trajectory(
        np.array(localised, dtype=np.float64),
        np.array([estimates[i].position for i in localised]).reshape(-1, 3),
        np.array([estimates[i].quaternion for i in localised]).reshape(-1, 4),
    )
    write_tum(args.out / "trajectory.tum", trajectory)
    atomic_write_text(args.out / "poses.csv", _poses_csv(images, estimates, truth))

    localisable = (
        localisable_mask([labels_dir / f"{path.stem}.txt" for path in images]) if labels_dir is not None else None
    )
    rates = localisation_rates(estimates, localisable)
    summary: dict = {
        "frames": len(images),
        "status_counts": rates["status_counts"],
        **{key: value for key, value in rates.items() if key not in ("frames", "status_counts", "localised", "localised_share")},
        "labels": str(labels_dir) if labels_dir is not None else None,
        "keypoints": args.keypoints,
        "source": "oracle-labels" if pipeline is None else str(args.model),
        "patterns": str(patterns_path) if patterns else None,
        # Frames per second of the whole loop (image read, detection, keypoints, PnP).
        "fps": len(images) / elapsed if elapsed > 0 else math.nan,
        "pipelined": bool(args.pipeline),
        "workers": args.workers,
        "onnxruntime_threads": args.threads,
        "stage_ms": stage_percentiles(results),
        "trajectory": str(args.out / "trajectory.tum"),
        "poses_csv": str(args.out / "poses.csv"),
    }
    if truth is not None:
        report = positioning_report(
            [e.position if e.ok else None for e in estimates], truth.positions, groups
        )
        summary.update(report)
        atomic_write_text(args.out / "metrics.json", json.dumps(json_safe(summary), indent=2) + "\n")
        print(
            f"localised {report['localised']}/{report['frames']}; mean abs error X {report['err_x_cm']:.2f} cm, "
            f"Y {report['err_y_cm']:.2f} cm, Z {report['err_z_cm']:.2f} cm, 3D {report['err_3d_cm']:.2f} cm",
            file=sys.stderr,
        )
    print(json.dumps(json_safe(summary), indent=2))
    return 0


def _poses_csv(images: list[Path], estimates: list[PoseEstimate], truth: Trajectory | None) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS + (TRUTH_COLUMNS if truth is not None else ()))
    for index, (path, estimate) in enumerate(zip(images, estimates)):
        pose = [f"{v:.6f}" for v in estimate.position] if estimate.ok else [""] * 3
        quaternion = [f"{v:.8f}" for v in estimate.quaternion] if estimate.ok else [""] * 4
        error = f"{estimate.reprojection_error_px:.4f}" if estimate.ok else ""
        row = [path.name, index, estimate.status, *pose, *quaternion, " ".join(map(str, estimate.markers_used)),
               estimate.num_points, estimate.num_inliers, error, estimate.method, estimate.message]  # fmt: skip
        if truth is not None:
            true_position = truth.positions[index]
            row += [f"{v:.6f}" for v in true_position]
            if estimate.ok:
                difference = (estimate.position - true_position) * 100
                row += [f"{abs(v):.4f}" for v in difference] + [f"{np.linalg.norm(difference):.4f}"]
            else:
                row += [""] * 4
        writer.writerow(row)
    return buffer.getvalue()
