"""``segmentation``: images with class-id masks, depth, object boxes and poses (seed 003).

Cameras anywhere over the town at tilts 45-90 degrees and 6-25 m altitude (a few look up
far enough to see sky). Split 7:1:2.

Layout: ``images/{split}/*.png``, ``masks/{split}/*.png`` (uint8 class ids, see ``names``;
``ignore_index`` 255 is never rendered), ``depth/{split}/*.png`` (uint16 millimetres along
the optical axis, 0 = invalid: sky or beyond 65.535 m), ``labels/{split}/*.txt`` (YOLO boxes
of ``box_names``), ``poses/{split}.txt`` (TUM camera-to-world, sorted file-name order),
``meta/{split}.csv``, ``camera.yaml``, ``dataset.yaml``.

``structures=True`` (``vloc-data generate segmentation --structures``) renders the world's
3-D solids (buildings, trees, cars, benches, poles; see ``structures.py``): masks and
depth are those of the nearest surface, boxes are the silhouettes of the standing
objects (``solid_labels.py``), and a camera closer than ``CLEARANCE_M`` to a solid is
lifted straight up to the preset's lowest altitude (6 m) above that solid's top, as if
it stood on the roof (``structures.clear_altitude``; the stored pose is the lifted one). Off (the default), the files are byte-identical to the
flat world's of earlier versions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vloc_runtime.progress import Progress

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import default_camera
from vloc_train.data.synth.conditions import apply_condition, random_condition
from vloc_train.data.synth.io import BackgroundWriter, write_text, write_yaml
from vloc_train.data.synth.labels import BOX_NAMES, MIN_VISIBLE, format_yolo_boxes, object_labels
from vloc_train.data.synth.presets._common import (
    SplitSideFiles,
    camera_record,
    header,
    pose_aimed_at,
    preset_world,
    split_assignment,
    structures_record,
    with_structures,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render
from vloc_train.data.synth.solid_labels import solid_object_labels
from vloc_train.data.synth.structures import clear_altitude

SETTINGS = {"small": {"images": 120, "width": 320, "height": 240}, "paper": {"images": 1000, "width": 640, "height": 480}}
TILT_RANGE_DEG = (45.0, 90.0)
LOW_TILT_FRACTION = 0.08  # views tilted up to 20-30 degrees: sky in the frame
ALTITUDE_RANGE_M = (6.0, 25.0)
DEPTH_SCALE = 1000
CLEARANCE_M = 1.0


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter,
                  structures: bool = False) -> None:
    settings = SETTINGS[size]
    world = with_structures(preset_world(seed)) if structures else preset_world(seed)
    camera = default_camera(settings["width"], settings["height"])
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3000]))
    total = settings["images"]
    splits = split_assignment(rng, total)
    progress.start(total, f"segmentation ({size})")
    side_files = SplitSideFiles("boxes")
    pixel_counts = np.zeros(len(C.CLASS_NAMES), np.int64)
    box_counts = np.zeros(len(BOX_NAMES), np.int64)
    margin = 8.0
    lifted = 0
    for index in range(total):
        split = splits[index]
        frame = side_files.next_frame(split)
        low = rng.random() < LOW_TILT_FRACTION
        tilt = float(rng.uniform(20.0, 30.0) if low else rng.uniform(*TILT_RANGE_DEG))
        altitude = float(rng.uniform(*ALTITUDE_RANGE_M))
        yaw = float(rng.uniform(0, 360))
        aim = rng.uniform(margin, world.extent_m - margin, 2)
        pose = pose_aimed_at(aim, altitude, yaw, tilt, float(rng.uniform(-5, 5)), max_back_m=25.0)
        if structures:
            clear = clear_altitude(world, pose[0, 3], pose[1, 3], pose[2, 3], CLEARANCE_M, ALTITUDE_RANGE_M[0])
            lifted += clear != pose[2, 3]
            pose[2, 3] = clear
        visit = int(rng.integers(0, 1 << 30))
        view = render(world, camera, pose, visit=visit)
        condition = random_condition(rng, 0.8)
        labels = (solid_object_labels if structures else object_labels)(world, camera, view, MIN_VISIBLE)
        stem = f"{frame:06d}"
        writer.png(out / "images" / split / f"{stem}.png", apply_condition(view.image, condition))
        writer.png(out / "masks" / split / f"{stem}.png", view.classes)
        writer.depth_png(out / "depth" / split / f"{stem}.png", view.depth, DEPTH_SCALE)
        write_text(out / "labels" / split / f"{stem}.txt", format_yolo_boxes(labels, camera.image_width, camera.image_height))
        pixel_counts += np.bincount(view.classes.reshape(-1), minlength=len(C.CLASS_NAMES))[: len(C.CLASS_NAMES)]
        for label in labels:
            box_counts[label.class_id] += 1
        side_files.add(split, f"{stem}.png", pose, condition, visit, len(labels))
        progress.advance()
    side_files.write(out)
    write_camera(out, camera)
    total_pixels = max(1, int(pixel_counts.sum()))
    options = {"structures": True} if structures else None
    rule = (f"a camera closer than camera_clearance_m to a solid is lifted straight up to {ALTITUDE_RANGE_M[0]:g} m "
            "(the lowest altitude) above the top of the highest solid near its vertical")
    extra = {"structures": structures_record(world, CLEARANCE_M, rule, {"lifted_poses": lifted})} if structures else {}
    write_yaml(out / "dataset.yaml", {
        **header("segmentation", seed, size, options),
        "path": ".",
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "masks": "masks",
        "depth": "depth",
        "folders": "masks/, depth/ and labels/ mirror images/: replace 'images' in an image path",
        "names": list(C.CLASS_NAMES),
        "nc": len(C.CLASS_NAMES),
        "ignore_index": C.IGNORE_INDEX,
        "palette": [list(colour) for colour in C.PALETTE],
        "palette_order": "RGB",
        "depth_scale": DEPTH_SCALE,
        "depth_meaning": "uint16 = metres along the optical axis x depth_scale; 0 = invalid (sky, > 65.535 m)",
        "box_names": BOX_NAMES,
        "box_nc": len(BOX_NAMES),
        "box_labels": "labels",
        "min_visible_fraction": round(MIN_VISIBLE, 6),
        "class_pixel_fraction": {C.CLASS_NAMES[i]: round(float(c) / total_pixels, 6) for i, c in enumerate(pixel_counts)},
        "box_counts": {BOX_NAMES[i]: int(c) for i, c in enumerate(box_counts)},
        "split_counts": side_files.split_counts(),
        "poses": {s: f"poses/{s}.txt" for s in side_files.poses},
        "world": world_record(world),
        "camera": camera_record(camera),
        **extra,
    }, header="vloc synthetic dataset: segmentation + depth + boxes (vloc-data generate segmentation)")
