"""The dataset presets: layouts, exact labels, determinism, and the tooling accepting them.

Counts are shrunk with monkeypatch so the whole file runs in well under a minute; the
real ``--size small`` run through the CLI is the slow test at the end.
"""

from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from vloc_runtime.formats import read_camera_yaml, read_markers_csv, read_tum
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec
from vloc_runtime.positioning import read_marker_patterns
from vloc_runtime.subcommands import CommandError

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.synth import classes as C
from vloc_train.data.synth import generate
from vloc_train.data.synth.markers import CODEBOOK
from vloc_train.data.synth.presets import flight, markers, objects, pairs, segmentation
from vloc_train.data.synth.world import WorldConfig, build_world


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(markers.IMAGE_COUNT, "small", 10)
    monkeypatch.setitem(pairs.SPLIT_PAIRS, "small", {"train": 8, "val": 4, "test": 4})
    monkeypatch.setitem(segmentation.SETTINGS, "small", {"images": 10, "width": 160, "height": 120})
    monkeypatch.setitem(objects.SETTINGS, "small", {"places": 3, "visits": 2})
    monkeypatch.setitem(flight.SETTINGS, "small", {"width": 96, "height": 72, "survey": False})
    monkeypatch.setitem(flight.PASSES, "learning", (2.0, "noon", 0))
    monkeypatch.setitem(flight.PASSES, "localization", (4.0, "evening", 1))
    # A 40 m world at 4 cm/px builds in a fraction of a second; the layout logic is the same.
    for module in (markers, pairs, segmentation, objects, flight):
        monkeypatch.setattr(module, "preset_world",
                            lambda seed: build_world(WorldConfig(seed=int(seed), extent_m=40.0, resolution_m=0.04)))


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_markers_labels_match_markers_csv_projected_with_camera_and_pose(tiny, tmp_path):
    out = generate("markers", tmp_path / "m", seed=0)
    camera = read_camera_yaml(out / "camera.yaml")
    marker_map = read_markers_csv(out / "markers.csv")
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["nc"] == 13 and len(spec["names"]) == 13 and spec["kpt_shape"] == [5, 3]
    assert sorted(marker_map) == list(range(13))
    # The printed bits travel with the set, so `vloc-runtime pnp` reads marker ids from the image by default.
    patterns = read_marker_patterns(out / "marker_patterns.json")
    assert sorted(patterns) == sorted(marker_map)
    assert all(np.array_equal(patterns[marker_id], CODEBOOK[marker_id]) for marker_id in patterns)
    assert min(m.size_m for m in marker_map.values()) == pytest.approx(0.3)
    assert max(m.size_m for m in marker_map.values()) == pytest.approx(1.5)
    width, height = camera.image_width, camera.image_height
    checked = 0
    counts = {}
    for split in ("train", "val", "test"):
        images = sorted((out / "images" / split).glob("*.png"))
        poses = read_tum(out / "poses" / f"{split}.txt").matrices()
        counts[split] = len(images)
        assert len(images) == len(poses)
        for image, pose in zip(images, poses):
            label_file = out / "labels" / split / f"{image.stem}.txt"
            assert (out / "voc" / split / f"{image.stem}.xml").is_file()
            rvec, tvec = camera_to_world_to_rvec_tvec(pose)
            for line in label_file.read_text().splitlines():
                values = [float(v) for v in line.split()]
                assert len(values) == 5 + 15
                marker = marker_map[int(values[0])]
                cx, cy, w, h = values[1:5]
                x0, x1 = (cx - w / 2) * width, (cx + w / 2) * width
                y0, y1 = (cy - h / 2) * height, (cy + h / 2) * height
                keypoints = np.asarray(values[5:]).reshape(5, 3)
                projected, _ = cv2.projectPoints(marker.keypoints_world(), rvec, tvec, camera.camera_matrix,
                                                 camera.distortion_coefficients)
                projected = projected.reshape(-1, 2)
                for (kx, ky, visibility), (px, py) in zip(keypoints, projected):
                    inside = 0 <= px <= width - 1 and 0 <= py <= height - 1
                    if visibility > 0:
                        assert math.hypot(kx * width - px, ky * height - py) < 0.5
                        checked += 1
                    else:
                        assert (kx, ky) == (0.0, 0.0) and not inside
                    if inside:
                        # The box encloses every projected corner inside the image.
                        assert x0 - 1e-3 <= px <= x1 + 1e-3 and y0 - 1e-3 <= py <= y1 + 1e-3
    assert checked >= 12
    assert counts == {"train": 7, "val": 1, "test": 2}  # 7:1:2 of 10
    assert vloc_data(["validate", str(out / "dataset.yaml")]) == 0


