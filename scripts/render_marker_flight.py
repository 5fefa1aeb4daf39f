#!/usr/bin/env python
"""Render a continuous flight over the synthetic world's marker plaza, in the markers dataset layout.

Example::

    python scripts/render_marker_flight.py --out datasets/marker_flight --frames 120
    vloc-runtime pnp --oracle-labels datasets/marker_flight/labels/flight --keypoints refined \\
        --camera datasets/marker_flight/camera.yaml --markers datasets/marker_flight/markers.csv \\
        --images datasets/marker_flight/images/flight --truth datasets/marker_flight/poses/flight.txt --out outputs/pnp/flight
    python scripts/plot_positioning.py --ref datasets/marker_flight/poses/flight.txt \\
        --est refined=outputs/pnp/flight/trajectory.tum --out outputs/pnp/flight/positions.png

The ``markers`` preset photographs the markers from random independent poses; seed 002's
Fig. 7 follows the position along a flight, which this script provides: an S-shaped
(boustrophedon) path across the markers at a fixed altitude and gimbal tilt, looking
along the direction of travel, rendered with the same world (seed), camera and label
rules as the preset. It writes ``images/flight``, ``labels/flight`` (YOLO pose),
``poses/flight.txt`` (TUM, frame index timestamps), ``meta/flight.csv``, ``camera.yaml``,
``markers.csv`` and a short ``dataset.yaml``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from vloc_runtime.formats import Trajectory, write_markers_csv, write_tum
from vloc_runtime.progress import progress


def flight_poses(
    markers_xy: np.ndarray, frames: int, altitude: float, tilt_deg: float, legs: int
) -> list[tuple[np.ndarray, float]]:
    """(position, yaw) along an S-shaped path over the markers' bounding box."""
    ahead = altitude / math.tan(math.radians(tilt_deg)) if tilt_deg < 89.999 else 0.0
    low, high = markers_xy.min(axis=0) - 1.0, markers_xy.max(axis=0) + 1.0
    waypoints = []
    for leg in range(legs):
        y = low[1] + (high[1] - low[1]) * leg / max(legs - 1, 1)
        # Each leg is shifted back by the look-ahead so the footprint sweeps the markers.
        xs = (low[0] - ahead, high[0] - ahead) if leg % 2 == 0 else (high[0] + ahead, low[0] + ahead)
        waypoints += [(xs[0], y), (xs[1], y)]
    waypoints = np.asarray(waypoints)
    segment = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    distance = np.concatenate([[0], np.cumsum(segment)])
    # The drone flies along the path (continuous position); the camera looks ahead along it,
    # so its footprint lies ahead: start the path early enough that the markers are seen.
    out = []
    for s in np.linspace(0, distance[-1], frames):
        index = min(int(np.searchsorted(distance, s, side="right")) - 1, len(segment) - 1)
        fraction = (s - distance[index]) / max(segment[index], 1e-9)
        aim = waypoints[index] + fraction * (waypoints[index + 1] - waypoints[index])
        heading = waypoints[index + 1] - waypoints[index]
        yaw = math.degrees(math.atan2(heading[1], heading[0]))
        position = np.array([aim[0], aim[1], altitude])
        out.append((position, yaw))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0, help="world seed (the markers preset's seed)")
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--altitude", type=float, default=6.0, help="metres above the ground")
    parser.add_argument("--tilt", type=float, default=60.0, help="gimbal tilt below the horizon (90 = nadir)")
    parser.add_argument("--legs", type=int, default=3, help="passes of the S-shaped path")
    args = parser.parse_args(argv)

    from vloc_train.data.synth.camera import camera_pose, default_camera
    from vloc_train.data.synth.io import write_csv, write_png, write_text, write_yaml
    from vloc_train.data.synth.labels import MIN_VISIBLE, format_yolo_pose, marker_labels
    from vloc_train.data.synth.markers import marker_names, write_marker_patterns
    from vloc_train.data.synth.presets._common import preset_world, write_camera
    from vloc_train.data.synth.render import render

    world = preset_world(args.seed)
    camera = default_camera()
    markers_xy = np.array([[m.x, m.y] for m in world.markers])
    poses, meta = [], []
    path = flight_poses(markers_xy, args.frames, args.altitude, args.tilt, args.legs)
    for frame, (position, yaw) in enumerate(progress(path, "rendering flight", minimum=1)):
        pose = camera_pose(tuple(position), yaw, args.tilt, 0.0)
        view = render(world, camera, pose, visit=0)
        labels = marker_labels(world, camera, view, MIN_VISIBLE)
        stem = f"{frame:06d}"
        write_png(args.out / "images" / "flight" / f"{stem}.png", view.image)
        write_text(
            args.out / "labels" / "flight" / f"{stem}.txt",
            format_yolo_pose(labels, camera.image_width, camera.image_height),
        )
        poses.append(pose)
        meta.append(
            [
                f"{stem}.png",
                f"{position[0]:.4f}",
                f"{position[1]:.4f}",
                f"{args.altitude:.4f}",
                f"{yaw:.3f}",
                f"{args.tilt:.3f}",
                len(labels),
            ]
        )
    write_tum(args.out / "poses" / "flight.txt", Trajectory.from_matrices(range(len(poses)), np.stack(poses)))
    write_csv(
        args.out / "meta" / "flight.csv",
        ["image", "x", "y", "altitude_m", "yaw_deg", "tilt_deg", "labelled_markers"],
        meta,
    )
    write_camera(args.out, camera)
    write_markers_csv(args.out / "markers.csv", world.markers)
    write_marker_patterns(args.out / "marker_patterns.json")
    write_yaml(args.out / "dataset.yaml", {
        "path": ".", "flight": "images/flight", "nc": len(world.markers), "names": marker_names(), "kpt_shape": [5, 3],
        "altitudes_m": [args.altitude], "tilts_deg": [args.tilt], "world_seed": args.seed, "frames": len(poses),
    }, header="vloc marker flight (scripts/render_marker_flight.py)")  # fmt: skip
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
