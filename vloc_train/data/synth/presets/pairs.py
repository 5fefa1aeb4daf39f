"""``pairs``: place-recognition image pairs at 224x224 (seed 000, Bonn-like).

A positive shows the same place twice: camera centres within ``positive_radius_m``,
headings within ``positive_max_yaw_deg``, a small altitude/tilt change, another time of
day and fresh degradations, and people moved in between. A negative pairs places at
least ``negative_min_distance_m`` apart; half of them are hard: just past that distance
(up to ``hard_negative_max_distance_m``) over the same dominant ground class. Each split
is balanced. Train and val (80/20) come from the western part of the world; test from
a held-out eastern strip no train view overlaps.

Layout: ``images/*.png``, ``train.csv``, ``val.csv``, ``test.csv`` (``image_a,image_b,label,
distance_m,yaw_deg,condition_a,condition_b``; paths relative to the CSV; 1 = same place),
``conditions.csv`` (every image's full condition and pose), ``camera.yaml``, ``dataset.yaml``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.conditions import TIMES_OF_DAY, apply_condition, random_condition
from vloc_train.data.synth.generate import Progress
from vloc_train.data.synth.io import BackgroundWriter, write_csv, write_yaml
from vloc_train.data.synth.presets._common import (
    META_CONDITION_FIELDS,
    camera_record,
    header,
    preset_world,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render
from vloc_train.data.synth.world import World

IMAGE_SIZE = 224
SPLIT_PAIRS = {"small": {"train": 256, "val": 64, "test": 80}, "paper": {"train": 7200, "val": 1800, "test": 1800}}
POSITIVE_RADIUS_M = 1.0
POSITIVE_MAX_YAW_DEG = 12.0
NEGATIVE_MIN_DISTANCE_M = 10.0
HARD_NEGATIVE_MAX_DISTANCE_M = 13.0
HARD_NEGATIVE_FRACTION = 0.5
ALTITUDE_RANGE_M = (7.0, 9.0)
TILT_RANGE_DEG = (80.0, 90.0)
DEGRADATION_STRENGTH = 0.6
TRAIN_REGION_FRACTION = 0.70  # train/val cameras west of this, test cameras east of TEST_REGION_FRACTION
TEST_REGION_FRACTION = 0.80


@dataclass(frozen=True)
class Place:
    x: float
    y: float
    altitude_m: float
    yaw_deg: float
    tilt_deg: float

    def pose(self) -> np.ndarray:
        return camera_pose((self.x, self.y, self.altitude_m), self.yaw_deg, self.tilt_deg)


def _yaw_difference(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


class _PlaceSampler:
    def __init__(self, world: World, rng: np.random.Generator, x_range: tuple[float, float]):
        self.world, self.rng, self.x_range = world, rng, x_range
        margin = 5.0
        self.y_range = (margin, world.extent_m - margin)

    def inside(self, x: float, y: float) -> bool:
        return self.x_range[0] <= x <= self.x_range[1] and self.y_range[0] <= y <= self.y_range[1]

    def random(self) -> Place:
        rng = self.rng
        return Place(float(rng.uniform(*self.x_range)), float(rng.uniform(*self.y_range)),
                     float(rng.uniform(*ALTITUDE_RANGE_M)), float(rng.uniform(0, 360)), float(rng.uniform(*TILT_RANGE_DEG)))

    def positive(self, anchor: Place) -> Place:
        rng = self.rng
        for _ in range(50):
            distance = POSITIVE_RADIUS_M * math.sqrt(rng.random())
            angle = rng.uniform(0, 2 * math.pi)
            x, y = anchor.x + distance * math.cos(angle), anchor.y + distance * math.sin(angle)
            if self.inside(x, y):
                break
        else:
            x, y = anchor.x, anchor.y
        return Place(x, y, float(np.clip(anchor.altitude_m + rng.uniform(-0.4, 0.4), 1.0, None)),
                     (anchor.yaw_deg + rng.uniform(-POSITIVE_MAX_YAW_DEG, POSITIVE_MAX_YAW_DEG)) % 360.0,
                     float(min(90.0, anchor.tilt_deg + rng.uniform(-3.0, 3.0))))

    def negative(self, anchor: Place, hard: bool) -> Place:
        rng = self.rng
        if hard:
            anchor_class = self.world.dominant_class(anchor.x, anchor.y, 3.0)
            fallback = None
            for _ in range(60):
                distance = rng.uniform(NEGATIVE_MIN_DISTANCE_M, HARD_NEGATIVE_MAX_DISTANCE_M)
                angle = rng.uniform(0, 2 * math.pi)
                x, y = anchor.x + distance * math.cos(angle), anchor.y + distance * math.sin(angle)
                if not self.inside(x, y):
                    continue
                candidate = self._like(anchor, x, y)
                fallback = fallback or candidate
                if self.world.dominant_class(x, y, 3.0) == anchor_class:
                    return candidate
            if fallback is not None:
                return fallback
        while True:
            candidate = self.random()
            if math.hypot(candidate.x - anchor.x, candidate.y - anchor.y) >= NEGATIVE_MIN_DISTANCE_M:
                return candidate

    def _like(self, anchor: Place, x: float, y: float) -> Place:
        rng = self.rng
        return Place(x, y, float(np.clip(anchor.altitude_m + rng.uniform(-0.4, 0.4), 1.0, None)),
                     float(rng.uniform(0, 360)), float(rng.uniform(*TILT_RANGE_DEG)))


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter) -> None:
    world = preset_world(seed)
    camera = default_camera(IMAGE_SIZE, IMAGE_SIZE, horizontal_fov_deg=60.0)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1000]))
    counts = SPLIT_PAIRS[size]
    extent = world.extent_m
    regions = {"train": (5.0, TRAIN_REGION_FRACTION * extent), "val": (5.0, TRAIN_REGION_FRACTION * extent),
               "test": (TEST_REGION_FRACTION * extent, extent - 5.0)}
    progress.start(sum(counts.values()), f"pairs ({size})")
    condition_rows = []
    summary: dict[str, dict[str, int]] = {}
    for split in ("train", "val", "test"):
        sampler = _PlaceSampler(world, rng, regions[split])
        n_pairs = counts[split]
        labels = np.array([1] * (n_pairs // 2) + [0] * (n_pairs - n_pairs // 2))
        rng.shuffle(labels)
        rows = []
        hard_count = 0
        for index, label in enumerate(labels.tolist()):
            anchor = sampler.random()
            hard = (not label) and rng.random() < HARD_NEGATIVE_FRACTION
            other = sampler.positive(anchor) if label else sampler.negative(anchor, hard)
            hard_count += int(hard)
            condition_a = random_condition(rng, DEGRADATION_STRENGTH)
            other_times = [name for name in TIMES_OF_DAY if name != condition_a.time_of_day]
            condition_b = random_condition(rng, DEGRADATION_STRENGTH, time_of_day=str(rng.choice(other_times)))
            names = []
            for suffix, place, condition in (("a", anchor, condition_a), ("b", other, condition_b)):
                visit = int(rng.integers(0, 1 << 30))
                view = render(world, camera, place.pose(), visit=visit)
                name = f"images/{split}_{index:05d}_{suffix}.png"
                writer.png(out / name, apply_condition(view.image, condition))
                record = condition.as_record()
                condition_rows.append([name, f"{place.x:.4f}", f"{place.y:.4f}", f"{place.altitude_m:.4f}",
                                       f"{place.yaw_deg:.3f}", f"{place.tilt_deg:.3f}", visit]
                                      + [record[f] for f in META_CONDITION_FIELDS])
                names.append(name)
            distance = math.hypot(other.x - anchor.x, other.y - anchor.y)
            rows.append([names[0], names[1], int(label), f"{distance:.4f}",
                         f"{_yaw_difference(anchor.yaw_deg, other.yaw_deg):.3f}",
                         condition_a.time_of_day, condition_b.time_of_day])
            progress.advance()
        write_csv(out / f"{split}.csv", ["image_a", "image_b", "label", "distance_m", "yaw_deg", "condition_a",
                                         "condition_b"], rows)
        summary[split] = {"pairs": n_pairs, "positives": int(labels.sum()), "negatives": int(n_pairs - labels.sum()),
                          "hard_negatives": hard_count}
    write_csv(out / "conditions.csv", ["image", "x", "y", "altitude_m", "yaw_deg", "tilt_deg", "visit"]
              + META_CONDITION_FIELDS, condition_rows)
    write_camera(out, camera)
    write_yaml(out / "dataset.yaml", {
        **header("pairs", seed, size),
        "task": "pairs",
        "train": "train.csv",
        "val": "val.csv",
        "test": "test.csv",
        "image_size": [IMAGE_SIZE, IMAGE_SIZE],
        "label_meaning": "1 = same place, 0 = different places",
        "positive_radius_m": POSITIVE_RADIUS_M,
        "positive_max_yaw_deg": POSITIVE_MAX_YAW_DEG,
        "negative_min_distance_m": NEGATIVE_MIN_DISTANCE_M,
        "hard_negative_max_distance_m": HARD_NEGATIVE_MAX_DISTANCE_M,
        "hard_negative_fraction": HARD_NEGATIVE_FRACTION,
        "hard_negative_rule": "same dominant ground class within 3 m of both camera centres",
        "altitude_range_m": list(ALTITUDE_RANGE_M),
        "tilt_range_deg": list(TILT_RANGE_DEG),
        "degradation_strength": DEGRADATION_STRENGTH,
        "conditions_differ": "every pair's two images have different times of day",
        "regions": {"train_val_x_m": list(regions["train"]), "test_x_m": list(regions["test"])},
        "splits": summary,
        "world": world_record(world),
        "camera": camera_record(camera),
    }, header="vloc synthetic dataset: place-recognition pairs (vloc-data generate pairs)")
