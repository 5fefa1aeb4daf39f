#!/usr/bin/env python
"""Visual odometry alone: accuracy on the synthetic flights and on EuRoC, and milliseconds per frame.

Examples::

    vloc-data generate flight --size paper --out datasets/flight_paper      # 640 x 480 frames
    python scripts/bench_odometry.py --data datasets/flight_paper --out outputs/bench_odometry.json
    python scripts/bench_odometry.py --data datasets/flight_small --methods homography --passes localization \\
        --save-dir outputs/vo_small --out outputs/bench_odometry_small.json

For every method (``homography``, ``essential``), trajectory (loop, figure8, s_shape) and
pass (localization, learning) the odometry runs from the first true pose with the flight's
fixed altitude (``dataset.yaml`` altitude_m, 5 m) as the scale source, on frames decoded
beforehand (the timing is the odometry alone: grey conversion, tracking, estimation,
integration; not PNG decoding). Accuracy is evo-equal (``vloc_runtime.trajectory_metrics``):
ATE RMSE after an SE(3) Umeyama alignment, average drift (mean position error with only the
first poses made to coincide, which they already do), the error at the flight's end, RPE.
Timing: wall-clock ms of ``VisualOdometry.process`` per frame (p50 / p95 / mean over every
frame after the first) and CPU ms (all threads), with OpenCV on ``--threads`` threads. The
load average is recorded: on a shared machine the wall clock includes waiting for a core.

EuRoC (``--euroc``, default ``../shared/data/euroc_V1_01_first30`` when present): cam0 with
its calibration from ``mav0/cam0/sensor.yaml`` (pinhole, radial-tangential), the ground truth
``groundtruth_tum.txt`` (body frame in the Vicon world) turned into camera poses with the
sensor's T_BS, the first camera pose as the initial pose and the ground-truth camera height
above the Vicon floor (z = 0) as an altimeter (the scale source). The vehicle is static in
these 30 frames, so the expected outcome is ``low_parallax`` holds and an ATE near zero.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.altitude import AltimeterCSV, FixedAltitude
from vloc_runtime.formats import (
    CameraModel,
    FormatError,
    Trajectory,
    atomic_write_text,
    read_camera_yaml,
    read_tum,
)
from vloc_runtime.odometry import METHODS, OdometryConfig, VisualOdometry, write_odometry_csv
from vloc_runtime.trajectory_metrics import json_safe, trajectory_metrics

TRAJECTORIES = ("loop", "figure8", "s_shape")
EXTRA_TRAJECTORIES = ("survey",)  # the paper-size set's 160 m lawn-mower flight
PASSES = ("localization", "learning")
GOAL_MS = 30.0
DEFAULT_EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_V1_01_first30"


def read_flight_altitude(dataset: Path) -> float:
    """``altitude_m`` from the flight set's dataset.yaml (a top-level scalar)."""
    path = dataset / "dataset.yaml"
    if not path.is_file():
        raise FormatError(path, "dataset.yaml not found (generate the set with vloc-data generate flight)")
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("altitude_m:"):
            try:
                return float(line.split(":", 1)[1])
            except ValueError:
                raise FormatError(path, f"altitude_m {line.split(':', 1)[1].strip()!r} is not a number", number) from None
    raise FormatError(path, "no top-level altitude_m")


def load_frames(paths: list[Path]) -> list[np.ndarray]:
    frames = []
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FormatError(path, "cannot decode image")
        frames.append(image)
    return frames


def run_sequence(frames, timestamps, camera, scale, config, initial_pose):
    """Steps plus per-frame wall and CPU milliseconds of ``process``."""
    odometry = VisualOdometry(camera, scale, config, initial_pose)
    steps, cpu_ms = [], []
    for frame, stamp in zip(frames, timestamps):
        clock = time.process_time()
        steps.append(odometry.process(frame, stamp))
        cpu_ms.append((time.process_time() - clock) * 1000.0)
    return steps, np.asarray([s.ms for s in steps]), np.asarray(cpu_ms)


def accuracy(steps, reference: Trajectory) -> dict:
    estimate = Trajectory.from_matrices([s.timestamp for s in steps], np.stack([s.pose for s in steps]))
    metrics = trajectory_metrics(estimate, reference, align="se3")
    return {
        "frames": len(steps),
        "ate_rmse_m": metrics["ate_rmse_m"],
        "avg_drift_m": metrics["avg_drift_m"],
        "end_error_m": float(np.linalg.norm(estimate.positions[-1] - reference.positions[-1])),
        "rpe_trans_m": metrics["rpe_trans_m"],
        "rpe_rot_deg": metrics["rpe_rot_deg"],
        "length_m": float(np.sum(np.linalg.norm(np.diff(reference.positions, axis=0), axis=1))),
        "statuses": dict(Counter(s.status for s in steps)),
        "orb_recoveries": sum(s.tracking == "orb" for s in steps),
        "median_tracks": float(np.median([s.tracks for s in steps])),
        "median_inliers": float(np.median([s.inliers for s in steps[1:]])) if len(steps) > 1 else 0.0,
    }, estimate