def test_pairs_easy_layout_balance_and_geometry_rules(tiny, tmp_path):
    """The easy set (the quickstart's) keeps the rules of earlier versions; the hard default: test_synth_pairs_hard.py."""
    out = generate("pairs_easy", tmp_path / "p", seed=0)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    for split, expected in (("train", 8), ("val", 4), ("test", 4)):
        rows = _rows(out / f"{split}.csv")
        assert len(rows) == expected
        assert list(rows[0]) == ["image_a", "image_b", "label", "distance_m", "yaw_deg", "condition_a", "condition_b"]
        labels = [int(r["label"]) for r in rows]
        assert sum(labels) == expected // 2
        for row in rows:
            assert row["condition_a"] != row["condition_b"]
            image = cv2.imread(str(out / row["image_a"]))
            assert image.shape == (224, 224, 3)
            if row["label"] == "1":
                assert float(row["distance_m"]) <= spec["positive_radius_m"] + 1e-6
                assert float(row["yaw_deg"]) <= spec["positive_max_yaw_deg"] + 1e-6
            else:
                assert float(row["distance_m"]) >= spec["negative_min_distance_m"] - 1e-6
    meta = {r["image"]: r for r in _rows(out / "conditions.csv")}
    test_x = [float(meta[r["image_a"]]["x"]) for r in _rows(out / "test.csv")]
    train_x = [float(meta[r["image_a"]]["x"]) for r in _rows(out / "train.csv")]
    assert min(test_x) >= spec["regions"]["test_x_m"][0] > max(train_x)
    assert vloc_data(["validate", str(out / "train.csv")]) == 0


def test_same_seed_gives_byte_identical_files(tiny, tmp_path):
    first = _hashes(generate("pairs", tmp_path / "a", seed=0))
    second = _hashes(generate("pairs", tmp_path / "b", seed=0))
    other = _hashes(generate("pairs", tmp_path / "c", seed=1))
    assert first == second
    assert len(first) > 10
    assert first["train.csv"] != other["train.csv"]
    assert first == _hashes(tmp_path / "a")  # nothing left behind or touched afterwards
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_markers_determinism(tiny, tmp_path):
    assert _hashes(generate("markers", tmp_path / "a", seed=0)) == _hashes(generate("markers", tmp_path / "b", seed=0))


def test_generate_reuses_refuses_and_overwrites(tiny, tmp_path):
    out = generate("pairs", tmp_path / "p", seed=0)
    stamp = (out / "train.csv").stat().st_mtime_ns
    assert generate("pairs", out, seed=0) == out
    assert (out / "train.csv").stat().st_mtime_ns == stamp  # same request: returned as is
    with pytest.raises(CommandError, match="not empty"):
        generate("pairs", out, seed=1)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(CommandError, match="overwrite"):
        generate("objects", foreign)
    assert (foreign / "notes.txt").read_text() == "mine"
    generate("pairs", out, seed=1, overwrite=True)
    assert yaml.safe_load((out / "dataset.yaml").read_text())["generator"]["seed"] == 1
    with pytest.raises(CommandError, match="unknown preset"):
        generate("nope", tmp_path / "x")


