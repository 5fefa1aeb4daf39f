"""The hard ``pairs`` world: labels from the camera footprints, visits, difficulty knobs, the looks.

The footprint IoU of every pair is recomputed independently of the preset (ground points on a
6 cm grid projected into both cameras with ``cv2.projectPoints``, counted where they land in
the image), so the labels are checked against geometry, not against the preset's own polygons.
Counts and the world are shrunk so the file runs in well under a minute.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from vloc_runtime.formats import read_camera_yaml

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.synth import classes as C
from vloc_train.data.synth import generate
from vloc_train.data.synth.camera import camera_pose
from vloc_train.data.synth.presets import pairs
from vloc_train.data.synth.render import project_points, within_model
from vloc_train.data.synth.visit_look import (
    GRID_M,
    SHADOW_HEIGHTS_M,
    VisitLook,
    apply_visit_look,
    directional_smear,
    shadow_field,
)
from vloc_train.data.synth.world import WorldConfig, build_world

RASTER_TOLERANCE = 0.03  # IoU error of the 6 cm ground raster


def _shrink(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(pairs.SPLIT_PAIRS, "small", {"train": 8, "val": 4, "test": 8})
    monkeypatch.setattr(pairs, "preset_world",
                        lambda seed: build_world(WorldConfig(seed=int(seed), extent_m=40.0, resolution_m=0.04)))


@pytest.fixture
def tiny(monkeypatch):
    _shrink(monkeypatch)


@pytest.fixture(scope="module")
def hard_set(tmp_path_factory) -> Path:
    """One small hard set (seed 0) for the tests that only read it."""
    with pytest.MonkeyPatch.context() as monkeypatch:
        _shrink(monkeypatch)
        return generate("pairs", tmp_path_factory.mktemp("hard") / "p", seed=0)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _pose(meta: dict[str, str]) -> np.ndarray:
    return camera_pose((float(meta["x"]), float(meta["y"]), float(meta["altitude_m"])), float(meta["yaw_deg"]),
                       float(meta["tilt_deg"]))


def _seen(camera, pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which ground points the image shows (projected inside the frame, within the lens model)."""
    seen = within_model(camera, pose, points)
    pixels, _ = project_points(camera, pose, points)
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < camera.image_width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < camera.image_height)
    return seen & inside


def raster_iou(camera, pose_a: np.ndarray, pose_b: np.ndarray, spacing: float = 0.06) -> float:
    centre = (pose_a[:2, 3] + pose_b[:2, 3]) / 2.0
    # Tilts >= 80 degrees and a 60-degree field: nothing is seen farther than 1.3 x the altitude from the camera.
    reach = 1.3 * max(pose_a[2, 3], pose_b[2, 3]) + float(np.linalg.norm(pose_a[:2, 3] - pose_b[:2, 3])) / 2.0
    axis = np.arange(-reach, reach, spacing)
    gx, gy = np.meshgrid(centre[0] + axis, centre[1] + axis)
    points = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    a, b = _seen(camera, pose_a, points), _seen(camera, pose_b, points)
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_hard_labels_follow_the_camera_footprints(hard_set):
    out = hard_set
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    difficulty = spec["difficulty"]
    assert spec["generator"] == {"preset": "pairs", "seed": 0, "size": "small", "version": 2}
    assert difficulty["name"] == "hard" and difficulty["rule"] == "footprint"
    camera = read_camera_yaml(out / "camera.yaml")
    meta = {r["image"]: r for r in _rows(out / "conditions.csv")}
    kinds = set()
    for split, expected in (("train", 8), ("val", 4), ("test", 8)):
        rows = _rows(out / f"{split}.csv")
        assert len(rows) == expected and sum(int(r["label"]) for r in rows) == expected // 2
        for row in rows:
            a, b = meta[row["image_a"]], meta[row["image_b"]]
            iou = raster_iou(camera, _pose(a), _pose(b))
            assert abs(iou - float(row["footprint_iou"])) <= RASTER_TOLERANCE, row
            kinds.add(row["pair_kind"])
            if row["label"] == "1":
                assert iou >= difficulty["positive_min_iou"] - RASTER_TOLERANCE, row
                assert float(row["yaw_deg"]) <= difficulty["positive_max_yaw_deg"] + 1e-6
                ratio = float(b["altitude_m"]) / float(a["altitude_m"])
                assert 1 / difficulty["positive_altitude_ratio"] - 1e-6 <= ratio <= difficulty["positive_altitude_ratio"] + 1e-6
                assert row["pair_kind"] in ("positive", "same_visit_positive")
            else:
                assert iou <= difficulty["hard_negative_max_iou"] + RASTER_TOLERANCE, row
                assert row["pair_kind"] in ("hard_negative", "easy_negative")
            look_fields = VisitLook.record_fields() + ["visit", "time_of_day", "brightness", "gamma", "temperature_k",
                                                       "motion_blur_px", "gaussian_blur_sigma", "jpeg_quality"]
            same = all(a[f] == b[f] for f in look_fields)
            # Same visit: hard negatives and same-visit positives, and only they; another visit has another time of day.
            assert same == (row["same_visit"] == "1") == (row["pair_kind"] in ("hard_negative", "same_visit_positive"))
            assert a["noise_seed"] != b["noise_seed"]
            if not same:
                assert a["time_of_day"] != b["time_of_day"]
            if row["pair_kind"] == "easy_negative":
                assert float(row["distance_m"]) >= difficulty["negative_min_distance_m"] - 1e-6
    assert kinds == {"positive", "same_visit_positive", "hard_negative", "easy_negative"}
    assert vloc_data(["validate", str(out / "dataset.yaml")]) == 0


