"""The objects preset's scene and loop truth (issue 12): truth against the poses and the renders, scene labels."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from vloc_runtime.formats import read_tum

from vloc_train.data.synth import generate
from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.object_scene import (
    BOX_NAMES,
    DYNAMIC_NAMES,
    SCENE_DYNAMIC,
    SCENE_STATIC,
    STATIC_NAMES,
    apply_weather,
    build_scene,
    draw_scene,
    footprint_iou,
    ground_footprint,
    scene_labels,
)
from vloc_train.data.synth.presets import objects
from vloc_train.data.synth.render import render
from vloc_train.data.synth.world import WorldConfig, build_world

CONFIG = WorldConfig(seed=3, extent_m=40.0, resolution_m=0.04)


@pytest.fixture(scope="module")
def world():
    return build_world(CONFIG)


@pytest.fixture(scope="module")
def camera():
    return default_camera(160, 120)


def _seen_cells(view, cell_m: float = 0.1) -> set[tuple[int, int]]:
    x, y = view.ground_x[view.hit], view.ground_y[view.hit]
    return set(zip(np.floor(x / cell_m).astype(int).tolist(), np.floor(y / cell_m).astype(int).tolist()))


@pytest.mark.parametrize(("first", "second"), [
    (((20, 20, 9), 30, 90), ((20.6, 19.5, 9.5), 40, 87)),
    (((15, 18, 8), 200, 70), ((15.5, 18.4, 8.6), 190, 73)),
    (((20, 20, 9), 30, 90), ((24, 22, 10), 60, 80)),
])
def test_footprint_iou_matches_the_ground_both_renders_see(world, camera, first, second):
    """The truth's polygon IoU against an independent count: ground cells hit by both renders' pixel rays."""
    poses = [camera_pose(*first), camera_pose(*second)]
    views = [render(world, camera, pose, dynamic_objects=[]) for pose in poses]
    cells = [_seen_cells(view) for view in views]
    raster_iou = len(cells[0] & cells[1]) / len(cells[0] | cells[1])
    polygons = [ground_footprint(camera, pose) for pose in poses]
    assert footprint_iou(*polygons) == pytest.approx(raster_iou, abs=0.03)
    assert footprint_iou(polygons[0], polygons[0]) == pytest.approx(1.0)


def test_footprint_corners_are_the_ground_points_of_the_corner_pixels(world, camera):
    """The polygon's vertices include where the corner pixels' rays meet the ground (the render's own ground_x/y)."""
    pose = camera_pose((18.0, 21.0, 9.0), 120.0, 75.0)
    view = render(world, camera, pose, dynamic_objects=[])
    polygon = ground_footprint(camera, pose)
    h, w = view.hit.shape
    for row, col in ((0, 0), (0, w - 1), (h - 1, w - 1), (h - 1, 0)):
        corner = np.array([view.ground_x[row, col], view.ground_y[row, col]], np.float64)
        assert np.linalg.norm(polygon - corner, axis=1).min() < 2e-3


def test_library_sizes_and_names():
    assert len(STATIC_NAMES) >= 12 and len(DYNAMIC_NAMES) >= 3
    assert not set(STATIC_NAMES) & set(DYNAMIC_NAMES)
    assert sorted(STATIC_NAMES + DYNAMIC_NAMES) == sorted(BOX_NAMES)
    # The world's five box classes keep their old YOLO ids.
    assert BOX_NAMES[:5] == ["car", "person", "bench", "animal", "tree"]
    assert len(SCENE_STATIC) == 11 and len(SCENE_DYNAMIC) == 2


def test_scene_static_objects_stay_and_movers_move(world, camera):
    scene = build_scene(world, seed=3)
    assert len(scene.static) > 10 and scene.movers
    assert {item.box_class for item in scene.static} <= {BOX_NAMES.index(n) for n in STATIC_NAMES}
    first, second = scene.dynamic(0, world), scene.dynamic(1, world)
    moved = {m.uid: (m.obj.x, m.obj.y) for m in first}
    assert any(uid in moved and moved[uid] != (m.obj.x, m.obj.y) for uid, m in ((m.uid, m) for m in second))
    assert scene.dynamic(0, world) == first  # a visit is a fixed moment
    # Same pose, two visits: every static scene label is the same box.
    item = scene.static[0]
    pose = camera_pose((item.obj.x, item.obj.y, 8.0), 0.0, 90.0)
    boxes = []
    for visit in (0, 1):
        view = render(world, camera, pose, visit=visit, dynamic_objects=[])
        instance, _ = draw_scene(world, camera, view, scene, visit, dynamic=False)
        boxes.append({uid: box for _, uid, box, _ in scene_labels(camera, view, scene.static, instance, 2 / 3)})
    assert item.uid in boxes[0] and boxes[0] == boxes[1]


def test_a_mover_parked_on_a_static_object_hides_its_label(world, camera):
    scene = build_scene(world, seed=3)
    item = next(i for i in scene.static if i.obj.length_m < 2.5)
    pose = camera_pose((item.obj.x, item.obj.y, 8.0), 0.0, 90.0)
    view = render(world, camera, pose, dynamic_objects=[])
    instance, _ = draw_scene(world, camera, view, scene, 0, dynamic=False)
    assert item.uid in {uid for _, uid, _, _ in scene_labels(camera, view, [item], instance, 2 / 3)}
    from dataclasses import replace

    van_kind = SCENE_DYNAMIC[0]
    van = replace(item, box_class=BOX_NAMES.index("van"),
                  obj=replace(item.obj, length_m=4.6, width_m=4.6, index=999999, colour=van_kind.colours_bgr[0]))
    covered = render(world, camera, pose, dynamic_objects=[])
    instance, _ = draw_scene(world, camera, covered, scene, 0, dynamic=False)
    from vloc_train.data.synth.object_scene import _draw_items

    _draw_items(camera, covered, [van], instance)
    assert item.uid not in {uid for _, uid, _, _ in scene_labels(camera, covered, [item], instance, 2 / 3)}
    assert not np.array_equal(view.image, covered.image)


def test_weather_is_seeded_and_changes_the_image():
    image = np.full((40, 50, 3), 90, np.uint8)
    assert apply_weather(image, "clear", np.random.default_rng(0)) is image
    haze = apply_weather(image, "haze", np.random.default_rng(0))
    assert haze.mean() > image.mean()
    rain = apply_weather(image, "rain", np.random.default_rng(1))
    assert np.array_equal(rain, apply_weather(image, "rain", np.random.default_rng(1)))
    with pytest.raises(ValueError):
        apply_weather(image, "snow", np.random.default_rng(0))


@pytest.fixture
def tiny_set(tmp_path, monkeypatch):
    monkeypatch.setitem(objects.SETTINGS, "small", {"places": 4, "visits": 3})
    monkeypatch.setattr(objects, "preset_world", lambda seed: build_world(WorldConfig(seed=int(seed), extent_m=40.0,
                                                                                        resolution_m=0.04)))
    monkeypatch.setattr(objects, "default_camera", lambda: default_camera(160, 120))
    return generate("objects", tmp_path / "o", seed=0)


def test_generated_loop_truth_follows_from_the_poses(tiny_set):
    out = tiny_set
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["static_classes"] == STATIC_NAMES and spec["dynamic_classes"] == DYNAMIC_NAMES
    from vloc_runtime.formats import read_camera_yaml

    camera = read_camera_yaml(out / "camera.yaml")
    threshold = spec["loop_truth"]["footprint_iou_threshold"]
    for split in ("train", "val", "test"):
        names = sorted(p.name for p in (out / "images" / split).glob("*.png"))
        poses = read_tum(out / "poses" / f"{split}.txt").matrices()
        assert len(names) == len(poses) == 3 * len({n.split("_")[1] for n in names})
        footprints = {name: ground_footprint(camera, pose) for name, pose in zip(names, poses)}
        with (out / "loop_truth" / f"{split}.csv").open(newline="") as handle:
            rows = {(r["image"], r["reference"]): r for r in csv.DictReader(handle)}
        for i, name in enumerate(names):
            for reference in names[:i]:
                iou = footprint_iou(footprints[name], footprints[reference])
                row = rows.get((name, reference))
                if iou < spec["loop_truth"]["listed_from_iou"]:
                    assert row is None
                    continue
                assert row is not None and float(row["footprint_iou"]) == pytest.approx(iou, abs=1e-3)
                assert row["loop"] == str(int(iou >= threshold))
        # Every revisit of a place is a loop with its first visit (the viewpoint change is small).
        for name in names:
            if not name.startswith("v00"):
                assert rows[(name, "v00" + name[3:])]["loop"] == "1"
    with (out / "visits.csv").open(newline="") as handle:
        visits = list(csv.DictReader(handle))
    assert {r["lighting"] for r in visits if r["visit"] == "1"} == {"same"}
    assert {r["lighting"] for r in visits if r["visit"] == "2"} == {"changed"}
    assert all(r["time_of_day"] != "noon" for r in visits if r["visit"] == "2")
    # The static copies of the test frames: same names, no dynamic class in their labels.
    dynamic_ids = {str(BOX_NAMES.index(n)) for n in DYNAMIC_NAMES}
    static_labels = sorted((out / "static" / "labels" / "test").glob("*.txt"))
    assert [p.stem for p in static_labels] == [Path(n).stem for n in sorted(p.name for p in (out / "images" / "test").glob("*"))]
    assert all(line.split()[0] not in dynamic_ids for p in static_labels for line in p.read_text().splitlines())
    assert math.isclose(spec["min_visible_fraction"], 2 / 3, abs_tol=1e-6)
