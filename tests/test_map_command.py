"""``vloc-runtime map`` end to end: outputs, exclusions, refusals (exit 2, file named), a generated set, a model."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.cli import main as runtime_main
from vloc_runtime.formats import CameraModel, Trajectory, write_camera_yaml, write_tum
from vloc_runtime.pointcloud import read_ply

NAMES = ["sky", "road", "grass", "person"]
PALETTE = [[135, 206, 235], [70, 70, 70], [60, 160, 60], [220, 20, 60]]
NADIR = np.diag([1.0, -1.0, -1.0])  # camera x east, y south, z down


def _dataset(root: Path, frames: int = 3, width: int = 80, height: int = 60) -> dict[str, Path]:
    """Nadir frames 6 m over the ground plane: depth 6 m (optical axis) everywhere, sky rows at a bogus 20 m."""
    camera = CameraModel.from_intrinsics(70.0, 70.0, width / 2 - 0.3, height / 2 + 0.2, width, height, (-0.1, 0.02, 0.0, 0.0, 0.0))
    write_camera_yaml(root / "camera.yaml", camera)
    (root / "dataset.yaml").write_text(f"names: [{', '.join(NAMES)}]\nnc: {len(NAMES)}\nignore_index: 255\n"
                                       f"palette: {json.dumps(PALETTE)}\n")
    for folder in ("images", "depth", "masks"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    poses = []
    rng = np.random.default_rng(0)
    for index in range(frames):
        labels = np.full((height, width), 1, np.uint8)
        labels[:, width // 2:] = 2
        labels[:6] = 0
        labels[30:40, 10:20] = 3
        depth = np.full((height, width), 6000, np.uint16)
        depth[:6] = 20000
        depth[30:40, 10:20] = 4300  # a person 1.7 m tall
        image = rng.integers(0, 256, (height, width, 3)).astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"{index:03d}.png"), image)
        cv2.imwrite(str(root / "masks" / f"{index:03d}.png"), labels)
        cv2.imwrite(str(root / "depth" / f"{index:03d}.png"), depth)
        pose = np.eye(4)
        pose[:3, :3] = NADIR
        pose[:3, 3] = (10.0 + 0.5 * index, 20.0, 6.0)
        poses.append(pose)
    write_tum(root / "poses.txt", Trajectory.from_matrices(range(frames), np.stack(poses)))
    return {"camera": root / "camera.yaml", "images": root / "images", "depth": root / "depth", "labels": root / "masks",
            "poses": root / "poses.txt"}


def _arguments(paths: dict[str, Path], out: Path, *extra: str) -> list[str]:
    arguments = ["map", "--quiet", "--out", str(out)]
    for key in ("camera", "images", "depth", "labels", "poses"):
        arguments += [f"--{key}", str(paths[key])]
    return arguments + list(extra)


def test_map_command_writes_ply_top_view_and_counts(tmp_path: Path) -> None:
    paths = _dataset(tmp_path / "data")
    out = tmp_path / "map"
    assert runtime_main(_arguments(paths, out, "--voxel-size", "0.2")) == 0
    cloud = read_ply(out / "map.ply")
    counts = json.loads((out / "class_counts.json").read_text())
    assert len(cloud) == counts["voxels"] == sum(counts["voxels_per_class"].values()) > 100
    assert set(np.unique(cloud.labels).tolist()) == {1, 2}  # sky and person never enter
    assert np.abs(cloud.points[:, 2]).max() < 1e-3  # everything on the ground (depth in whole millimetres)
    assert cloud.class_names == NAMES
    assert counts["pixels"]["excluded_by_class"] == {"sky": 3 * 6 * 80, "person": 3 * 100}
    assert counts["frames"] == 3 and counts["excluded_classes"] == ["sky", "person"]
    top = cv2.imread(str(out / "top_view.png"))
    assert top is not None and top.shape[1] > 150
    # road (70, 70, 70) is in the top view, in BGR
    assert (top.reshape(-1, 3) == [70, 70, 70]).all(axis=1).any()


def test_keeping_the_sky_lets_sky_points_in(tmp_path: Path) -> None:
    paths = _dataset(tmp_path / "data", frames=1)
    out = tmp_path / "map"
    assert runtime_main(_arguments(paths, out, "--exclude", "person")) == 0
    cloud = read_ply(out / "map.ply")
    sky = cloud.labels == 0
    assert sky.any() and np.allclose(cloud.points[sky, 2], -14.0, atol=1e-3)  # 20 m below a camera at 6 m


@pytest.mark.parametrize("damage, message", [
    ("short_poses", r"poses.txt: 2 poses for 3 images"),
    ("missing_depth", r"images/001.png: no depth image 001.png"),
    ("depth_8bit", r"depth/002.png: depth must be a single-channel uint16"),
    ("depth_size", r"depth/000.png: depth is 40x30, its image 80x60"),
    ("image_size", r"images/001.png: image is 40x30, the camera file says 80x60"),
    ("label_value", r"masks/002.png: class id\(s\) 9 beyond the 4 classes"),
    ("bad_exclude", r"--exclude names unknown class\(es\) car"),
])
def test_inputs_that_disagree_exit_2_naming_the_file(tmp_path: Path, capsys, damage: str, message: str) -> None:
    paths = _dataset(tmp_path / "data")
    extra: list[str] = []
    if damage == "short_poses":
        lines = paths["poses"].read_text().splitlines()
        paths["poses"].write_text("\n".join(lines[:2]) + "\n")
    elif damage == "missing_depth":
        (paths["depth"] / "001.png").unlink()
    elif damage == "depth_8bit":
        cv2.imwrite(str(paths["depth"] / "002.png"), np.full((60, 80), 6, np.uint8))
    elif damage == "depth_size":
        cv2.imwrite(str(paths["depth"] / "000.png"), np.full((30, 40), 6000, np.uint16))
    elif damage == "image_size":
        cv2.imwrite(str(paths["images"] / "001.png"), np.zeros((30, 40, 3), np.uint8))
    elif damage == "label_value":
        cv2.imwrite(str(paths["labels"] / "002.png"), np.full((60, 80), 9, np.uint8))
    elif damage == "bad_exclude":
        extra = ["--exclude", "sky,car"]
    capsys.readouterr()
    assert runtime_main(_arguments(paths, tmp_path / "out", *extra)) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and error.startswith("vloc-runtime map: error:")
    assert __import__("re").search(message, error), error
    assert not (tmp_path / "out" / "map.ply").exists()


@pytest.fixture(scope="module")
def generated_segmentation(tmp_path_factory) -> Path:
    pytest.importorskip("vloc_train")
    from vloc_train.data.synth import generate

    return generate("segmentation", tmp_path_factory.mktemp("seg") / "seg", seed=5, size="small")


@pytest.mark.slow
def test_map_of_a_generated_segmentation_split_lies_on_the_ground(tmp_path: Path, generated_segmentation: Path) -> None:
    """The synthetic world's (flat) test split with its ground-truth masks: every voxel centroid on z = 0."""
    data = generated_segmentation
    out = tmp_path / "map"
    assert runtime_main(["map", "--quiet", "--labels", str(data / "masks" / "test"), "--camera", str(data / "camera.yaml"),
                         "--images", str(data / "images" / "test"), "--depth", str(data / "depth" / "test"),
                         "--poses", str(data / "poses" / "test.txt"), "--out", str(out)]) == 0
    cloud = read_ply(out / "map.ply")
    counts = json.loads((out / "class_counts.json").read_text())
    assert len(cloud) == counts["voxels"] > 10000
    if "structures" not in (data / "dataset.yaml").read_text():
        assert np.abs(cloud.points[:, 2]).max() < 2e-3  # millimetre depth steps at up to 40 m
    assert not set(np.unique(cloud.labels).tolist()) & {0, 8, 10}  # sky, person, animal