def summary(values: np.ndarray) -> dict:
    values = np.asarray(values, dtype=np.float64)
    if len(values) == 0:
        return {"p50": math.nan, "p95": math.nan, "mean": math.nan, "frames": 0}
    return {"p50": float(np.percentile(values, 50)), "p95": float(np.percentile(values, 95)),
            "mean": float(values.mean()), "frames": int(len(values))}


def save_run(save_dir: Path | None, name: str, steps, estimate: Trajectory) -> None:
    if save_dir is None:
        return
    from vloc_runtime.formats import write_tum

    write_tum(save_dir / f"{name}.tum", estimate)
    write_odometry_csv(save_dir / f"{name}.csv", steps)


def bench_flights(args, config_for) -> dict:
    camera = read_camera_yaml(args.data / "camera.yaml")
    altitude = read_flight_altitude(args.data)
    results: dict = {"dataset": str(args.data), "image_size": [camera.image_width, camera.image_height],
                     "scale_source": f"FixedAltitude({altitude:g} m) from dataset.yaml", "methods": {}}
    cache: dict[tuple[str, str], tuple[list[np.ndarray], Trajectory]] = {}
    for method in args.methods:
        config = config_for(method)
        wall_all, cpu_all, flights = [], [], {}
        for trajectory in args.trajectories:
            for pass_name in args.passes:
                folder = args.data / trajectory / pass_name
                if (trajectory, pass_name) not in cache:
                    reference = read_tum(folder / "poses.txt")
                    paths = sorted((folder / "images").glob("*.png"))
                    if len(paths) != len(reference):
                        raise FormatError(folder / "poses.txt", f"{len(reference)} poses for {len(paths)} images")
                    cache[(trajectory, pass_name)] = (load_frames(paths), reference)
                frames, reference = cache[(trajectory, pass_name)]
                steps, wall, cpu = run_sequence(frames, reference.timestamps, camera, FixedAltitude(altitude), config,
                                                reference.matrices()[0])
                scores, estimate = accuracy(steps, reference)
                scores["ms"] = summary(wall[1:])
                scores["cpu_ms"] = summary(cpu[1:])
                flights[f"{trajectory}/{pass_name}"] = scores
                wall_all.append(wall[1:])
                cpu_all.append(cpu[1:])
                save_run(args.save_dir, f"{method}_{trajectory}_{pass_name}", steps, estimate)
                print(f"{method:10s} {trajectory:8s} {pass_name:12s} ATE {scores['ate_rmse_m'] * 100:6.2f} cm  "
                      f"drift {scores['avg_drift_m'] * 100:6.2f} cm  end {scores['end_error_m'] * 100:6.2f} cm  "
                      f"ms p50 {scores['ms']['p50']:5.1f}  {scores['statuses']}", file=sys.stderr)
        results["methods"][method] = {
            "config": asdict(config),
            "ms": summary(np.concatenate(wall_all)),
            "cpu_ms": summary(np.concatenate(cpu_all)),
            "flights": flights,
        }
    return results


def read_euroc_camera(sensor_yaml: Path) -> tuple[CameraModel, np.ndarray]:
    """EuRoC cam0 sensor.yaml -> (CameraModel, T_BS camera-to-body 4x4)."""
    storage = cv2.FileStorage(str(sensor_yaml), cv2.FILE_STORAGE_READ)
    try:
        if not storage.isOpened():
            raise FormatError(sensor_yaml, "not readable as YAML")

        def sequence(name: str) -> list[float]:
            node = storage.getNode(name)
            if node.empty():
                raise FormatError(sensor_yaml, f"missing field {name}")
            return [node.at(i).real() for i in range(node.size())]

        model, distortion_model = storage.getNode("camera_model").string(), storage.getNode("distortion_model").string()
        if model != "pinhole" or distortion_model != "radial-tangential":
            raise FormatError(sensor_yaml, f"camera {model}/{distortion_model}; expected pinhole/radial-tangential")
        fu, fv, cu, cv = sequence("intrinsics")
        width, height = (int(v) for v in sequence("resolution"))
        distortion = sequence("distortion_coefficients")
        body_from_sensor = np.asarray(
            [storage.getNode("T_BS").getNode("data").at(i).real() for i in range(16)]).reshape(4, 4)
    finally:
        storage.release()
    return CameraModel.from_intrinsics(fu, fv, cu, cv, width, height, distortion), body_from_sensor


