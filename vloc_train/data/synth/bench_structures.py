"""Render time per frame with and without the 3-D solids, one thread, written as JSON.

``python -m vloc_train.data.synth.bench_structures --frames 24 --out outputs/bench_structures.json``

The poses are drawn like the two presets that can use the solids: segmentation views
(tilt 45-90 degrees, 6-25 m, anywhere over the town) and nadir flight frames at 7.2 m
along the seed-000 loop. Each pose is rendered once to warm the caches, then timed; the
report gives median and mean wall-clock and CPU milliseconds per frame for the flat and the
standing world, and the load average (the figures are only comparable on an idle core).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from vloc_train.data.synth.camera import default_camera
from vloc_train.data.synth.presets._common import pose_aimed_at
from vloc_train.data.synth.render import render
from vloc_train.data.synth.structures import clear_altitude
from vloc_train.data.synth.trajectories import loop
from vloc_train.data.synth.world import WorldConfig, build_world


def _poses(world, frames: int) -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(7)
    poses = []
    for _ in range(frames // 2):
        pose = pose_aimed_at(rng.uniform(8, world.extent_m - 8, 2), float(rng.uniform(6, 25)), float(rng.uniform(0, 360)),
                             float(rng.uniform(45, 90)), 0.0, max_back_m=25.0)
        poses.append(("segmentation", pose))
    path = loop((0.30 * world.extent_m, 0.62 * world.extent_m), spacing_m=24.0 / max(1, frames - frames // 2))
    for pose in path.trajectory(7.2).matrices()[: frames - frames // 2]:
        poses.append(("flight", pose))
    return poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=24, help="poses to time (half segmentation, half flight)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="outputs/bench_structures.json")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    camera = default_camera(args.width, args.height)
    flat = build_world(WorldConfig(seed=args.seed))
    standing = build_world(replace(flat.config, structures=True))
    poses = []
    for kind, pose in _poses(standing, args.frames):
        pose = pose.copy()
        pose[2, 3] = clear_altitude(standing, pose[0, 3], pose[1, 3], pose[2, 3], 1.0)
        poses.append((kind, pose))
    report: dict[str, object] = {"width": args.width, "height": args.height, "frames": len(poses),
                                 "threads": "cv2.setNumThreads(1); set OMP_NUM_THREADS=1 for numpy",
                                 "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                                 "solids": len(standing.structures)}
    for name, world in (("flat", flat), ("structures", standing)):
        render(world, camera, poses[0][1])
        wall, cpu = [], []
        for index, (_, pose) in enumerate(poses):
            started, started_cpu = time.perf_counter(), time.process_time()
            render(world, camera, pose, visit=index)
            wall.append(1000 * (time.perf_counter() - started))
            cpu.append(1000 * (time.process_time() - started_cpu))
            print(f"{name} {index + 1}/{len(poses)}", file=sys.stderr, end="\r")
        report[name] = {"wall_ms_median": round(statistics.median(wall), 1), "wall_ms_mean": round(statistics.mean(wall), 1),
                        "wall_ms_max": round(max(wall), 1), "cpu_ms_median": round(statistics.median(cpu), 1),
                        "cpu_ms_mean": round(statistics.mean(cpu), 1)}
    report["load_average"] = [round(v, 2) for v in os.getloadavg()]
    report["cpu_count"] = os.cpu_count()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = out.with_suffix(out.suffix + ".tmp")
    temporary.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    os.replace(temporary, out)
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
