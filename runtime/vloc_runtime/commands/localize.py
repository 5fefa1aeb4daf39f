"""``vloc-runtime localize``: visual odometry corrected by Siamese loop closures against a keyframe map.

The flight's frames (``--images``, sorted file-name order) run through monocular visual
odometry (metric scale from ``--altitude-m`` or an ``--altimeter`` CSV). Every ``--csr``
metres of VO-estimated travel the current frame's embedding is searched in the map built by
``vloc-runtime map-build`` from a learning flight; the nearest keyframes within
``--search-radius`` metres of the current estimate and under the distance threshold are
verified (ORB + RANSAC homography + planar PnP, giving the camera's metric pose) and the
first that passes corrects the trajectory:

- ``--correction reset`` (seed 000's): the pose snaps to the matched keyframe's pose composed
  with the verified keyframe->current pose (``--no-verify``: to the keyframe's own pose);
- ``--correction graph``: GTSAM pose graph (ISAM2, robust Cauchy loop factors); the pose
  written for frame t uses frames <= t only (online);
- ``--correction none``: the odometry alone (no map queries).

Timestamps: ``--timestamps`` (TUM/KITTI poses or a meta.csv with ``timestamp_s``), else
those of ``--truth``, else the frame index. Initial pose: the first ``--truth`` pose, else
``--initial-pose "tx ty tz qx qy qz qw"``, else nadir above the origin at the first altitude.

Writes into ``--out``: ``vo.tum`` (the odometry alone from the initial pose, never corrected:
the same as a ``--correction none`` run), ``corrected.tum``, ``odometry.csv`` (per frame: status, tracks, inliers,
parallax, ms), ``loops.csv`` (per query: keyframe, embedding distance, verification
inliers, accepted, correction in metres), ``trajectory.png`` (top view: truth, VO,
corrected, loop events), ``summary.json`` (which map / learning pass against which flight,
settings, counts, CPU time) and, with ``--truth``, ``metrics.json`` (average and final
drift in cm, ATE, RPE for VO and corrected). The summary is printed on stdout.

Examples::

    vloc-runtime map-build --model siamese.onnx --images flight/loop/learning/images \\
        --poses flight/loop/learning/poses.txt --lsr 0.125 --out maps/loop
    vloc-runtime localize --model siamese.onnx --camera flight/camera.yaml --map maps/loop \\
        --images flight/loop/localization/images --altitude-m 5 \\
        --truth flight/loop/localization/poses.txt --correction graph --csr 0.5 --out runs/loop_graph
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from vloc_runtime.formats import (
    FormatError,
    Trajectory,
    atomic_write_text,
    read_camera_yaml,
    read_trajectory,
    write_tum,
)
from vloc_runtime.images import list_images
from vloc_runtime.progress import progress
from vloc_runtime.subcommands import CommandError

ROBUST = ("cauchy", "huber", "geman_mcclure", "none")


def read_timestamps(path: Path, count: int) -> np.ndarray:
    """Timestamps from a trajectory file or a CSV with a ``timestamp_s`` (or ``timestamp``) column."""
    if path.suffix.lower() == ".csv":
        if not path.is_file():
            raise FormatError(path, "timestamps file not found")
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
        column = next((c for c in ("timestamp_s", "timestamp") if rows and c in rows[0]), None)
        if column is None:
            raise FormatError(path, "expected a timestamp_s or timestamp column", 1)
        try:
            stamps = np.array([float(row[column]) for row in rows])
        except ValueError:
            raise FormatError(path, f"non-numeric value in column {column}") from None
    else:
        stamps = read_trajectory(path).timestamps
    if len(stamps) != count:
        raise CommandError(f"{path} has {len(stamps)} timestamps but the flight has {count} images")
    return stamps


def parse_initial_pose(text: str) -> np.ndarray:
    from vloc_runtime.geometry import quaternion_to_rotation

    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        values = []
    if len(values) != 7 or not all(math.isfinite(v) for v in values) or np.linalg.norm(values[3:]) < 1e-9:
        raise CommandError(f"--initial-pose {text!r}: expected 7 numbers 'tx ty tz qx qy qz qw'")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_rotation(np.array(values[3:]))
    pose[:3, 3] = values[:3]
    return pose


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    parser.add_argument("--model", required=True, type=Path, help="the Siamese branch the map was built with")
    parser.add_argument("--camera", required=True, type=Path, help="camera.yaml (OpenCV FileStorage)")
    parser.add_argument("--map", required=True, type=Path, help="keyframe map folder (vloc-runtime map-build)")
    parser.add_argument("--images", required=True, type=Path, help="the flight's frames, sorted file-name order")
    scale = parser.add_mutually_exclusive_group(required=True)
    scale.add_argument("--altitude-m", type=float, help="scale source: constant height above the ground plane z = 0")
    scale.add_argument("--altimeter", type=Path, help="scale source: CSV timestamp,altitude_m")
    parser.add_argument("--timestamps", type=Path, help="per-image timestamps: TUM/KITTI file or CSV with timestamp_s")
    parser.add_argument("--truth", type=Path, help="true poses (TUM/KITTI, one per image): initial pose + metrics.json")
    parser.add_argument("--initial-pose", help="'tx ty tz qx qy qz qw' camera-to-world start (when no --truth)")
    parser.add_argument("--correction", choices=("none", "reset", "graph"), default="graph", help="default graph")
    parser.add_argument("--csr", type=float, default=0.5, help="metres of VO travel between map queries (default 0.5)")
    parser.add_argument("--threshold", type=float, help="embedding distance threshold (default: the model's)")
    parser.add_argument("--search-radius", type=float, default=3.0,
                        help="only keyframes within this many metres of the current estimate (0: anywhere; default 3)")
    parser.add_argument("--search-k", type=int, default=20, help="nearest keyframes asked from the map (default 20)")
    parser.add_argument("--top-k", type=int, default=3, help="candidates verified per query, best first (default 3)")
    parser.add_argument("--no-verify", action="store_true", help="accept the best embedding match without verification")
    parser.add_argument("--min-inliers", type=int, default=30, help="verification: RANSAC inliers needed (default 30)")
    parser.add_argument("--robust", choices=ROBUST, default="cauchy", help="graph: loop-factor kernel (default cauchy)")
    parser.add_argument("--vo-method", choices=("homography", "essential"), default="homography", help="VO motion model")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--quiet", action="store_true", help="no progress output on stderr")


def _metrics(estimate: np.ndarray, truth: np.ndarray, timestamps: np.ndarray, reference: Trajectory) -> dict:
    """Seed 000's drift figures (vloc_runtime.trajectory_metrics.drift_metrics) plus ATE / RPE, frame for frame."""
    from vloc_runtime.trajectory_metrics import drift_errors, drift_metrics, trajectory_metrics

    scores = trajectory_metrics(Trajectory.from_matrices(timestamps, estimate), reference)
    return {
        **drift_metrics(estimate, truth),
        "max_drift_cm": float(drift_errors(estimate, truth).max() * 100),
        "ate_rmse_m": scores.get("ate_rmse_m", math.nan),
        "rpe_trans_m": scores.get("rpe_trans_m", math.nan),
        "rpe_rot_deg": scores.get("rpe_rot_deg", math.nan),
        "frames": len(estimate),
    }