def test_cli_reports_user_errors_in_one_line(tiny, tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x").write_text("x")
    assert vloc_data(["generate", "pairs", "--out", str(foreign)]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "not empty" in error[0]


def test_segmentation_masks_depth_and_boxes(tiny, tmp_path):
    out = generate("segmentation", tmp_path / "s", seed=0)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["names"][0] == "sky" and spec["ignore_index"] == 255 and spec["depth_scale"] == 1000
    assert {"road", "grass", "building", "water", "tree", "pavement", "car", "person"} <= set(spec["names"])
    camera = read_camera_yaml(out / "camera.yaml")
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    for split in ("train", "val", "test"):
        images = sorted((out / "images" / split).glob("*.png"))
        poses = read_tum(out / "poses" / f"{split}.txt").matrices()
        for image, pose in zip(images, poses):
            mask = cv2.imread(str(out / "masks" / split / image.name), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(out / "depth" / split / image.name), cv2.IMREAD_UNCHANGED)
            assert mask.dtype == np.uint8 and depth.dtype == np.uint16
            assert mask.shape == depth.shape == (camera.image_height, camera.image_width)
            assert mask.max() < len(spec["names"])
            assert np.all(depth[mask == C.SKY] == 0)
            # Depth against the stored pose and camera: the ray/plane distance along the optical axis.
            rows, cols = np.mgrid[0:camera.image_height:11, 0:camera.image_width:13]
            pixels = np.column_stack([cols.ravel(), rows.ravel()]).astype(np.float64).reshape(-1, 1, 2)
            normalised = cv2.undistortPoints(pixels, camera.camera_matrix, camera.distortion_coefficients,
                                             criteria=criteria).reshape(-1, 2)
            rays = np.column_stack([normalised, np.ones(len(normalised))]) @ pose[:3, :3].T
            expected = np.where(rays[:, 2] < 0, -pose[2, 3] / np.minimum(rays[:, 2], -1e-12), 0.0)
            expected_mm = np.where((expected > 0) & (expected * 1000 <= 65535), np.round(expected * 1000), 0)
            got = depth[rows.ravel(), cols.ravel()].astype(float)
            assert np.max(np.abs(got - expected_mm)) <= 1.0
            for line in (out / "labels" / split / f"{image.stem}.txt").read_text().splitlines():
                cls, cx, cy, w, h = line.split()
                assert 0 <= int(cls) < len(spec["box_names"])
                assert 0 <= float(cx) <= 1 and 0 < float(w) <= 1 and 0 < float(h) <= 1
    assert vloc_data(["validate", str(out / "dataset.yaml")]) == 0


def test_flight_passes_and_poses(tiny, tmp_path):
    out = generate("flight", tmp_path / "f", seed=0)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert set(spec["trajectories"]) == {"loop", "figure8", "s_shape"}
    for name, length in (("loop", 24.0), ("figure8", 42.5), ("s_shape", 22.0)):
        assert spec["trajectories"][name]["length_m"] == length
        for pass_name, spacing in (("learning", 2.0), ("localization", 4.0)):
            folder = out / name / pass_name
            trajectory = read_tum(folder / "poses.txt")
            images = sorted((folder / "images").glob("*.png"))
            assert len(images) == len(trajectory) >= 5
            steps = np.linalg.norm(np.diff(trajectory.positions[:, :2], axis=0), axis=1)
            assert np.allclose(np.diff(trajectory.timestamps), spacing / 0.5)
            tolerance = 0.02 if pass_name == "learning" else 0.5  # localization pass weaves off the path
            assert np.all(np.abs(steps - spacing) < spacing * 0.2 + tolerance)
            assert np.allclose(trajectory.positions[:, 2], spec["altitude_m"])
    first = cv2.imread(str(out / "loop" / "learning" / "images" / "000000.png"))
    later = cv2.imread(str(out / "loop" / "localization" / "images" / "000000.png"))
    assert first.mean() > later.mean()  # noon versus evening


def test_objects_revisits_static_and_dynamic(tiny, tmp_path):
    out = generate("objects", tmp_path / "o", seed=0)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    # The object scene (docs/object_loops.md) adds 11 static and 2 dynamic kinds to the world's own.
    assert {"car", "bench", "tree"} <= set(spec["static_classes"]) and len(spec["static_classes"]) == 14
    assert {"person", "animal"} <= set(spec["dynamic_classes"]) and len(spec["dynamic_classes"]) == 4
    rows = _rows(out / "visits.csv")
    assert len(rows) == 6 and {r["place_id"] for r in rows} == {"0", "1", "2"}
    assert len(read_tum(out / "poses.txt")) == 6
    for row in rows:
        label = out / "labels" / row["split"] / (Path(row["image"]).stem + ".txt")
        assert label.is_file()
    assert vloc_data(["validate", str(out / "dataset.yaml")]) == 0


@pytest.mark.slow
def test_cli_generate_pairs_small_then_validate(tmp_path):
    out = tmp_path / "pairs"
    assert vloc_data(["generate", "pairs", "--size", "small", "--out", str(out)]) == 0
    total = sum(len(_rows(out / f"{s}.csv")) for s in ("train", "val", "test"))
    assert total <= 400
    for split in ("train", "val", "test"):
        assert vloc_data(["validate", str(out / f"{split}.csv")]) == 0


def test_concurrent_identical_requests_keep_one_complete_dataset(tiny, tmp_path, monkeypatch):
    """Two processes (say two DDP ranks) generating the same set: the loser keeps the winner's folder."""
    out = tmp_path / "p"
    reference = _hashes(generate("pairs", tmp_path / "reference", seed=0))
    real_writer = pairs.write_dataset

    def slow_writer(staging, seed, size, progress, writer):
        real_writer(staging, seed, size, progress, writer)
        # While this process was rendering, another finished first.
        if not out.exists():
            monkeypatch.setattr(pairs, "write_dataset", real_writer)
            generate("pairs", out, seed=0)

    monkeypatch.setattr(pairs, "write_dataset", slow_writer)
    assert generate("pairs", out, seed=0) == out.resolve()
    assert _hashes(out) == reference
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
