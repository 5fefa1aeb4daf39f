"""``pairs`` and ``pairs_easy``: place-recognition image pairs at 224x224 (seed 000, Bonn-like).

Two difficulties (:class:`PairsDifficulty`, recorded in ``dataset.yaml`` ``difficulty``):

``hard`` (preset ``pairs``, the default). Every image is a view of the world on a *visit*:
people where they are that visit, a time of day (exposure, colour temperature, and the
sun's direction, so the direction and length of the shadows), a season, weather (haze,
fog, rain, snowfall) and snow cover (``visit_look.py``), plus the camera's degradations.
Labels come from the camera footprints on the ground (``object_scene.ground_footprint``,
intersection over union ``footprint_iou``), so they are exact:

- a positive shows the same place from another viewpoint (yaw within
  ``positive_max_yaw_deg``, altitude ratio within ``positive_altitude_ratio``, tilt within
  ``positive_tilt_change_deg``, centre offset up to ``positive_max_offset_m``) with footprint
  IoU >= ``positive_min_iou``: a partial overlap. A share ``same_visit_positive_fraction``
  is a revisit within the same visit (a loop in one flight); the rest another visit
  (another time of day, season and weather);
- a hard negative is a *neighbouring* place: centre ``hard_negative_distance_footprints``
  footprint sizes away, IoU <= ``hard_negative_max_iou``, seen on the *same* visit (same
  light, season, weather and people), so appearance says "same" and only the place differs;
- an easy negative is a place at least ``negative_min_distance_m`` away on another visit.

With ``same_visit_positive_fraction`` equal to ``hard_negative_fraction`` half the positives
and half the negatives share their visit, so "the two looks match" is no cue either way.

``easy`` (preset ``pairs_easy``): the set of earlier versions, byte for byte: positives are
centres within ``positive_radius_m``, headings within ``positive_max_yaw_deg`` and a small
altitude/tilt change under another time of day; negatives at least
``negative_min_distance_m`` apart, half of them hard (just past that distance over the same
dominant ground class). No seasons, weather or shadows.

Both: each split is balanced; train and val (80/20) come from the western part of the
world, test from a held-out eastern strip (``hard``: no train or val footprint reaches the
test strip; ``easy``: camera centres are split).

Layout: ``images/*.png``, ``train.csv``, ``val.csv``, ``test.csv`` (``image_a,image_b,label,
distance_m,yaw_deg,condition_a,condition_b``, and for ``hard`` also ``footprint_iou,
altitude_ratio,same_visit,pair_kind,look_a,look_b``; paths relative to the CSV; 1 = same
place), ``conditions.csv`` (every image's full condition, look and pose), ``camera.yaml``,
``dataset.yaml``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.conditions import TIMES_OF_DAY, Condition, apply_condition, random_condition
from vloc_train.data.synth.generate import Progress
from vloc_train.data.synth.io import BackgroundWriter, write_csv, write_yaml
from vloc_train.data.synth.object_scene import footprint_iou, ground_footprint
from vloc_train.data.synth.presets._common import (
    META_CONDITION_FIELDS,
    camera_record,
    header,
    preset_world,
    world_record,
    write_camera,
)
from vloc_train.data.synth.render import render
from vloc_train.data.synth.visit_look import SEASONS, VisitLook, apply_visit_look, random_visit_look
from vloc_train.data.synth.world import World

IMAGE_SIZE = 224
HORIZONTAL_FOV_DEG = 60.0
SPLIT_PAIRS = {"small": {"train": 256, "val": 64, "test": 80}, "paper": {"train": 7200, "val": 1800, "test": 1800}}
# The easy world's rules (those of earlier versions; EASY below repeats them).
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
class PairsDifficulty:
    """Every knob of a pairs set. ``rule`` is ``footprint`` (hard) or ``centre_radius`` (easy)."""

    name: str
    rule: str
    altitude_range_m: tuple[float, float]
    tilt_range_deg: tuple[float, float]
    positive_max_yaw_deg: float
    positive_altitude_ratio: float  # footprint rule: the two altitudes differ by at most this factor
    positive_altitude_change_m: float  # centre-radius rule: the two altitudes differ by at most this
    positive_tilt_change_deg: float
    positive_min_iou: float  # footprint rule
    positive_max_offset_m: float  # footprint rule: centre offset drawn up to this
    positive_radius_m: float  # centre-radius rule
    same_visit_positive_fraction: float
    hard_negative_fraction: float
    hard_negative_max_iou: float  # footprint rule
    hard_negative_distance_footprints: tuple[float, float]  # footprint rule: centre distance / footprint side
    hard_negative_distance_m: tuple[float, float]  # centre-radius rule
    negative_min_distance_m: float
    weather_probability: float
    seasons: tuple[str, ...]
    shadows: bool
    degradation_strength: float
    train_region_fraction: float
    test_region_fraction: float

    def record(self) -> dict[str, object]:
        """For dataset.yaml: every field its rule uses, tuples as lists."""
        unused = _CENTRE_RADIUS_ONLY if self.rule == "footprint" else _FOOTPRINT_ONLY
        return {key: list(value) if isinstance(value, tuple) else value
                for key, value in dataclasses.asdict(self).items() if key not in unused}


_FOOTPRINT_ONLY = {"positive_altitude_ratio", "positive_min_iou", "positive_max_offset_m", "hard_negative_max_iou",
                   "hard_negative_distance_footprints"}
_CENTRE_RADIUS_ONLY = {"positive_altitude_change_m", "positive_radius_m", "hard_negative_distance_m"}


EASY = PairsDifficulty(
    name="easy", rule="centre_radius", altitude_range_m=ALTITUDE_RANGE_M, tilt_range_deg=TILT_RANGE_DEG,
    positive_max_yaw_deg=POSITIVE_MAX_YAW_DEG, positive_altitude_ratio=1.0, positive_altitude_change_m=0.4,
    positive_tilt_change_deg=3.0,
    positive_min_iou=0.0, positive_max_offset_m=POSITIVE_RADIUS_M, positive_radius_m=POSITIVE_RADIUS_M,
    same_visit_positive_fraction=0.0, hard_negative_fraction=HARD_NEGATIVE_FRACTION, hard_negative_max_iou=1.0,
    hard_negative_distance_footprints=(0.0, 0.0),
    hard_negative_distance_m=(NEGATIVE_MIN_DISTANCE_M, HARD_NEGATIVE_MAX_DISTANCE_M),
    negative_min_distance_m=NEGATIVE_MIN_DISTANCE_M, weather_probability=0.0, seasons=("summer",), shadows=False,
    degradation_strength=DEGRADATION_STRENGTH, train_region_fraction=TRAIN_REGION_FRACTION,
    test_region_fraction=TEST_REGION_FRACTION)
HARD = PairsDifficulty(
    name="hard", rule="footprint", altitude_range_m=(6.0, 12.0), tilt_range_deg=(80.0, 90.0),
    positive_max_yaw_deg=90.0, positive_altitude_ratio=1.35, positive_altitude_change_m=0.0, positive_tilt_change_deg=6.0,
    positive_min_iou=0.4, positive_max_offset_m=4.0, positive_radius_m=0.0,
    same_visit_positive_fraction=0.5, hard_negative_fraction=0.5, hard_negative_max_iou=0.1,
    hard_negative_distance_footprints=(0.8, 1.5), hard_negative_distance_m=(0.0, 0.0),
    negative_min_distance_m=15.0, weather_probability=0.6, seasons=SEASONS, shadows=True,
    degradation_strength=DEGRADATION_STRENGTH, train_region_fraction=0.65, test_region_fraction=0.70)
DIFFICULTIES: dict[str, PairsDifficulty] = {"easy": EASY, "hard": HARD}
PRESET_DIFFICULTY = {"pairs": "hard", "pairs_easy": "easy"}


@dataclass(frozen=True)
class Place:
    x: float
    y: float
    altitude_m: float
    yaw_deg: float
    tilt_deg: float

    def pose(self) -> np.ndarray:
        return camera_pose((self.x, self.y, self.altitude_m), self.yaw_deg, self.tilt_deg)


@dataclass(frozen=True)
class Visit:
    """One visit: who is where (``visit`` id), the light and camera condition, and the ground's look."""

    visit: int
    condition: Condition
    look: VisitLook