def bench_euroc(root: Path, config: OdometryConfig) -> dict:
    camera, body_from_camera = read_euroc_camera(root / "mav0" / "cam0" / "sensor.yaml")
    with (root / "mav0" / "cam0" / "data.csv").open(newline="") as handle:
        rows = [row for row in csv.reader(handle) if row and not row[0].startswith("#")]
    stamps = np.asarray([int(row[0]) for row in rows], dtype=np.float64) * 1e-9
    paths = [root / "mav0" / "cam0" / "data" / row[1].strip() for row in rows]
    body = read_tum(root / "groundtruth_tum.txt")
    cameras = body.matrices() @ body_from_camera
    ground_truth = Trajectory.from_matrices(body.timestamps, cameras)
    # one ground-truth pose per image (SOURCE.txt: matched within 3.3 us)
    order = [int(np.argmin(np.abs(ground_truth.timestamps - stamp))) for stamp in stamps]
    if max(abs(ground_truth.timestamps[i] - s) for i, s in zip(order, stamps)) > 1e-3:
        raise FormatError(root / "groundtruth_tum.txt", "ground truth does not cover every cam0 image within 1 ms")
    altimeter = AltimeterCSV(ground_truth.timestamps, ground_truth.positions[:, 2], source="EuRoC ground-truth camera z")
    frames = load_frames(paths)
    steps, wall, _ = run_sequence(frames, stamps, camera, altimeter, config, cameras[order[0]])
    estimate = Trajectory.from_matrices(stamps, np.stack([s.pose for s in steps]))
    result = {"dataset": str(root), "frames": len(steps), "image_size": [camera.image_width, camera.image_height],
              "scale_source": "AltimeterCSV of the ground-truth camera height above the Vicon floor (z = 0)",
              "initial_pose": "first ground-truth camera pose (T_WB @ T_BS)",
              "method": config.method, "statuses": dict(Counter(s.status for s in steps)),
              "median_parallax_px": float(np.nanmedian([s.parallax_px for s in steps[1:]])),
              "ms": summary(wall[1:])}
    for align in ("se3", "none"):
        metrics = trajectory_metrics(estimate, ground_truth, align=align)
        result[f"ate_rmse_m_{align}"] = metrics["ate_rmse_m"]
        result["avg_drift_m"] = metrics["avg_drift_m"]
        result["matched"] = metrics["matched"]
    result["ground_truth_motion_m"] = float(np.max(np.linalg.norm(cameras[order, :3, 3] - cameras[order[0], :3, 3], axis=1)))
    print(f"euroc {root.name}: ATE {result['ate_rmse_m_se3'] * 1000:.2f} mm (se3), "
          f"{result['ate_rmse_m_none'] * 1000:.2f} mm (no alignment), {result['statuses']}", file=sys.stderr)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("datasets/flight_paper"), help="flight set (default: paper size)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--trajectories", nargs="+", choices=TRAJECTORIES + EXTRA_TRAJECTORIES,
                        default=list(TRAJECTORIES))
    parser.add_argument("--passes", nargs="+", choices=PASSES, default=list(PASSES))
    parser.add_argument("--threads", type=int, default=2, help="OpenCV threads (cv2.setNumThreads), default 2")
    parser.add_argument("--euroc", type=Path, default=DEFAULT_EUROC, help="EuRoC folder (ASL layout + groundtruth_tum.txt)")
    parser.add_argument("--no-euroc", action="store_true", help="skip the EuRoC run")
    parser.add_argument("--no-flights", action="store_true", help="only the EuRoC run")
    parser.add_argument("--save-dir", type=Path, default=None, help="also write each run's TUM trajectory and per-frame CSV")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench_odometry.json"))
    args = parser.parse_args(argv)

    cv2.setNumThreads(args.threads)
    report: dict = {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(),
                    "load_average_start": list(os.getloadavg())},
        "goal_ms_per_frame": GOAL_MS,
        "default_method": OdometryConfig().method,
    }
    if not args.no_flights:
        report["flights"] = bench_flights(args, lambda method: OdometryConfig(method=method))
        default = report["flights"]["methods"].get(report["default_method"])
        if default is not None and report["flights"]["image_size"] == [640, 480]:
            # wall clock includes waiting for a core on a shared machine; CPU time (all threads) is what the
            # odometry itself spends, the wall clock it would take on two idle cores at most
            report["goal"] = {"wall_mean_ms": default["ms"]["mean"], "cpu_mean_ms": default["cpu_ms"]["mean"],
                              "meets_goal_wall": default["ms"]["mean"] <= GOAL_MS,
                              "meets_goal_cpu": default["cpu_ms"]["mean"] <= GOAL_MS}
    if not args.no_euroc:
        if args.euroc.is_dir():
            report["euroc"] = bench_euroc(args.euroc, OdometryConfig())
        else:
            print(f"{args.euroc}: not found, EuRoC skipped", file=sys.stderr)
    report["machine"]["load_average_end"] = list(os.getloadavg())
    atomic_write_text(args.out, json.dumps(json_safe(report), indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
