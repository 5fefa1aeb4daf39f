"""``markers``: a UAVLD-like landing-marker set (seed 002).

13 marker classes (class = marker id) of 0.3 m to 1.5 m on the town plaza, seen from
gimbal tilts of 90, 60 and 45 degrees at several altitudes, under random times of day,
blur, noise and JPEG. Split 7:1:2. A marker one third or more hidden (by people or
animals) or outside the frame is left unlabelled.

Layout (YOLO): ``images/{split}/*.png``, ``labels/{split}/*.txt`` (YOLO pose: ``cls cx cy
w h`` + ``x y v`` for the 4 corners, then the centre; normalised; an empty file = no
marker), ``voc/{split}/*.xml``, ``dataset.yaml`` (path, train, val, test, names, nc,
kpt_shape [5, 3]), ``camera.yaml``, ``markers.csv``, ``poses/{split}.txt`` (TUM
camera-to-world, sorted file-name order, frame index as timestamp), ``meta/{split}.csv``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vloc_runtime.formats import write_markers_csv
from vloc_runtime.progress import Progress

from vloc_train.data.synth.camera import default_camera
from vloc_train.data.synth.conditions import apply_condition, random_condition
from vloc_train.data.synth.io import BackgroundWriter, write_text, write_yaml
from vloc_train.data.synth.labels import MIN_VISIBLE, format_voc, format_yolo_pose, marker_labels
from vloc_train.data.synth.markers import marker_names, write_marker_patterns
from vloc_train.data.synth.presets._common import (
    SplitSideFiles,
    camera_record,
    header,
    pose_aimed_at,
    preset_world,
    split_assignment,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render

IMAGE_COUNT = {"small": 300, "paper": 1010}
TILTS_DEG = (90.0, 60.0, 45.0)
ALTITUDES_M = (2.5, 4.0, 6.0, 8.0)
AIM_SPREAD_M = 1.8
ROLL_SPREAD_DEG = 3.0


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter) -> None:
    world = preset_world(seed)
    camera = default_camera()
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2000]))
    total = IMAGE_COUNT[size]
    splits = split_assignment(rng, total)
    names = marker_names()
    progress.start(total, f"markers ({size})")
    side_files = SplitSideFiles("labelled_markers")
    instance_counts = np.zeros(len(names), int)
    for index in range(total):
        split = splits[index]
        frame = side_files.next_frame(split)
        target = world.markers[int(rng.integers(len(world.markers)))]
        tilt = float(rng.choice(TILTS_DEG))
        altitude = float(rng.choice(ALTITUDES_M)) * rng.uniform(0.9, 1.1)
        yaw = float(rng.uniform(0, 360))
        aim = np.array([target.x, target.y]) + rng.normal(0.0, AIM_SPREAD_M, 2)
        pose = pose_aimed_at(aim, altitude, yaw, tilt, float(rng.uniform(-ROLL_SPREAD_DEG, ROLL_SPREAD_DEG)))
        visit = int(rng.integers(0, 1 << 30))
        view = render(world, camera, pose, visit=visit)
        condition = random_condition(rng, 1.0)
        labels = marker_labels(world, camera, view, MIN_VISIBLE)
        stem = f"{frame:06d}"
        writer.png(out / "images" / split / f"{stem}.png", apply_condition(view.image, condition))
        write_text(out / "labels" / split / f"{stem}.txt", format_yolo_pose(labels, camera.image_width, camera.image_height))
        write_text(out / "voc" / split / f"{stem}.xml",
                   format_voc(f"{stem}.png", labels, names, camera.image_width, camera.image_height))
        for label in labels:
            instance_counts[label.class_id] += 1
        side_files.add(split, f"{stem}.png", pose, condition, visit, len(labels))
        progress.advance()
    side_files.write(out)
    write_camera(out, camera)
    write_markers_csv(out / "markers.csv", world.markers)
    write_marker_patterns(out / "marker_patterns.json")
    write_yaml(out / "dataset.yaml", {
        **header("markers", seed, size),
        "path": ".",
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "nc": len(names),
        "names": names,
        "kpt_shape": [5, 3],
        "keypoints": "4 marker corners in markers.csv order (see vloc_runtime.formats.Marker), then the centre",
        "visibility": "2 visible, 1 in the image but covered, 0 outside the image (x = y = 0)",
        "pixel_convention": "normalised = OpenCV pixel coordinate (pixel centres at integers) / image size",
        "min_visible_fraction": round(MIN_VISIBLE, 6),
        "marker_sizes_m": {m.id: m.size_m for m in world.markers},
        "tilts_deg": list(TILTS_DEG),
        "altitudes_m": list(ALTITUDES_M),
        "split_counts": side_files.split_counts(),
        "instances_per_class": {names[i]: int(c) for i, c in enumerate(instance_counts)},
        "camera_file": "camera.yaml",
        "markers_file": "markers.csv",
        "poses": {s: f"poses/{s}.txt" for s in side_files.poses},
        "world": world_record(world),
        "camera": camera_record(camera),
    }, header="vloc synthetic dataset: UAVLD-like markers (vloc-data generate markers)")