def run(args: argparse.Namespace) -> int:
    from vloc_runtime.altitude import AltimeterCSV, FixedAltitude
    from vloc_runtime.commands.map_build import file_sha256, read_image
    from vloc_runtime.embedding import SiameseEmbedder
    from vloc_runtime.keyframe_map import KeyframeMap
    from vloc_runtime.localization import LOOP_COLUMNS, LocalizationConfig, LocalizationSystem
    from vloc_runtime.loop_correction import GraphNoise
    from vloc_runtime.odometry import OdometryConfig, VisualOdometry, nadir_pose, write_odometry_csv
    from vloc_runtime.place_verification import PlaceVerifier, VerificationConfig
    from vloc_runtime.trajectory_metrics import json_safe
    from vloc_runtime.trajectory_plot import LoopMark, write_top_view

    started = time.perf_counter()
    cpu_started = time.process_time()
    if not args.model.is_file():
        raise CommandError(f"{args.model}: model file not found")
    if not args.map.is_dir():
        raise CommandError(f"{args.map}: map folder not found (build one with vloc-runtime map-build)")
    images = list_images(args.images)
    camera = read_camera_yaml(args.camera)
    keyframe_map = KeyframeMap.load(args.map)
    map_info = keyframe_map.metadata
    model_sha = file_sha256(args.model)
    if map_info.get("model_sha256") not in (None, model_sha):
        raise CommandError(f"{args.map} was built with {map_info.get('model')} (another model than {args.model}); "
                           "rebuild it with map-build --model or pass the map's model")  # fmt: skip
    embedder = SiameseEmbedder(args.model)
    if embedder.embedding_dim != keyframe_map.embedding_dim:
        raise CommandError(f"{args.model} gives {embedder.embedding_dim}-d embeddings but {args.map} holds "
                           f"{keyframe_map.embedding_dim}-d ones")  # fmt: skip
    threshold = embedder.distance_threshold if args.threshold is None else args.threshold
    if not math.isfinite(threshold):
        raise CommandError(f"{args.model}: the model carries no validation distance threshold; pass --threshold")
    truth = read_trajectory(args.truth) if args.truth is not None else None
    if truth is not None and len(truth) != len(images):
        raise CommandError(f"{args.truth} has {len(truth)} poses but {args.images} has {len(images)} images; "
                           "expected one pose per image in sorted file-name order")  # fmt: skip
    if args.timestamps is not None:
        timestamps = read_timestamps(args.timestamps, len(images))
    elif truth is not None:
        timestamps = truth.timestamps.copy()
    else:
        timestamps = np.arange(len(images), dtype=np.float64)
    scale = FixedAltitude(args.altitude_m) if args.altitude_m is not None else AltimeterCSV.read(args.altimeter)
    if truth is not None:
        initial_pose, initial_source = truth.matrices()[0], f"first pose of {args.truth}"
    elif args.initial_pose is not None:
        initial_pose, initial_source = parse_initial_pose(args.initial_pose), "--initial-pose"
    else:
        initial_pose = nadir_pose(scale.altitude_at(float(timestamps[0])))
        initial_source = "nadir above the origin at the first altitude"
    search_radius = None if args.search_radius is not None and args.search_radius <= 0 else args.search_radius
    config = LocalizationConfig(
        correction=args.correction, csr_m=args.csr, search_k=args.search_k, top_k=args.top_k,
        search_radius_m=search_radius, distance_threshold=threshold, verify=not args.no_verify,
        noise=GraphNoise(robust=args.robust),
    )  # fmt: skip
    map_root = args.map.resolve()

    def keyframe_image(index: int) -> np.ndarray:
        name = Path(keyframe_map.file_names[index])
        path = name if name.is_absolute() else map_root / name
        if not path.is_file():
            raise CommandError(f"{args.map}: keyframe image {path} not found (verification needs the learning "
                               "images; move them back or pass --no-verify)")  # fmt: skip
        return read_image(path)

    odometry = VisualOdometry(camera, scale, OdometryConfig(method=args.vo_method), initial_pose)
    verifier = PlaceVerifier(camera, VerificationConfig(min_inliers=args.min_inliers))
    system = LocalizationSystem(odometry, embedder, keyframe_map, keyframe_image, verifier, config, scale.altitude_at)
    # The corrected run re-anchors its odometry after each loop, which changes the attitude its
    # later motion estimates start from; the VO-alone baseline is a second, never-corrected
    # odometry over the same frames (what --correction none computes), outside the cost counters.
    baseline = VisualOdometry(camera, scale, OdometryConfig(method=args.vo_method), initial_pose)
    results, vo_poses = [], []
    for index in progress(list(range(len(images))), f"localize ({args.correction})") if not args.quiet else range(len(images)):
        image = read_image(images[index])
        results.append(system.process(image, float(timestamps[index]), images[index].name))
        if args.correction == "none":
            vo_poses.append(results[-1].vo_pose)
        else:
            vo_poses.append(baseline.process(image, float(timestamps[index])).pose)

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    vo = np.stack(vo_poses)
    corrected = np.stack([r.corrected_pose for r in results])
    write_tum(out / "vo.tum", Trajectory.from_matrices(timestamps, vo))
    write_tum(out / "corrected.tum", Trajectory.from_matrices(timestamps, corrected))
    write_odometry_csv(out / "odometry.csv", [r.step for r in results])
    events = [r.loop for r in results if r.loop is not None]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(LOOP_COLUMNS)
    writer.writerows(event.row() for event in events)
    atomic_write_text(out / "loops.csv", buffer.getvalue())
    positions = keyframe_map.positions
    marks = [LoopMark(e.position[:2], e.accepted, tuple(positions[e.keyframe, :2]) if e.accepted else None) for e in events]
    paths = {"map": positions}
    if truth is not None:
        paths["truth"] = truth.positions
    paths["vo"] = vo[:, :3, 3]
    if args.correction != "none":
        paths["corrected"] = corrected[:, :3, 3]
    title = f"flight {args.images} | map {args.map} | {args.correction}"
    write_top_view(out / "trajectory.png", paths, marks, title)

    accepted = sum(e.accepted for e in events)
    statuses: dict[str, int] = {}
    for r in results:
        statuses[r.step.status] = statuses.get(r.step.status, 0) + 1
    reset_target = ("keyframe pose composed with the verified keyframe->current pose" if config.verify
                    else "the matched keyframe's own pose")  # fmt: skip
    summary = {
        "flight_images": str(args.images.resolve()),
        "frames": len(images),
        "map": str(map_root),
        "map_learning_images": map_info.get("learning_images"),
        "map_keyframes": len(keyframe_map),
        "map_lsr_m": map_info.get("lsr_m"),
        "model": str(args.model.resolve()),
        "correction": args.correction,
        "correction_target": {"none": "no correction", "reset": f"reset to the {reset_target}",
                              "graph": f"pose-graph loop factor at the {reset_target} (online ISAM2 estimate)"}[args.correction],
        "verification": config.verify,
        "csr_m": args.csr,
        "distance_threshold": threshold,
        "search_radius_m": search_radius,
        "scale_source": f"altitude {args.altitude_m} m" if args.altitude_m is not None else f"altimeter {args.altimeter}",
        "initial_pose": initial_source,
        "queries": len(events),
        "loops_accepted": accepted,
        "odometry_statuses": statuses,
        "vo_ms_mean": float(np.mean([r.step.ms for r in results])),
        **system.costs.as_dict(),
        "cpu_s_command": time.process_time() - cpu_started,
        "wall_s": time.perf_counter() - started,
    }
    if truth is not None:
        truth_matrices = truth.matrices()
        metrics = {"vo": _metrics(vo, truth_matrices, timestamps, truth),
                   "corrected": _metrics(corrected, truth_matrices, timestamps, truth),
                   "flight_images": summary["flight_images"], "map": summary["map"], "truth": str(args.truth.resolve()),
                   "correction": args.correction,
                   "definition": "drift = Euclidean distance between estimated and true camera positions per frame "
                                 "(no alignment; both start at the first true pose); avg = mean over the flight's "
                                 "frames, final = at its last frame; ATE after SE(3) Umeyama alignment"}  # fmt: skip
        atomic_write_text(out / "metrics.json", json.dumps(json_safe(metrics), indent=2) + "\n")
        summary["avg_drift_cm"] = {"vo": metrics["vo"]["avg_drift_cm"], "corrected": metrics["corrected"]["avg_drift_cm"]}
    atomic_write_text(out / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    sys.stdout.write(json.dumps(json_safe(summary), indent=2) + "\n")
    if not args.quiet:
        drift = ""
        if truth is not None:
            drift = f"; average drift VO {summary['avg_drift_cm']['vo']:.1f} cm, corrected {summary['avg_drift_cm']['corrected']:.1f} cm"
        print(f"{len(images)} frames, {accepted}/{len(events)} loops accepted{drift} -> {out}", file=sys.stderr)
    return 0