def test_hard_test_footprints_never_reach_the_training_region(hard_set):
    out = hard_set
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    camera = read_camera_yaml(out / "camera.yaml")
    meta = _rows(out / "conditions.csv")
    extent = spec["world"]["extent_m"]
    axis = np.arange(0.0, extent, 0.1)
    gx, gy = np.meshgrid(axis, axis)
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    limits = {"train": spec["regions"]["train_val_footprint_x_m"], "val": spec["regions"]["train_val_footprint_x_m"],
              "test": spec["regions"]["test_footprint_x_m"]}
    assert limits["train"][1] < limits["test"][0]
    for row in meta[::2]:
        split = Path(row["image"]).name.split("_")[0]
        seen = ground[_seen(camera, _pose(row), ground)]
        assert seen[:, 0].min() >= limits[split][0] - 0.1 and seen[:, 0].max() <= limits[split][1] + 0.1, row["image"]


def test_hard_preset_is_deterministic_and_seeded(hard_set, tiny, tmp_path):
    def hashes(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
                if p.is_file() and not p.name.startswith(".")}  # not the validate cache an earlier test left

    first = hashes(hard_set)
    assert first == hashes(generate("pairs", tmp_path / "b", seed=0))
    other = hashes(generate("pairs", tmp_path / "c", seed=3))
    assert first["train.csv"] != other["train.csv"]
    assert first["images/test_00000_a.png"] != other["images/test_00000_a.png"]


def test_difficulty_parameters_reach_the_renderer(tiny, tmp_path, monkeypatch):
    calm = dataclasses.replace(pairs.HARD, weather_probability=0.0, seasons=("winter",), shadows=False,
                               positive_max_yaw_deg=5.0, positive_min_iou=0.6, same_visit_positive_fraction=0.0)
    monkeypatch.setitem(pairs.DIFFICULTIES, "hard", calm)
    out = generate("pairs", tmp_path / "p", seed=0)
    assert yaml.safe_load((out / "dataset.yaml").read_text())["difficulty"]["positive_min_iou"] == 0.6
    meta = _rows(out / "conditions.csv")
    assert {r["look_weather"] for r in meta} == {"clear"}
    assert {r["look_season"] for r in meta} == {"winter"}
    assert {float(r["look_shadow_strength"]) for r in meta} == {0.0}
    rows = [r for split in ("train", "val", "test") for r in _rows(out / f"{split}.csv")]
    positives = [r for r in rows if r["label"] == "1"]
    assert all(float(r["yaw_deg"]) <= 5.0 and float(r["footprint_iou"]) >= 0.6 for r in positives)
    assert {r["pair_kind"] for r in positives} == {"positive"}


def test_pairs_easy_is_the_earlier_set_and_stamped_apart(tiny, tmp_path):
    easy = generate("pairs_easy", tmp_path / "e", seed=0)
    spec = yaml.safe_load((easy / "dataset.yaml").read_text())
    assert spec["generator"] == {"preset": "pairs_easy", "seed": 0, "size": "small", "version": 1}
    assert spec["difficulty"]["name"] == "easy" and "positive_min_iou" not in spec["difficulty"]
    assert list(_rows(easy / "train.csv")[0]) == ["image_a", "image_b", "label", "distance_m", "yaw_deg",
                                                  "condition_a", "condition_b"]
    assert "look_season" not in _rows(easy / "conditions.csv")[0]
    # A folder holding the other difficulty is not taken for this one.
    with pytest.raises(Exception, match="not empty"):
        generate("pairs", easy, seed=0)


