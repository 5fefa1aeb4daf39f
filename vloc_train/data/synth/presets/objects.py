"""``objects``: boxes of static and dynamic objects across revisits of the same places (seed 001).

Places are picked around static objects (cars, benches, trees). Each place is visited
several times; a visit is a moment in the world's life: people and animals move or
vanish between visits, static objects stay. Camera pose jitters a little per visit
(0.5 m, 10 degrees), the time of day changes.

Layout: ``images/*.png`` (``p<place>_v<visit>.png``), ``labels/*.txt`` (YOLO boxes of
``names``), ``visits.csv`` (image, place_id, visit, pose and condition), ``poses.txt`` (TUM,
sorted file-name order, frame index as timestamp), ``camera.yaml``, ``dataset.yaml`` (names,
static_classes, dynamic_classes).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from vloc_runtime.formats import Trajectory, write_tum

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.conditions import TIMES_OF_DAY, apply_condition, random_condition
from vloc_train.data.synth.generate import Progress
from vloc_train.data.synth.io import BackgroundWriter, write_csv, write_text, write_yaml
from vloc_train.data.synth.labels import BOX_CLASSES, BOX_NAMES, MIN_VISIBLE, format_yolo_boxes, object_labels
from vloc_train.data.synth.presets._common import (
    META_CONDITION_FIELDS,
    META_POSE_FIELDS,
    camera_record,
    header,
    pose_record,
    preset_world,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render

SETTINGS = {"small": {"places": 20, "visits": 3}, "paper": {"places": 200, "visits": 5}}
ALTITUDE_RANGE_M = (7.0, 12.0)
TILT_RANGE_DEG = (60.0, 90.0)
POSITION_JITTER_M = 0.5
YAW_JITTER_DEG = 10.0


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter) -> None:
    settings = SETTINGS[size]
    world = preset_world(seed)
    camera = default_camera()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 5000]))
    static = [o for o in world.static_objects if o.class_id in C.STATIC_OBJECT_CLASSES]
    places = []
    for _ in range(settings["places"]):
        anchor = static[int(rng.integers(len(static)))]
        x = float(np.clip(anchor.x + rng.normal(0, 2.0), 6.0, world.extent_m - 6.0))
        y = float(np.clip(anchor.y + rng.normal(0, 2.0), 6.0, world.extent_m - 6.0))
        places.append((x, y, float(rng.uniform(*ALTITUDE_RANGE_M)),
                       float(rng.uniform(0, 360)), float(rng.uniform(*TILT_RANGE_DEG))))
    total = settings["places"] * settings["visits"]
    progress.start(total, f"objects ({size})")
    rows, poses = [], []
    times = list(TIMES_OF_DAY)
    box_counts = np.zeros(len(BOX_NAMES), np.int64)
    for place_id, (x, y, altitude, yaw, tilt) in enumerate(places):
        for visit in range(settings["visits"]):
            dx, dy = rng.normal(0, POSITION_JITTER_M, 2)
            visit_yaw = yaw + rng.uniform(-YAW_JITTER_DEG, YAW_JITTER_DEG)
            visit_tilt = float(min(90.0, tilt + rng.uniform(-3, 3)))
            back = altitude / math.tan(math.radians(visit_tilt)) if visit_tilt < 89.999 else 0.0
            position = (x + dx - back * math.cos(math.radians(visit_yaw)), y + dy - back * math.sin(math.radians(visit_yaw)),
                        altitude + rng.uniform(-0.3, 0.3))
            pose = camera_pose(position, visit_yaw, visit_tilt)
            view = render(world, camera, pose, visit=visit)
            condition = random_condition(rng, 0.5, time_of_day=times[(place_id + visit) % len(times)])
            labels = object_labels(world, camera, view, MIN_VISIBLE)
            stem = f"p{place_id:04d}_v{visit:02d}"
            writer.png(out / "images" / f"{stem}.png", apply_condition(view.image, condition))
            write_text(out / "labels" / f"{stem}.txt", format_yolo_boxes(labels, camera.image_width, camera.image_height))
            for label in labels:
                box_counts[label.class_id] += 1
            record = {**pose_record(pose), **condition.as_record()}
            rows.append([f"images/{stem}.png", place_id, visit] + [record[f] for f in META_POSE_FIELDS]
                        + [len(labels)] + [record[f] for f in META_CONDITION_FIELDS])
            poses.append(pose)
            progress.advance()
    write_csv(out / "visits.csv", ["image", "place_id", "visit"] + META_POSE_FIELDS + ["boxes"] + META_CONDITION_FIELDS, rows)
    write_tum(out / "poses.txt", Trajectory.from_matrices(range(len(poses)), np.stack(poses)))
    write_camera(out, camera)
    write_yaml(out / "dataset.yaml", {
        **header("objects", seed, size),
        "path": ".",
        "train": "images",
        "names": BOX_NAMES,
        "nc": len(BOX_NAMES),
        "static_classes": [C.CLASS_NAMES[c] for c in BOX_CLASSES if c in C.STATIC_OBJECT_CLASSES],
        "dynamic_classes": [C.CLASS_NAMES[c] for c in BOX_CLASSES if c in C.DYNAMIC_OBJECT_CLASSES],
        "places": settings["places"],
        "visits_per_place": settings["visits"],
        "visit_meaning": "a moment in the world: dynamic objects are re-drawn per visit, static objects stay",
        "min_visible_fraction": round(MIN_VISIBLE, 6),
        "box_counts": {BOX_NAMES[i]: int(c) for i, c in enumerate(box_counts)},
        "visits_file": "visits.csv",
        "poses": "poses.txt",
        "world": world_record(world),
        "camera": camera_record(camera),
    }, header="vloc synthetic dataset: objects across revisits (vloc-data generate objects)")