def _yaw_difference(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def write_dataset(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter,
                  preset: str = "pairs") -> None:
    """Render the pairs set of ``preset`` (``pairs`` = hard, ``pairs_easy`` = easy) into ``out``."""
    difficulty = DIFFICULTIES[PRESET_DIFFICULTY[preset]]
    if difficulty.rule == "centre_radius":
        _write_easy(out, seed, size, progress, writer, preset)
    else:
        _write_footprint_rule(out, seed, size, progress, writer, preset, difficulty)


# ------------------------------------------------------------------------------ hard: footprint rule
class FootprintSampler:
    """Places whose ground footprint lies inside ``x_range`` (and the world), and their partners by IoU."""

    def __init__(self, world: World, camera, rng: np.random.Generator, x_range: tuple[float, float],
                 difficulty: PairsDifficulty):
        self.world, self.camera, self.rng, self.x_range, self.difficulty = world, camera, rng, x_range, difficulty

    def footprint(self, place: Place) -> np.ndarray:
        return ground_footprint(self.camera, place.pose())

    def fits(self, footprint: np.ndarray) -> bool:
        extent = self.world.extent_m
        return bool(footprint[:, 0].min() >= self.x_range[0] and footprint[:, 0].max() <= self.x_range[1]
                    and footprint[:, 1].min() >= 0.0 and footprint[:, 1].max() <= extent)

    def random(self, tries: int = 5000) -> tuple[Place, np.ndarray]:
        rng, d = self.rng, self.difficulty
        for _ in range(tries):
            place = Place(float(rng.uniform(*self.x_range)), float(rng.uniform(0.0, self.world.extent_m)),
                          float(rng.uniform(*d.altitude_range_m)), float(rng.uniform(0, 360)),
                          float(rng.uniform(*d.tilt_range_deg)))
            footprint = self.footprint(place)
            if self.fits(footprint):
                return place, footprint
        raise RuntimeError(f"no camera footprint fits the region x in {self.x_range} of a {self.world.extent_m} m world")

    def positive(self, anchor: Place, anchor_footprint: np.ndarray, tries: int = 400
                 ) -> tuple[Place, np.ndarray, float] | None:
        """Another viewpoint of the anchor's place with footprint IoU >= ``positive_min_iou`` (None if none found)."""
        rng, d = self.rng, self.difficulty
        low_tilt, high_tilt = d.tilt_range_deg
        for attempt in range(tries):
            # Later attempts draw smaller offsets, so a close partner is always found in the end.
            reach = d.positive_max_offset_m * (1.0 - attempt / tries)
            distance = reach * math.sqrt(rng.random())
            angle = rng.uniform(0, 2 * math.pi)
            ratio = math.exp(rng.uniform(-1.0, 1.0) * math.log(d.positive_altitude_ratio))
            place = Place(anchor.x + distance * math.cos(angle), anchor.y + distance * math.sin(angle),
                          float(np.clip(anchor.altitude_m * ratio, *d.altitude_range_m)),
                          (anchor.yaw_deg + rng.uniform(-d.positive_max_yaw_deg, d.positive_max_yaw_deg)) % 360.0,
                          float(np.clip(anchor.tilt_deg + rng.uniform(-1, 1) * d.positive_tilt_change_deg,
                                        low_tilt, high_tilt)))
            footprint = self.footprint(place)
            if not self.fits(footprint):
                continue
            iou = footprint_iou(anchor_footprint, footprint)
            if iou >= d.positive_min_iou:
                return place, footprint, iou
        return None

    def hard_negative(self, anchor: Place, anchor_footprint: np.ndarray, tries: int = 400
                      ) -> tuple[Place, np.ndarray, float] | None:
        """A neighbouring place (just past the overlap) with footprint IoU <= ``hard_negative_max_iou``."""
        rng, d = self.rng, self.difficulty
        side = math.sqrt(abs(_polygon_area(anchor_footprint)))
        low, high = d.hard_negative_distance_footprints
        for _ in range(tries):
            distance = side * rng.uniform(low, high)
            angle = rng.uniform(0, 2 * math.pi)
            place = Place(anchor.x + distance * math.cos(angle), anchor.y + distance * math.sin(angle),
                          float(np.clip(anchor.altitude_m * math.exp(rng.uniform(-0.1, 0.1)), *d.altitude_range_m)),
                          float(rng.uniform(0, 360)), float(rng.uniform(*d.tilt_range_deg)))
            footprint = self.footprint(place)
            if not self.fits(footprint):
                continue
            iou = footprint_iou(anchor_footprint, footprint)
            if iou <= d.hard_negative_max_iou:
                return place, footprint, iou
        return None

    def easy_negative(self, anchor: Place, anchor_footprint: np.ndarray, tries: int = 5000
                      ) -> tuple[Place, np.ndarray, float]:
        for _ in range(tries):
            place, footprint = self.random()
            if math.hypot(place.x - anchor.x, place.y - anchor.y) >= self.difficulty.negative_min_distance_m:
                iou = footprint_iou(anchor_footprint, footprint)
                if iou <= self.difficulty.hard_negative_max_iou:
                    return place, footprint, iou
        raise RuntimeError(f"no place {self.difficulty.negative_min_distance_m} m from ({anchor.x:.1f}, {anchor.y:.1f})")


def _polygon_area(points: np.ndarray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def random_visit(rng: np.random.Generator, difficulty: PairsDifficulty, avoid_time: str | None = None) -> Visit:
    """A seeded visit: people (visit id), time of day (not ``avoid_time``), camera condition and look."""
    times = [name for name in TIMES_OF_DAY if name != avoid_time]
    time_of_day = str(rng.choice(times))
    condition = random_condition(rng, difficulty.degradation_strength, time_of_day=time_of_day)
    look = random_visit_look(rng, time_of_day, difficulty.weather_probability, difficulty.seasons, difficulty.shadows)
    return Visit(int(rng.integers(0, 1 << 30)), condition, look)


def _same_visit_new_frame(rng: np.random.Generator, visit: Visit) -> Visit:
    """The same visit seen in another frame: only the sensor noise is new."""
    return dataclasses.replace(visit, condition=dataclasses.replace(visit.condition,
                                                                    noise_seed=int(rng.integers(0, 2**31 - 1))))


def _write_footprint_rule(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter, preset: str,
                          difficulty: PairsDifficulty) -> None:
    world = preset_world(seed)
    camera = default_camera(IMAGE_SIZE, IMAGE_SIZE, horizontal_fov_deg=HORIZONTAL_FOV_DEG)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1000, 2]))
    counts = SPLIT_PAIRS[size]
    extent = world.extent_m
    west = (0.0, difficulty.train_region_fraction * extent)
    regions = {"train": west, "val": west, "test": (difficulty.test_region_fraction * extent, extent)}
    progress.start(sum(counts.values()), f"pairs ({size}, {difficulty.name})")
    image_rows: list[list[object]] = []
    summary: dict[str, dict[str, int]] = {}
    columns = ["image_a", "image_b", "label", "distance_m", "yaw_deg", "condition_a", "condition_b",
               "footprint_iou", "altitude_ratio", "same_visit", "pair_kind", "look_a", "look_b"]
    for split in ("train", "val", "test"):
        sampler = FootprintSampler(world, camera, rng, regions[split], difficulty)
        n_pairs = counts[split]
        labels = np.array([1] * (n_pairs // 2) + [0] * (n_pairs - n_pairs // 2))
        rng.shuffle(labels)
        rows = []
        kinds = {"positive": 0, "same_visit_positive": 0, "hard_negative": 0, "easy_negative": 0}
        for index, label in enumerate(labels.tolist()):
            while True:
                anchor, anchor_footprint = sampler.random()
                if label:
                    same_visit = bool(rng.random() < difficulty.same_visit_positive_fraction)
                    found = sampler.positive(anchor, anchor_footprint)
                    kind = "same_visit_positive" if same_visit else "positive"
                else:
                    same_visit = bool(rng.random() < difficulty.hard_negative_fraction)
                    found = (sampler.hard_negative(anchor, anchor_footprint) if same_visit
                             else sampler.easy_negative(anchor, anchor_footprint))
                    kind = "hard_negative" if same_visit else "easy_negative"
                if found is not None:  # else: an anchor at the region's edge with no partner inside; draw another
                    break
            other, _, iou = found
            visit_a = random_visit(rng, difficulty)
            visit_b = (_same_visit_new_frame(rng, visit_a) if same_visit
                       else random_visit(rng, difficulty, avoid_time=visit_a.condition.time_of_day))
            names = []
            for suffix, place, visit in (("a", anchor, visit_a), ("b", other, visit_b)):
                view = render(world, camera, place.pose(), visit=visit.visit)
                image = apply_condition(apply_visit_look(world, view, visit.look), visit.condition)
                name = f"images/{split}_{index:05d}_{suffix}.png"
                writer.png(out / name, image)
                record = {**visit.condition.as_record(), **visit.look.as_record()}
                image_rows.append([name, f"{place.x:.4f}", f"{place.y:.4f}", f"{place.altitude_m:.4f}",
                                   f"{place.yaw_deg:.3f}", f"{place.tilt_deg:.3f}", visit.visit]
                                  + [record[f] for f in META_CONDITION_FIELDS + VisitLook.record_fields()])
                names.append(name)
            kinds[kind] += 1
            rows.append([names[0], names[1], int(label), f"{math.hypot(other.x - anchor.x, other.y - anchor.y):.4f}",
                         f"{_yaw_difference(anchor.yaw_deg, other.yaw_deg):.3f}", visit_a.condition.time_of_day,
                         visit_b.condition.time_of_day, f"{iou:.4f}", f"{other.altitude_m / anchor.altitude_m:.4f}",
                         int(same_visit), kind, visit_a.look.short(), visit_b.look.short()])
            progress.advance()
        write_csv(out / f"{split}.csv", columns, rows)
        summary[split] = {"pairs": n_pairs, "positives": int(labels.sum()), "negatives": int(n_pairs - labels.sum()),
                          **kinds}
    write_csv(out / "conditions.csv", ["image", "x", "y", "altitude_m", "yaw_deg", "tilt_deg", "visit"]
              + META_CONDITION_FIELDS + VisitLook.record_fields(), image_rows)
    write_camera(out, camera)
    write_yaml(out / "dataset.yaml", {
        **header(preset, seed, size),
        "task": "pairs",
        "train": "train.csv",
        "val": "val.csv",
        "test": "test.csv",
        "image_size": [IMAGE_SIZE, IMAGE_SIZE],
        "label_meaning": "1 = same place, 0 = different places",
        "difficulty": difficulty.record(),
        "label_rule": (f"footprint IoU (ground polygons of the two views): positives >= {difficulty.positive_min_iou}, "
                       f"negatives <= {difficulty.hard_negative_max_iou}"),
        "hard_negative_rule": "a neighbouring place (centre distance in hard_negative_distance_footprints x the "
                              "anchor footprint's side) on the same visit (light, season, weather, people)",
        "regions": {"train_val_footprint_x_m": list(regions["train"]), "test_footprint_x_m": list(regions["test"])},
        "splits": summary,
        "world": world_record(world),
        "camera": camera_record(camera),
    }, header=f"vloc synthetic dataset: place-recognition pairs, {difficulty.name} (vloc-data generate {preset})")


# ------------------------------------------------------------------------------ easy: centre-radius rule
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


def _write_easy(out: Path, seed: int, size: str, progress: Progress, writer: BackgroundWriter, preset: str) -> None:
    """The world of earlier versions (``EASY``), byte for byte: centre-radius positives, time of day only."""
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
        **header(preset, seed, size),
        "difficulty": EASY.record(),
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