@pytest.mark.slow
def test_map_command_with_a_segmentation_model(tmp_path: Path) -> None:
    """--model runs the ONNX segmenter (as vloc-runtime segment does) and maps its labels over the model's class list."""
    pytest.importorskip("torch")
    from test_runtime_segment import _module

    from vloc_train.export.onnx_export import export_onnx

    model = export_onnx(_module("psp", det_classes=0, seg_classes=3), tmp_path / "seg.onnx").path
    paths = _dataset(tmp_path / "data", frames=2)
    out = tmp_path / "map"
    arguments = ["map", "--quiet", "--model", str(model), "--out", str(out), "--exclude", "none"]
    for key in ("camera", "images", "depth", "poses"):
        arguments += [f"--{key}", str(paths[key])]
    assert runtime_main(arguments) == 0
    cloud = read_ply(out / "map.ply")
    counts = json.loads((out / "class_counts.json").read_text())
    assert len(cloud) == counts["voxels"] > 0 and cloud.labels.max() < 3
    assert counts["labels_from"].startswith("model ")


@pytest.mark.slow
def test_evaluation_script_scores_the_truth_as_perfect_and_noise_as_worse(tmp_path: Path, generated_segmentation: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import eval_semantic_map

    out = tmp_path / "eval"
    assert eval_semantic_map.main(["--data", str(generated_segmentation), "--frames", "6", "--out", str(out),
                                   "--noise-rotation", "0.2"]) == 0
    result = json.loads((out / "metrics.json").read_text())
    for key in ("label_accuracy", "map_miou", "geometric_rmse_m", "geometric_p95_m", "completeness"):
        assert result[key] is not None
    truth, noisy = result["rows"]
    assert truth["label_accuracy"] == 1.0 and truth["map_miou"] == 1.0
    assert truth["geometric_rmse_m"] < 2e-3 and truth["completeness"] > 0.99
    assert noisy["geometric_rmse_m"] > 10 * truth["geometric_rmse_m"] and noisy["completeness"] < truth["completeness"]
    assert (out / "top_view_with_sky.png").is_file() and (out / "report.md").read_text().startswith("# Semantic map evaluation")


def test_pose_noise_is_seeded_and_zero_noise_is_the_identity() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from eval_semantic_map import noisy_poses

    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, 3] = np.arange(15).reshape(5, 3)
    np.testing.assert_allclose(noisy_poses(poses, 0.0, 0.0, 0), poses, atol=1e-12)
    first, again = noisy_poses(poses, 0.02, 0.5, 3), noisy_poses(poses, 0.02, 0.5, 3)
    np.testing.assert_array_equal(first, again)
    steps = np.linalg.norm(first[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert 0 < steps[0] < 0.15 and not np.allclose(first, noisy_poses(poses, 0.02, 0.5, 4))