# ------------------------------------------------------------------------------ the looks
def _flat_world(extent: float, class_map: np.ndarray) -> SimpleNamespace:
    return SimpleNamespace(extent_m=extent, class_map=class_map, config=("unit-test", extent, class_map.tobytes()))


def test_shadows_fall_away_from_the_sun_with_length_height_over_tan_elevation():
    # A 1 m building in the middle of a 20 m field at 0.02 m/px.
    size = 1000
    class_map = np.full((size, size), C.GRASS, np.uint8)
    class_map[475:525, 475:525] = C.BUILDING  # x, y in [9.5, 10.5] m
    world = _flat_world(20.0, class_map)
    elevation = 45.0
    field = shadow_field(world, sun_azimuth_deg=0.0, sun_elevation_deg=elevation)  # sun in the east
    length = SHADOW_HEIGHTS_M[C.BUILDING] / math.tan(math.radians(elevation))
    row = field[int(10.0 / GRID_M)]  # the grid row through the building (y = 10 m)
    shaded = np.nonzero(row > 0.5)[0] * GRID_M + GRID_M / 2
    # West of the building (away from an eastern sun), from its west wall out to the shadow's length.
    assert shaded.min() == pytest.approx(10.5 - 1.0 - length, abs=2 * GRID_M)
    assert shaded.max() == pytest.approx(9.5, abs=2 * GRID_M)
    assert row[int(10.8 / GRID_M)] == 0.0  # nothing east of it
    assert field[int(10.0 / GRID_M), int(10.0 / GRID_M)] == 0.0  # the roof is not in its own shadow
    north = shadow_field(world, sun_azimuth_deg=90.0, sun_elevation_deg=elevation)  # sun in the north
    column = north[:, int(10.0 / GRID_M)]
    south_edge = 20.0 - np.nonzero(column > 0.5)[0].max() * GRID_M
    assert south_edge == pytest.approx(9.5 - length, abs=2 * GRID_M)


def test_directional_smear_reaches_exactly_its_length():
    mask = np.zeros((1, 64), np.float32)
    mask[0, 3] = 1.0
    for length in (1.0, 5.0, 13.0, 31.0):
        smeared = directional_smear(mask, (1.0, 0.0), length)
        assert np.nonzero(smeared[0] > 0.999)[0].tolist() == list(range(3, 3 + int(length) + 1))


def test_a_visit_look_changes_the_image_where_it_says():
    from vloc_train.data.synth.camera import default_camera
    from vloc_train.data.synth.render import render

    world = build_world(WorldConfig(seed=0, extent_m=40.0, resolution_m=0.04))
    camera = default_camera(96, 96, horizontal_fov_deg=60.0)
    view = render(world, camera, camera_pose((20.0, 20.0, 8.0), 30.0, 90.0))
    plain = apply_visit_look(world, view, VisitLook())
    assert np.array_equal(plain, view.image)  # summer, clear, no shadows: the render itself
    snow = apply_visit_look(world, view, VisitLook(season="winter", snow_cover=1.0, seed=4))
    white = (snow.astype(int).min(axis=2) > 200)
    grass = view.classes == C.GRASS
    water = view.classes == C.WATER
    if grass.any():
        assert white[grass].mean() > 0.9  # full cover buries the grass
    if water.any():
        assert white[water].mean() < 0.05  # and never the water
    fog = apply_visit_look(world, view, VisitLook(weather="fog", weather_amount=1.0, seed=1))
    assert fog.astype(float).std() < view.image.astype(float).std()  # a veil lowers contrast
    assert np.array_equal(apply_visit_look(world, view, VisitLook(weather="rain", weather_amount=0.5, seed=9)),
                          apply_visit_look(world, view, VisitLook(weather="rain", weather_amount=0.5, seed=9)))
    with pytest.raises(ValueError, match="unknown season"):
        VisitLook(season="monsoon")
    with pytest.raises(ValueError, match="snow_cover"):
        VisitLook(snow_cover=1.5)


def test_data_configs_render_each_difficulty_into_its_own_folder():
    from hydra import compose, initialize_config_dir

    from vloc_train.run.spine import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        for data, preset, folder in (("pairs", "pairs", "pairs_small"), ("pairs_easy", "pairs_easy", "pairs_easy_small")):
            cfg = compose("train", overrides=["task=siamese", "model=siamese_yolov5", f"data={data}", "paths.root_dir=/r"])
            assert cfg.data.preset == preset and pairs.PRESET_DIFFICULTY[preset] in pairs.DIFFICULTIES
            assert cfg.data.data_dir == cfg.data.generated_dir == f"/r/datasets/{folder}"
