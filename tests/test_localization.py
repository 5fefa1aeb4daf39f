"""The localization system: place verification on rendered ground images, VO + loop correction, the commands.

Fast tests render a textured ground plane with known camera poses (a homography per view,
no distortion), so every true pose is exact. The slow test runs ``vloc-runtime map-build``
and ``localize`` end to end on the synthetic loop flight with a small untrained ONNX model.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, Trajectory, read_trajectory, write_camera_yaml, write_tum
from vloc_runtime.keyframe_map import KeyframeMap
from vloc_runtime.localization import LocalizationConfig, LocalizationSystem
from vloc_runtime.odometry import FixedAltitude, VisualOdometry
from vloc_runtime.place_verification import PlaceVerifier
from vloc_runtime.trajectory_metrics import drift_errors
from vloc_runtime.trajectory_plot import LoopMark, draw_top_view

pytest.importorskip("gtsam")

REPO = Path(__file__).resolve().parents[1]
METRES_PER_PIXEL = 0.02
CAMERA = CameraModel.from_intrinsics(250.0, 250.0, 160.0, 120.0, 320, 240)
ALTITUDE_M = 5.0
CENTRE = np.array([12.0, 12.0])
RADIUS_M = 1.6


def ortho_texture(size_px: int = 1200, seed: int = 0) -> np.ndarray:
    """A ground orthophoto with structure at several scales and many corners (ORB and KLT need them)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((size_px, size_px, 3), np.float32)
    for cells, weight in ((6, 90.0), (30, 60.0), (150, 40.0)):
        noise = rng.uniform(-1, 1, (cells, cells, 3)).astype(np.float32)
        image += weight * cv2.resize(noise, (size_px, size_px), interpolation=cv2.INTER_CUBIC)
    image = np.clip(image + 128, 0, 255).astype(np.uint8)
    for _ in range(1500):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = (int(v) for v in rng.integers(0, size_px, 2))
        w, h = (int(v) for v in rng.integers(4, 30, 2))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, -1)
        else:
            cv2.circle(image, (x, y), w // 2, colour, -1)
    return image


def nadir(x: float, y: float, yaw: float, altitude: float = ALTITUDE_M) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [x, y, altitude]
    return pose


def render(ortho: np.ndarray, pose: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """The view of a camera at ``pose`` (camera-to-world) over the ground z = 0 painted with ``ortho``."""
    rotation_wc = pose[:3, :3].T
    translation = -rotation_wc @ pose[:3, 3]
    ground_to_image = CAMERA.camera_matrix @ np.column_stack([rotation_wc[:, 0], rotation_wc[:, 1], translation])
    ortho_to_ground = np.diag([METRES_PER_PIXEL, METRES_PER_PIXEL, 1.0])
    view = cv2.warpPerspective(ortho, ground_to_image @ ortho_to_ground, (CAMERA.image_width, CAMERA.image_height),
                               flags=cv2.INTER_LINEAR)  # fmt: skip
    return np.clip(view.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def circle(spacing_m: float, start_m: float = 0.0, radial_offset: float = 0.0, laps: float = 1.0) -> np.ndarray:
    length = 2 * math.pi * RADIUS_M * laps
    poses = []
    for distance in np.arange(start_m, length - 1e-9, spacing_m):
        angle = distance / RADIUS_M
        radius = RADIUS_M + radial_offset * math.sin(3 * angle)
        x, y = CENTRE + radius * np.array([math.cos(angle), math.sin(angle)])
        poses.append(nadir(x, y, angle + math.pi / 2))
    return np.stack(poses)


@pytest.fixture(scope="module")
def scene():
    ortho = ortho_texture()
    learning = circle(0.125)
    flight = circle(0.5, start_m=0.25, radial_offset=0.08)
    return {
        "ortho": ortho,
        "learning": learning,
        "learning_images": [render(ortho, pose) for pose in learning],
        "flight": flight,
        "flight_images": [render(ortho, pose, gain=0.75) for pose in flight],
    }


# ----------------------------------------------------------------------------------- verification


def test_verification_recovers_a_known_relative_pose(scene) -> None:
    ortho = scene["ortho"]
    keyframe_pose = nadir(10.0, 10.0, 0.3)
    current_pose = nadir(10.25, 9.9, 0.45, altitude=5.2)
    verifier = PlaceVerifier(CAMERA)
    result = verifier.verify(verifier.features(render(ortho, current_pose, gain=0.7)),
                             verifier.features(render(ortho, keyframe_pose)), keyframe_pose, current_altitude_m=5.2)  # fmt: skip
    assert result.accepted, result.reason
    assert result.inliers >= 100 and result.inlier_ratio > 0.5
    expected = np.linalg.inv(keyframe_pose) @ current_pose
    # ORB keypoints are found on a scale pyramid (1.2x a level), so their positions are good to a
    # fraction of a pixel only: a few centimetres at 5 m (a pixel is 2 cm there).
    assert np.linalg.norm(result.relative[:3, 3] - expected[:3, 3]) < 0.05
    rotation_error = cv2.Rodrigues(result.relative[:3, :3].T @ expected[:3, :3])[0]
    assert np.degrees(np.linalg.norm(rotation_error)) < 1.0
    assert np.linalg.norm(result.current_pose[:3, 3] - current_pose[:3, 3]) < 0.05


def test_verification_rejects_another_place_and_a_wrong_altitude(scene) -> None:
    ortho = scene["ortho"]
    verifier = PlaceVerifier(CAMERA)
    current = verifier.features(render(ortho, nadir(6.0, 6.0, 0.0)))
    elsewhere = nadir(16.0, 15.0, 1.0)
    result = verifier.verify(current, verifier.features(render(ortho, elsewhere)), elsewhere)
    assert not result.accepted and result.relative is None
    here = nadir(6.1, 6.0, 0.1)
    wrong_height = verifier.verify(current, verifier.features(render(ortho, here)), here, current_altitude_m=8.0)
    assert not wrong_height.accepted and "altitude" in wrong_height.reason


def test_ground_points_intersect_the_plane() -> None:
    verifier = PlaceVerifier(CAMERA)
    pose = nadir(3.0, 4.0, 0.0)
    points = verifier.ground_points(np.array([[160.0, 120.0], [160.0 + 50.0, 120.0]]), pose)
    np.testing.assert_allclose(points[0], [3.0, 4.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(points[1], [3.0 + 50.0 * ALTITUDE_M / 250.0, 4.0, 0.0], atol=1e-9)


# ----------------------------------------------------------------------------------- the system


class PositionOracle:
    """Embeds each queried frame as its true position, so the map's nearest keyframe is the true place.

    ``false_at`` maps a query number to a position to return instead: a forced wrong match.
    """

    def __init__(self, truth: np.ndarray, false_at: dict[int, np.ndarray] | None = None):
        self.truth, self.false_at, self.calls, self.frame = truth, dict(false_at or {}), 0, 0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        position = self.false_at.get(self.calls, self.truth[self.frame, :3, 3])
        self.calls += 1
        return np.asarray(position, dtype=np.float32)


def position_map(scene) -> KeyframeMap:
    keyframe_map = KeyframeMap(3, "euclidean")
    for index, pose in enumerate(scene["learning"]):
        keyframe_map.add(f"{index:04d}", index * 0.25, pose, pose[:3, 3].astype(np.float32))
    return keyframe_map


def fly(scene, correction: str, verify: bool = True, false_at=None, radius: float | None = 1.0):
    """Localize the rendered flight; the VO is told 5.5 m for a 5 m flight (a 10 % scale error, so it drifts)."""
    truth = scene["flight"]
    embed = PositionOracle(truth, false_at)
    odometry = VisualOdometry(CAMERA, FixedAltitude(5.5), initial_pose=truth[0])
    config = LocalizationConfig(correction=correction, csr_m=0.5, search_radius_m=radius, verify=verify)
    system = LocalizationSystem(odometry, embed, position_map(scene), lambda i: scene["learning_images"][i],
                                PlaceVerifier(CAMERA), config, altitude_at=lambda t: 5.0)  # fmt: skip
    results = []
    for frame, image in enumerate(scene["flight_images"]):
        embed.frame = frame
        results.append(system.process(image, 1.0 + frame, f"{frame:04d}.png"))
    return results


def drift_cm(results, truth, key: str = "corrected_pose") -> float:
    return float(drift_errors(np.stack([getattr(r, key) for r in results]), truth).mean() * 100)


@pytest.fixture(scope="module")
def vo_alone(scene):
    return fly(scene, "none")


def test_vo_alone_drifts_and_does_not_query(scene, vo_alone) -> None:
    assert drift_cm(vo_alone, scene["flight"]) > 8.0
    assert all(r.loop is None for r in vo_alone)
    np.testing.assert_allclose(vo_alone[-1].vo_pose, vo_alone[-1].corrected_pose)


@pytest.mark.parametrize("correction", ["reset", "graph"])
def test_reset_and_graph_reduce_drift(scene, vo_alone, correction: str) -> None:
    results = fly(scene, correction)
    events = [r.loop for r in results if r.loop is not None]
    # One query per 0.5 m of VO-estimated travel at the frame nearest each mark: about every frame
    # after the first (the VO's 10 % scale error makes two marks fall between two frames now and then).
    assert len(results) - 3 <= len(events) <= len(results) - 1
    assert sum(e.accepted for e in events) >= 0.8 * len(events)
    corrected, vo = drift_cm(results, scene["flight"]), drift_cm(vo_alone, scene["flight"])
    assert corrected < vo / 3
    assert corrected < 10.0  # the VO alone drifts about 50 cm here
    # The VO-alone pose inside a corrected run is the odometry's own motion, never snapped.
    assert drift_cm(results, scene["flight"], "vo_pose") > corrected


def test_csr_spaces_the_queries(scene) -> None:
    truth = scene["flight"]
    odometry = VisualOdometry(CAMERA, FixedAltitude(5.0), initial_pose=truth[0])
    system = LocalizationSystem(odometry, PositionOracle(truth), position_map(scene), None, None,
                                LocalizationConfig(correction="reset", csr_m=1.0, verify=False))  # fmt: skip
    queried = [system.process(image, 1.0 + i).loop is not None for i, image in enumerate(scene["flight_images"])]
    assert sum(queried) == pytest.approx((len(truth) - 1) / 2, abs=1)
    assert system.costs.queries == sum(queried)


def test_injected_false_loop_does_not_make_graph_worse_than_vo(scene, vo_alone) -> None:
    truth = scene["flight"]
    opposite = 2 * np.r_[CENTRE, ALTITUDE_M] - truth[8, :3, 3]
    opposite[2] = ALTITUDE_M
    # Unverified and ungated, so the wrong keyframe (3 m away, across the circle) is accepted.
    results = fly(scene, "graph", verify=False, false_at={7: opposite}, radius=None)
    event = results[8].loop
    assert event.accepted and np.linalg.norm(scene["learning"][event.keyframe][:3, 3] - truth[8, :3, 3]) > 2.5
    assert drift_cm(results, truth) < drift_cm(vo_alone, truth)
    assert np.linalg.norm(results[8].corrected_pose[:3, 3] - truth[8, :3, 3]) < 0.5
    # Verification refuses the same forced match.
    checked = fly(scene, "reset", verify=True, false_at={7: opposite}, radius=None)
    assert not checked[8].loop.accepted and checked[8].loop.reason.startswith("verification")


def test_configuration_errors(scene) -> None:
    with pytest.raises(InputError, match="correction 'magic'"):
        LocalizationConfig(correction="magic")
    with pytest.raises(InputError, match="CSR"):
        LocalizationConfig(csr_m=0.0)
    odometry = VisualOdometry(CAMERA, FixedAltitude(5.0), initial_pose=scene["flight"][0])
    with pytest.raises(InputError, match="no verifier"):
        LocalizationSystem(odometry, lambda image: np.zeros(3), position_map(scene), None, None, LocalizationConfig())


def test_top_view_draws_every_path() -> None:
    image = draw_top_view({"truth": np.array([[0.0, 0.0], [4.0, 0.0]]), "vo": np.array([[0.0, 1.0], [4.0, 1.0]])},
                          [LoopMark((2.0, 1.0), True, (2.0, 0.0)), LoopMark((3.0, 1.0), False)], "test")  # fmt: skip
    assert image.shape == (900, 900, 3)
    red = (image[:, :, 2] > 180) & (image[:, :, 1] < 80) & (image[:, :, 0] < 80)
    green = (image[:, :, 1] > 140) & (image[:, :, 0] < 90) & (image[:, :, 2] < 90)
    assert red.sum() > 500 and green.sum() > 20


# ----------------------------------------------------------------------------------- the commands

NO_TORCH = (
    "import sys\nsys.modules['torch'] = None\nsys.modules['vloc_train'] = None\n"
    "from vloc_runtime.cli import main\nsys.exit(main(sys.argv[1:]))\n"
)


def runtime(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", NO_TORCH, *map(str, args)], capture_output=True, text=True,
                          timeout=300, env=env)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    """An untrained 16-d Siamese YOLOv5 branch at 64 px with real BatchNorm statistics (as test_runtime_loop)."""
    torch = pytest.importorskip("torch")
    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.siamese import SiameseModule

    torch.manual_seed(0)
    module = SiameseModule(backbone="yolov5", embedding_dim=16, input_size=[64, 64], mean=[0.5] * 3, std=[0.25] * 3)
    for layer in module.modules():
        if isinstance(layer, torch.nn.BatchNorm2d):
            layer.reset_running_stats()
            layer.momentum = None
    module.train()
    with torch.no_grad():
        module.network.embed(torch.rand(8, 3, 64, 64))
    module.eval()
    module.distance_threshold.fill_(1e9)  # untrained: every keyframe passes, verification decides
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    export_onnx(module, path)
    return path


@pytest.fixture(scope="module")
def rendered_flight(scene, tmp_path_factory) -> Path:
    """The rendered scene written as a flight set: learning and localization passes, poses, camera."""
    root = tmp_path_factory.mktemp("flight")
    write_camera_yaml(root / "camera.yaml", CAMERA)
    for name, poses, images in (("learning", scene["learning"], scene["learning_images"]),
                                ("localization", scene["flight"], scene["flight_images"])):  # fmt: skip
        (root / name / "images").mkdir(parents=True)
        for index, image in enumerate(images):
            cv2.imwrite(str(root / name / "images" / f"{index:06d}.png"), image)
        write_tum(root / name / "poses.txt", Trajectory.from_matrices(np.arange(len(poses)) * 0.5 + 0.5, poses))
    return root


def test_commands_build_a_map_and_localize(tiny_model, rendered_flight, tmp_path) -> None:
    root = rendered_flight
    built = runtime("map-build", "--model", tiny_model, "--images", root / "learning/images",
                    "--poses", root / "learning/poses.txt", "--lsr", "0.25", "--out", tmp_path / "map")  # fmt: skip
    assert built.returncode == 0, built.stderr
    description = json.loads((tmp_path / "map" / "map.json").read_text())
    assert description["count"] == (len(list((root / "learning/images").iterdir())) + 1) // 2  # every second frame
    out = tmp_path / "run"
    result = runtime("localize", "--model", tiny_model, "--camera", root / "camera.yaml", "--map", tmp_path / "map",
                     "--images", root / "localization/images", "--altitude-m", "5.5",
                     "--truth", root / "localization/poses.txt", "--correction", "graph", "--search-radius", "1",
                     "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["map_learning_images"] == str((root / "learning/images").resolve())
    assert summary["flight_images"] == str((root / "localization/images").resolve())
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["corrected"]["avg_drift_cm"] < metrics["vo"]["avg_drift_cm"] / 3
    frames = len(list((root / "localization/images").iterdir()))
    assert len(read_trajectory(out / "vo.tum")) == len(read_trajectory(out / "corrected.tum")) == frames
    with open(out / "loops.csv") as handle:
        loops = list(csv.DictReader(handle))
    assert frames - 3 <= len(loops) <= frames - 1 and sum(int(row["accepted"]) for row in loops) >= 0.8 * len(loops)
    assert int(loops[0]["inliers"]) >= 30
    with open(out / "odometry.csv") as handle:
        assert len(list(csv.DictReader(handle))) == frames
    assert cv2.imread(str(out / "trajectory.png")).shape == (900, 900, 3)


def test_command_errors(tiny_model, rendered_flight, tmp_path) -> None:
    root = rendered_flight
    short_poses = tmp_path / "short.txt"
    write_tum(short_poses, Trajectory.from_matrices([0.0, 1.0], np.stack([np.eye(4)] * 2)))
    mismatch = runtime("map-build", "--model", tiny_model, "--images", root / "learning/images", "--poses", short_poses,
                       "--out", tmp_path / "map")  # fmt: skip
    assert mismatch.returncode == 2
    assert "short.txt has 2 poses" in mismatch.stderr and "images" in mismatch.stderr
    assert len(mismatch.stderr.strip().splitlines()) == 1
    no_map = runtime("localize", "--model", tiny_model, "--camera", root / "camera.yaml", "--map", tmp_path / "absent",
                     "--images", root / "localization/images", "--altitude-m", "5", "--out", tmp_path / "run")  # fmt: skip
    assert no_map.returncode == 2 and "absent: map folder not found" in no_map.stderr
    built = runtime("map-build", "--model", tiny_model, "--images", root / "learning/images",
                    "--poses", root / "learning/poses.txt", "--lsr", "0.5", "--out", tmp_path / "map", "--quiet")  # fmt: skip
    assert built.returncode == 0, built.stderr
    no_images = runtime("localize", "--model", tiny_model, "--camera", root / "camera.yaml", "--map", tmp_path / "map",
                        "--images", tmp_path / "nothing", "--altitude-m", "5", "--out", tmp_path / "run")  # fmt: skip
    assert no_images.returncode == 2 and "nothing: image folder not found" in no_images.stderr
    wrong_truth = runtime("localize", "--model", tiny_model, "--camera", root / "camera.yaml", "--map", tmp_path / "map",
                          "--images", root / "localization/images", "--altitude-m", "5", "--truth", short_poses,
                          "--out", tmp_path / "run")  # fmt: skip
    assert wrong_truth.returncode == 2 and "short.txt has 2 poses" in wrong_truth.stderr
    other_model = tmp_path / "other.onnx"
    other_model.write_bytes(tiny_model.read_bytes() + b"")
    (tmp_path / "map" / "map.json").write_text(
        (tmp_path / "map" / "map.json").read_text().replace('"model_sha256": "', '"model_sha256": "0')
    )
    another = runtime("localize", "--model", tiny_model, "--camera", root / "camera.yaml", "--map", tmp_path / "map",
                      "--images", root / "localization/images", "--altitude-m", "5", "--out", tmp_path / "run")  # fmt: skip
    assert another.returncode == 2 and "another model" in another.stderr


@pytest.mark.slow
def test_synthetic_loop_flight_end_to_end(tiny_model, tmp_path) -> None:
    """vloc-data's loop flight (small, 320x240): both corrections reduce the VO's drift."""
    flight = tmp_path / "flight"
    generated = subprocess.run([sys.executable, "-m", "vloc_train.cli.data", "generate", "flight", "--size", "small",
                                "--out", str(flight)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert generated.returncode == 0, generated.stderr
    loop = flight / "loop"
    built = runtime("map-build", "--model", tiny_model, "--images", loop / "learning/images",
                    "--poses", loop / "learning/poses.txt", "--lsr", "0.125", "--out", tmp_path / "map", "--quiet")  # fmt: skip
    assert built.returncode == 0, built.stderr
    drifts = {}
    for correction in ("reset", "graph"):
        out = tmp_path / correction
        result = runtime("localize", "--model", tiny_model, "--camera", flight / "camera.yaml", "--map", tmp_path / "map",
                         "--images", loop / "localization/images", "--altitude-m", "5",
                         "--truth", loop / "localization/poses.txt", "--correction", correction, "--out", out,
                         "--quiet")  # fmt: skip
        assert result.returncode == 0, result.stderr
        drifts[correction] = json.loads((out / "metrics.json").read_text())
    for correction, metrics in drifts.items():
        assert metrics["corrected"]["avg_drift_cm"] < metrics["vo"]["avg_drift_cm"], correction
        assert metrics["corrected"]["avg_drift_cm"] < 17.0, correction  # half the paper's Siamese YOLOv5 loop figure
