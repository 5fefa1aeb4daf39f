"""``objects``: place objects of a 14-class static library across revisits, with exact loop truth (seed 001).

The world's cars, benches and trees are joined by the object scene of ``object_scene.py``
(dumpsters, fountains, kiosks, planters, picnic tables, bus shelters, containers, solar panels,
manholes, statues, water tanks: 14 static classes) and four dynamic classes (person, animal,
van, bicycle: people and animals wander, vans and bicycles park elsewhere or are gone on each
visit). Places are picked around static objects and split by place into train/val/test (7:1:2).

Each place is visited ``visits`` times. A visit changes the viewpoint (position 0.8 m, yaw 12
degrees, altitude 0.8 m, tilt 3 degrees), the movers and the light:

- visit 0: noon, clear (the map);
- visit 1: noon, clear again (``lighting`` = ``same``);
- visits 2+: evening, dusk or overcast, with haze or rain or neither (``lighting`` = ``changed``).

Loop truth is geometric: two frames see the same place when the ground footprints of their views
(convex polygons of the rays through the image border meeting z = 0, cut at 60 m) overlap with an
IoU of at least ``LOOP_FOOTPRINT_IOU`` (0.4). ``loop_truth/{split}.csv`` lists, per split, every
pair of frames (later file name first) whose footprint IoU is at least 0.1, with that IoU and
``loop`` (1 at or above the threshold); pairs of different places count when they overlap.

Layout: ``images/{split}/v<visit>_p<place>.png`` (so sorted file-name order is visit by visit),
``labels/{split}/*.txt`` (YOLO boxes of ``names``), ``static/images/test`` and
``static/labels/test`` (the test views again without any dynamic object: the same frames, the
movers left out), ``visits.csv`` (image, split, place, visit, lighting, weather, pose, condition),
``poses/{split}.txt`` (TUM, sorted file-name order, frame index as timestamp), ``poses.txt`` (all
frames in the order of ``visits.csv``), ``loop_truth/``,
``camera.yaml``, ``dataset.yaml`` (names, static_classes, dynamic_classes, loop-truth rule).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from vloc_runtime.formats import Trajectory, write_tum
from vloc_runtime.progress import Progress

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.conditions import apply_condition, random_condition
from vloc_train.data.synth.io import BackgroundWriter, write_csv, write_text, write_yaml
from vloc_train.data.synth.labels import BOX_CLASSES, MIN_VISIBLE, Label, format_yolo_boxes, object_labels
from vloc_train.data.synth.object_scene import (
    BOX_NAMES,
    DYNAMIC_NAMES,
    STATIC_NAMES,
    WEATHERS,
    apply_weather,
    build_scene,
    draw_scene,
    footprint_iou,
    ground_footprint,
    scene_labels,
)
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
from vloc_train.data.synth.render import Render, render

SETTINGS = {"small": {"places": 100, "visits": 3}, "paper": {"places": 400, "visits": 5}}
SPLITS = ("train", "val", "test")
ALTITUDE_RANGE_M = (7.0, 12.0)
TILT_RANGE_DEG = (65.0, 90.0)
POSITION_JITTER_M = 0.8
YAW_JITTER_DEG = 12.0
ALTITUDE_JITTER_M = 0.8
TILT_JITTER_DEG = 3.0
LOOP_FOOTPRINT_IOU = 0.4
LISTED_FOOTPRINT_IOU = 0.1
FOOTPRINT_RANGE_M = 60.0
CHANGED_TIMES = ("evening", "dusk", "overcast")
# The world's own box classes keep their old YOLO ids (0-4), the scene's follow.
_WORLD_BOX_ID = {class_id: BOX_NAMES.index(C.CLASS_NAMES[class_id]) for class_id in BOX_CLASSES}


def place_splits(rng: np.random.Generator, count: int) -> list[str]:
    """Places split 7:1:2 as ``split_assignment``, but with at least one val and one test place (3+ places)."""
    n_val, n_test = int(round(count * 0.1)), int(round(count * 0.2))
    if count >= 3:
        n_val, n_test = max(1, n_val), max(1, n_test)
    labels = ["train"] * (count - n_val - n_test) + ["val"] * n_val + ["test"] * n_test
    return [labels[int(i)] for i in rng.permutation(count)]


def visit_lighting(visit: int, rng: np.random.Generator) -> tuple[str, str, str]:
    """(lighting group, time of day, weather) of a visit: 0 and 1 at noon in clear air, later ones changed."""
    if visit <= 1:
        return ("same" if visit == 1 else "map"), "noon", "clear"
    return "changed", str(rng.choice(CHANGED_TIMES)), str(rng.choice(WEATHERS))


def visit_pose(place: tuple[float, float, float, float, float], rng: np.random.Generator) -> np.ndarray:
    """A visit's camera pose around the place's (aim x, aim y, altitude, yaw, tilt)."""
    x, y, altitude, yaw, tilt = place
    dx, dy = rng.normal(0, POSITION_JITTER_M / math.sqrt(2), 2)
    visit_yaw = yaw + rng.uniform(-YAW_JITTER_DEG, YAW_JITTER_DEG)
    visit_tilt = float(np.clip(tilt + rng.uniform(-TILT_JITTER_DEG, TILT_JITTER_DEG), TILT_RANGE_DEG[0] - 5, 90.0))
    visit_altitude = float(np.clip(altitude + rng.uniform(-ALTITUDE_JITTER_M, ALTITUDE_JITTER_M), 5.5, 14.0))
    back = visit_altitude / math.tan(math.radians(visit_tilt)) if visit_tilt < 89.999 else 0.0
    position = (x + dx - back * math.cos(math.radians(visit_yaw)), y + dy - back * math.sin(math.radians(visit_yaw)),
                visit_altitude)
    return camera_pose(position, visit_yaw, visit_tilt)


def frame_labels(world, camera, view: Render, scene_items, instance: np.ndarray) -> list[Label]:
    """Boxes of the world's objects (their old YOLO ids) and of the scene's, at least 2/3 visible."""
    labels = [Label(_WORLD_BOX_ID[BOX_CLASSES[label.class_id]], label.instance, label.box, label.visible_fraction)
              for label in object_labels(world, camera, view, MIN_VISIBLE)]
    labels += [Label(box_class, uid, box, visible)
               for box_class, uid, box, visible in scene_labels(camera, view, scene_items, instance, MIN_VISIBLE)]
    return labels


def loop_truth_rows(names: list[str], footprints: list[np.ndarray]) -> list[list[object]]:
    """(image, reference, footprint IoU, loop) for every pair, later file name first, IoU >= 0.1."""
    order = np.argsort(names, kind="stable")
    rows = []
    for rank, i in enumerate(order):
        for j in order[:rank]:
            iou = footprint_iou(footprints[i], footprints[j])
            if iou >= LISTED_FOOTPRINT_IOU:
                rows.append([names[i], names[j], f"{iou:.4f}", int(iou >= LOOP_FOOTPRINT_IOU)])
    return rows


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter) -> None:
    settings = SETTINGS[size]
    world = preset_world(seed)
    camera = default_camera()
    scene = build_scene(world, seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 5000]))
    anchors = [(o.x, o.y) for o in world.static_objects if o.class_id in C.STATIC_OBJECT_CLASSES]
    anchors += [(item.obj.x, item.obj.y) for item in scene.static]
    places = []
    for _ in range(settings["places"]):
        ax, ay = anchors[int(rng.integers(len(anchors)))]
        x = float(np.clip(ax + rng.normal(0, 2.0), 6.0, world.extent_m - 6.0))
        y = float(np.clip(ay + rng.normal(0, 2.0), 6.0, world.extent_m - 6.0))
        places.append((x, y, float(rng.uniform(*ALTITUDE_RANGE_M)), float(rng.uniform(0, 360)),
                       float(rng.uniform(*TILT_RANGE_DEG))))
    place_split = place_splits(rng, len(places))
    total = settings["places"] * settings["visits"]
    progress.start(total, f"objects ({size})")
    rows = []
    per_split: dict[str, list[tuple[str, np.ndarray]]] = {split: [] for split in SPLITS}
    box_counts = np.zeros(len(BOX_NAMES), np.int64)
    poses_by_image: dict[str, np.ndarray] = {}
    for visit in range(settings["visits"]):
        for place_id, place in enumerate(places):
            split = place_split[place_id]
            pose = visit_pose(place, rng)
            lighting, time_of_day, weather = visit_lighting(visit, rng)
            condition = random_condition(rng, 0.5, time_of_day=time_of_day)
            weather_seed = np.random.SeedSequence([seed, 5001, visit, place_id])  # same streaks with and without movers
            stem = f"v{visit:02d}_p{place_id:04d}"
            base = render(world, camera, pose, visit=visit, dynamic_objects=[])
            if split == "test":
                bare = Render(base.image.copy(), base.classes.copy(), base.depth, base.ground_x, base.ground_y, base.hit,
                              base.pose, [])
                instance, _ = draw_scene(world, camera, bare, scene, visit, dynamic=False)
                labels = frame_labels(world, camera, bare, scene.static, instance)
                image = apply_condition(apply_weather(bare.image, weather, np.random.default_rng(weather_seed)), condition)
                writer.png(out / "static" / "images" / split / f"{stem}.png", image)
                write_text(out / "static" / "labels" / split / f"{stem}.txt",
                           format_yolo_boxes(labels, camera.image_width, camera.image_height))
            instance, movers = draw_scene(world, camera, base, scene, visit, dynamic=True)
            labels = frame_labels(world, camera, base, scene.static + movers, instance)
            image = apply_condition(apply_weather(base.image, weather, np.random.default_rng(weather_seed)), condition)
            writer.png(out / "images" / split / f"{stem}.png", image)
            write_text(out / "labels" / split / f"{stem}.txt",
                       format_yolo_boxes(labels, camera.image_width, camera.image_height))
            for label in labels:
                box_counts[label.class_id] += 1
            record = {**pose_record(pose), **condition.as_record()}
            rows.append([f"images/{split}/{stem}.png", split, place_id, visit, lighting, weather]
                        + [record[f] for f in META_POSE_FIELDS] + [len(labels)] + [record[f] for f in META_CONDITION_FIELDS])
            per_split[split].append((f"{stem}.png", pose))
            poses_by_image[f"images/{split}/{stem}.png"] = pose
            progress.advance()
    rows.sort(key=lambda row: row[0])
    write_csv(out / "visits.csv", ["image", "split", "place_id", "visit", "lighting", "weather"] + META_POSE_FIELDS
              + ["boxes"] + META_CONDITION_FIELDS, rows)
    write_tum(out / "poses.txt", Trajectory.from_matrices(range(len(rows)), np.stack([poses_by_image[row[0]] for row in rows])))
    for split, frames in per_split.items():
        frames.sort(key=lambda frame: frame[0])
        matrices = np.stack([pose for _, pose in frames]) if frames else np.zeros((0, 4, 4))
        write_tum(out / "poses" / f"{split}.txt", Trajectory.from_matrices(range(len(matrices)), matrices))
        footprints = [ground_footprint(camera, pose, FOOTPRINT_RANGE_M) for _, pose in frames]
        write_csv(out / "loop_truth" / f"{split}.csv", ["image", "reference", "footprint_iou", "loop"],
                  loop_truth_rows([name for name, _ in frames], footprints))
    write_camera(out, camera)
    write_yaml(out / "dataset.yaml", {
        **header("objects", seed, size),
        "path": ".",
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "names": BOX_NAMES,
        "nc": len(BOX_NAMES),
        "static_classes": STATIC_NAMES,
        "dynamic_classes": DYNAMIC_NAMES,
        "library": "configs/library/synth_objects.yaml (the same static and dynamic classes)",
        "places": settings["places"],
        "visits_per_place": settings["visits"],
        "places_per_split": {split: place_split.count(split) for split in SPLITS},
        "visit_meaning": "a moment in the world: viewpoint, light, weather and movers change per visit, static objects stay",
        "lighting": "visit 0 noon clear (map), visit 1 noon clear (same), visits 2+ evening/dusk/overcast with "
                    "haze/rain/clear (changed)",
        "objects_height": "flat decals with drop shadows (no parallax); dynamic objects hide what they cover",
        "min_visible_fraction": round(MIN_VISIBLE, 6),
        "box_counts": {BOX_NAMES[i]: int(c) for i, c in enumerate(box_counts)},
        "visits_file": "visits.csv",
        "poses": {**{split: f"poses/{split}.txt" for split in SPLITS}, "all": "poses.txt"},
        "static_test": {"images": "static/images/test", "labels": "static/labels/test",
                        "meaning": "the test frames rendered again without any dynamic object"},
        "loop_truth": {
            "files": {split: f"loop_truth/{split}.csv" for split in SPLITS},
            "rule": "same place when the ground footprints (image-border rays meeting z = 0, cut at "
                    f"{FOOTPRINT_RANGE_M:g} m, convex hull) overlap with IoU >= {LOOP_FOOTPRINT_IOU}",
            "footprint_iou_threshold": LOOP_FOOTPRINT_IOU,
            "listed_from_iou": LISTED_FOOTPRINT_IOU,
        },
        "world": world_record(world),
        "camera": camera_record(camera),
    }, header="vloc synthetic dataset: objects across revisits (vloc-data generate objects)")
