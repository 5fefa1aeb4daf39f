"""Generation benchmark: synthetic images per second at 640x480, written as JSON.

Times the whole per-image path a preset runs (render, appearance condition, marker labels,
PNG encoding and writing of image and mask on the background writer thread) over a mix of marker-field and survey poses, after the
world is built (timed separately). Single process; OpenCV limited to ``--threads``.

    python scripts/bench_generate.py --images 60 --out outputs/bench_generate.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", type=int, default=60, help="images to render (default 60)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--threads", type=int, default=2, help="OpenCV threads (default 2: the target machine)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--extent-m", type=float, default=80.0, help="world side in metres (default 80, the presets' world)")
    parser.add_argument("--resolution-m", type=float, default=0.02, help="ground resolution (default 0.02 m/px)")
    parser.add_argument("--out", default="outputs/bench_generate.json", help="JSON file to write (default outputs/bench_generate.json)")
    args = parser.parse_args(argv)
    if args.images < 1:
        parser.error("--images must be at least 1")
    cv2.setNumThreads(args.threads)

    from vloc_runtime.formats import atomic_write_text
    from vloc_runtime.progress import progress

    from vloc_train.data.synth.camera import camera_pose, default_camera
    from vloc_train.data.synth.conditions import apply_condition, random_condition
    from vloc_train.data.synth.io import BackgroundWriter
    from vloc_train.data.synth.labels import format_yolo_pose, marker_labels
    from vloc_train.data.synth.render import render
    from vloc_train.data.synth.world import WorldConfig, build_world

    started = time.perf_counter()
    world = build_world(WorldConfig(seed=args.seed, extent_m=args.extent_m, resolution_m=args.resolution_m))
    world_seconds = time.perf_counter() - started
    camera = default_camera(args.width, args.height)
    rng = np.random.default_rng(args.seed)
    plaza = world.marker_block()
    poses = []
    for index in range(args.images):
        tilt = float(rng.choice([90.0, 60.0, 45.0]))
        altitude = float(rng.uniform(3.0, 20.0))
        yaw = float(rng.uniform(0, 360))
        if index % 2 == 0:  # marker field
            aim = rng.uniform([plaza.x0, plaza.y0], [plaza.x1, plaza.y1])
        else:  # anywhere in town
            aim = rng.uniform(0.15 * world.extent_m, 0.85 * world.extent_m, 2)
        back = altitude / math.tan(math.radians(tilt)) if tilt < 89.9 else 0.0
        poses.append(camera_pose((aim[0] - back * math.cos(math.radians(yaw)), aim[1] - back * math.sin(math.radians(yaw)),
                                  altitude), yaw, tilt))
    render(world, camera, poses[0])  # warm the per-camera ray cache
    stages = {"render": 0.0, "condition": 0.0, "labels": 0.0, "queue_png": 0.0}
    scratch = Path(tempfile.mkdtemp(prefix="vloc-bench-"))
    total_bytes = 0
    loop_started = time.perf_counter()
    cpu_started = time.process_time()
    writer = BackgroundWriter()
    for index, pose in enumerate(progress(poses, "rendering", minimum=1)):
        t0 = time.perf_counter()
        view = render(world, camera, pose, visit=index)
        t1 = time.perf_counter()
        image = apply_condition(view.image, random_condition(rng))
        t2 = time.perf_counter()
        text = format_yolo_pose(marker_labels(world, camera, view), camera.image_width, camera.image_height)
        t3 = time.perf_counter()
        # As the presets do: PNG encoding and writing overlap the next render on a worker thread.
        writer.png(scratch / f"{index:06d}.png", image)
        writer.png(scratch / f"{index:06d}_mask.png", view.classes)
        total_bytes += len(text)
        t4 = time.perf_counter()
        for key, seconds in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            stages[key] += seconds
    writer.__exit__(None, None, None)
    elapsed = time.perf_counter() - loop_started
    total_bytes += sum(p.stat().st_size for p in scratch.iterdir())
    shutil.rmtree(scratch, ignore_errors=True)
    cpu_seconds = time.process_time() - cpu_started
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    result = {
        "images": args.images,
        "image_size": [args.width, args.height],
        "images_per_second": round(args.images / elapsed, 3),
        "target_images_per_second": 20.0,
        "meets_target": args.images / elapsed >= 20.0,
        # CPU time of this process (all its threads): what the run costs when it has the cores to
        # itself; on a busy machine wall-clock images/s understates it.
        "cpu_ms_per_image": round(1000 * cpu_seconds / args.images, 3),
        "images_per_cpu_second": round(args.images / cpu_seconds, 3),
        "ms_per_image": {key: round(1000 * value / args.images, 3) for key, value in stages.items()},
        "world_build_seconds": round(world_seconds, 3),
        "world": {"extent_m": args.extent_m, "resolution_m": args.resolution_m, "seed": args.seed},
        "mean_encoded_kb_per_image": round(total_bytes / args.images / 1024, 1),
        "opencv_threads": args.threads,
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": [round(v, 2) for v in load],
        "note": "wall clock; on a shared machine the load average above says how contended it was",
        "python": sys.version.split()[0],
        "opencv": cv2.__version__,
        "machine": platform.machine(),
    }
    atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
