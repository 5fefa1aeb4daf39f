"""Semantic mapping (vloc_runtime.semantic_map): back-projection against OpenCV, voxel fusion, exclusions, input checks."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, FormatError, Trajectory
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec
from vloc_runtime.semantic_map import (
    FrameReader,
    MapClasses,
    SemanticMapper,
    VoxelFusion,
    back_project,
    back_project_image,
    fuse_frames,
    pair_frames,
    pixel_rays,
    read_depth,
    read_labels,
    top_view,
    voxel_indices,
)

DISTORTION = (-0.12, 0.035, 0.0006, -0.0004, -0.004)
NAMES = ["sky", "road", "grass", "building", "person", "animal"]


def _camera(width: int = 160, height: int = 120) -> CameraModel:
    focal = width / (2 * np.tan(np.radians(33)))
    return CameraModel.from_intrinsics(focal, focal * 1.01, width / 2 + 0.7, height / 2 - 0.4, width, height, DISTORTION)


def _pose(position, yaw_deg: float, tilt_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world: camera z (optical axis) tilted ``tilt_deg`` below the horizon, heading ``yaw_deg``."""
    yaw, tilt, roll = np.radians([yaw_deg, tilt_deg, roll_deg])
    forward = np.array([np.cos(tilt) * np.cos(yaw), np.cos(tilt) * np.sin(yaw), -np.sin(tilt)])
    up_hint = np.array([np.cos(yaw), np.sin(yaw), 0.0]) if tilt_deg > 89 else np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up_hint) if tilt_deg <= 89 else np.cross(forward, np.array([np.cos(yaw), np.sin(yaw), 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.column_stack([right, down, forward])
    roll_matrix = cv2.Rodrigues(np.array([0.0, 0.0, roll]))[0]
    pose = np.eye(4)
    pose[:3, :3] = rotation @ roll_matrix
    pose[:3, 3] = position
    return pose


POSES = [_pose((3.0, -2.0, 12.0), 30.0, 90.0), _pose((1.0, 4.0, 8.0), -120.0, 60.0, 4.0), _pose((-5.0, 0.5, 6.0), 200.0, 45.0)]


@pytest.mark.parametrize("pose", POSES, ids=["nadir", "tilt60", "tilt45"])
def test_world_points_survive_projection_and_back_projection(pose: np.ndarray) -> None:
    """World points -> cv2.projectPoints (with distortion) -> pixels + their depths -> back_project returns them."""
    camera = _camera()
    rng = np.random.default_rng(0)
    pixels_seed = rng.uniform([2, 2], [camera.image_width - 3, camera.image_height - 3], (400, 2))
    depths = rng.uniform(2.0, 60.0, 400)
    # world points seen inside the image, built from OpenCV's own undistortion (independent of the code under test)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    if hasattr(cv2, "undistortPointsIter"):
        normalised = cv2.undistortPointsIter(pixels_seed.reshape(-1, 1, 2), camera.camera_matrix,
                                             camera.distortion_coefficients, None, None, criteria)
    else:
        normalised = cv2.undistortPoints(pixels_seed.reshape(-1, 1, 2), camera.camera_matrix, camera.distortion_coefficients,
                                         criteria=criteria)
    normalised = normalised.reshape(-1, 2)
    camera_points = np.column_stack([normalised * depths[:, None], depths])
    world = camera_points @ pose[:3, :3].T + pose[:3, 3]
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    pixels, _ = cv2.projectPoints(world, rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    depth_along_axis = (world - pose[:3, 3]) @ pose[:3, 2]
    recovered = back_project(camera, pixels.reshape(-1, 2), depth_along_axis, pose)
    assert np.abs(recovered - world).max() < 1e-4


@pytest.mark.parametrize("pose", POSES, ids=["nadir", "tilt60", "tilt45"])
def test_depth_image_back_projects_onto_its_own_pixels(pose: np.ndarray) -> None:
    """Every pixel of a synthetic depth image, back-projected, re-projects (OpenCV) onto its pixel centre at its depth."""
    camera = _camera()
    depth = np.random.default_rng(1).uniform(1.0, 50.0, (camera.image_height, camera.image_width))
    world = back_project_image(camera, depth, pose).reshape(-1, 3)
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    pixels, _ = cv2.projectPoints(world, rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    u, v = np.meshgrid(np.arange(camera.image_width), np.arange(camera.image_height))
    pixel_error = np.hypot(pixels[:, 0, 0] - u.ravel(), pixels[:, 0, 1] - v.ravel())
    # a pixel error e at depth Z is a point e Z / f off its ray; 1e-4 m is the bound asked for
    metres = pixel_error * depth.ravel() / min(camera.fx, camera.fy)
    assert metres.max() < 1e-4
    np.testing.assert_allclose((world - pose[:3, 3]) @ pose[:3, 2], depth.ravel(), atol=1e-9)


def test_rendered_ground_depth_back_projects_onto_the_ground() -> None:
    """The synthetic renderer (an independent ray caster) and the mapper agree on where every ground pixel is."""
    pytest.importorskip("vloc_train")
    from vloc_train.data.synth.camera import camera_pose, default_camera
    from vloc_train.data.synth.render import render
    from vloc_train.data.synth.world import WorldConfig, build_world

    world = build_world(WorldConfig(seed=1, extent_m=30.0))
    camera = default_camera(160, 120)
    pose = camera_pose((15.0, 12.0, 7.0), yaw_deg=35.0, tilt_deg=55.0)
    view = render(world, camera, pose)
    points = back_project_image(camera, view.depth.astype(np.float64), pose)
    hit = view.hit
    assert hit.sum() > 1000
    assert np.abs(points[hit][:, 2]).max() < 1e-4
    assert np.abs(points[hit][:, 0] - view.ground_x[hit]).max() < 1e-4
    assert np.abs(points[hit][:, 1] - view.ground_y[hit]).max() < 1e-4


def test_pixel_rays_match_pointwise_undistortion() -> None:
    camera = _camera(64, 48)
    rays = pixel_rays(camera)
    assert rays.shape == (48, 64, 3) and not rays.flags.writeable
    corner = back_project(camera, np.array([[63.0, 47.0]]), np.array([1.0]))
    np.testing.assert_allclose(rays[47, 63], corner[0], atol=1e-12)


# ---------------------------------------------------------------- fusion


def _reference_fusion(points: np.ndarray, colours: np.ndarray, labels: np.ndarray, voxel: float, classes: int) -> dict:
    table: dict[tuple, list] = {}
    for point, colour, label in zip(points, colours, labels):
        key = tuple(int(v) for v in np.floor(point / voxel + 0.5))
        entry = table.setdefault(key, [0, np.zeros(3), np.zeros(3), np.zeros(classes, int)])
        entry[0] += 1
        entry[1] += point
        entry[2] += colour
        entry[3][label] += 1
    return table


def test_voxel_fusion_matches_a_dictionary_reference_across_batches_and_growth() -> None:
    rng = np.random.default_rng(2)
    fusion = VoxelFusion(0.5, 4, initial_capacity=4)  # forces many reallocations
    all_points, all_colours, all_labels = [], [], []
    for _ in range(5):
        points = rng.uniform(-3, 3, (300, 3))
        colours = rng.integers(0, 256, (300, 3)).astype(np.uint8)
        labels = rng.integers(0, 4, 300)
        fusion.integrate(points, colours, labels)
        all_points.append(points)
        all_colours.append(colours)
        all_labels.append(labels)
    fused = fusion.result()
    reference = _reference_fusion(np.concatenate(all_points), np.concatenate(all_colours), np.concatenate(all_labels), 0.5, 4)
    assert len(fused) == len(reference)
    for index, key in enumerate(map(tuple, fused.indices)):
        count, point_sum, colour_sum, histogram = reference[key]
        assert fused.observations[index] == count
        np.testing.assert_allclose(fused.centroids[index], point_sum / count, atol=1e-12)
        np.testing.assert_array_equal(fused.colours[index], np.rint(colour_sum / count).astype(np.uint8))
        np.testing.assert_array_equal(fused.histograms[index], histogram)
        assert fused.labels[index] == int(np.argmax(histogram))


def test_majority_vote_ties_go_to_the_lower_class_id() -> None:
    fusion = VoxelFusion(1.0, 3)
    point = np.array([[0.1, 0.1, 0.1]] * 4)
    fusion.integrate(point, np.zeros((4, 3), np.uint8), np.array([2, 2, 1, 1]))
    assert fusion.result().labels.tolist() == [1]
    fusion.integrate(point[:1], np.zeros((1, 3), np.uint8), np.array([2]))
    assert fusion.result().labels.tolist() == [2]


def test_voxel_centres_sit_on_multiples_of_the_voxel_size() -> None:
    # the ground z = 0 (and +-1 micrometre of rounding) stays in one voxel layer
    indices = voxel_indices(np.array([[0.0, 0.0, -1e-6], [0.0, 0.0, 1e-6], [0.049, -0.049, 0.0], [0.051, 0.0, 0.0]]), 0.1)
    assert indices[:, 2].tolist() == [0, 0, 0, 0]
    assert indices[:, 0].tolist() == [0, 0, 0, 1]
    with pytest.raises(InputError, match="do not fit"):
        voxel_indices(np.array([[1e9, 0.0, 0.0]]), 0.1)


def _scene(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A nadir frame 5 m over the ground: depth 5 m everywhere, labels in stripes (boundaries inside voxels)."""
    height, width = camera.image_height, camera.image_width
    labels = np.full((height, width), 1, np.uint8)
    labels[:, width // 3: 2 * width // 3] = 2
    labels[::7, ::5] = 3
    image = np.random.default_rng(3).integers(0, 256, (height, width, 3)).astype(np.uint8)
    depth = np.full((height, width), 5.0, np.float32)
    pose = _pose((2.0, 3.0, 5.0), 10.0, 90.0)
    return image, labels, depth, pose


def test_fusing_the_same_frame_twice_changes_no_label() -> None:
    camera = _camera(96, 72)
    classes = MapClasses.create(NAMES)
    image, labels, depth, pose = _scene(camera)
    once = SemanticMapper(camera, classes, voxel_size=0.1)
    once.integrate(image, labels, depth, pose)
    twice = SemanticMapper(camera, classes, voxel_size=0.1)
    twice.integrate(image, labels, depth, pose)
    twice.integrate(image, labels, depth, pose)
    first, second = once.result(), twice.result()
    assert len(first) > 100 and len(np.unique(first.labels)) == 3
    # mixed voxels exist, so the vote is actually exercised
    assert ((first.histograms > 0).sum(axis=1) > 1).any()
    np.testing.assert_array_equal(first.keys, second.keys)
    np.testing.assert_array_equal(first.labels, second.labels)
    np.testing.assert_array_equal(first.colours, second.colours)
    np.testing.assert_allclose(first.centroids, second.centroids, atol=1e-9)
    np.testing.assert_array_equal(second.observations, 2 * first.observations)
    np.testing.assert_allclose(first.centroids[:, 2], 0.0, atol=1e-5)


def test_excluded_pixels_never_enter_the_map() -> None:
    """Sky and dynamic pixels with a valid depth, invalid and far depth: none reaches a voxel."""
    camera = _camera(96, 72)
    classes = MapClasses.create(NAMES)
    assert {classes.names[i] for i in classes.excluded} == {"sky", "person", "animal"}
    image, labels, depth, pose = _scene(camera)
    labels[:10] = 0  # sky rows, at a (bogus) depth of 30 m as a stereo matcher might report
    depth[:10] = 30.0
    labels[20:30, 10:30] = 4  # person
    labels[40:50, 10:30] = 5  # animal
    depth[20:30, 10:30] = depth[40:50, 10:30] = 2.0  # standing 3 m above the ground
    depth[60:, :20] = 0.0  # invalid
    depth[60:, 20:40] = 80.0  # beyond --max-depth
    mapper = SemanticMapper(camera, classes, voxel_size=0.1, max_depth_m=40.0)
    stats = mapper.integrate(image, labels, depth, pose)
    fused = mapper.result()
    assert not set(fused.labels.tolist()) & {0, 4, 5}
    assert np.abs(fused.centroids[:, 2]).max() < 1e-5  # nothing off the ground: no sky, people, animals, far points
    assert stats.excluded_by_class == {"sky": 10 * 96, "person": 200, "animal": 200}
    assert stats.invalid_depth == 12 * 20 and stats.far_depth == 12 * 20
    assert stats.fused + 10 * 96 + 400 + 2 * 240 == 96 * 72
    assert fused.observations.sum() == stats.fused


def test_exclusion_is_configurable_and_checked() -> None:
    keep_sky = MapClasses.create(NAMES, exclude=["Person"])
    assert keep_sky.excluded == {4}
    assert MapClasses.create(NAMES, exclude=[]).excluded == frozenset()
    with pytest.raises(InputError, match="unknown class"):
        MapClasses.create(NAMES, exclude=["pedestrian"])


def test_labels_beyond_the_class_list_are_refused() -> None:
    camera = _camera(32, 24)
    mapper = SemanticMapper(camera, MapClasses.create(NAMES))
    image, labels, depth, pose = _scene(camera)
    labels[0, 0] = 9
    with pytest.raises(InputError, match="class id 9"):
        mapper.integrate(image, labels, depth, pose)
    labels[0, 0] = 255  # the ignore label is dropped, not refused
    stats = mapper.integrate(image, labels, depth, pose)
    assert stats.ignored_label == 1


def test_top_view_shows_the_highest_voxel_of_each_cell() -> None:
    fusion = VoxelFusion(1.0, 3)
    fusion.integrate(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [2.0, 0.0, 0.0], [0.0, 3.0, 1.0]]),
                     np.zeros((4, 3), np.uint8), np.array([0, 1, 2, 2]))
    palette = [(255, 0, 0), (0, 255, 0), (0, 0, 255)]
    image = top_view(fusion.result(), palette)
    assert image.shape == (4, 3, 3)
    assert image[3, 0].tolist() == [0, 255, 0]  # (0, 0): the z = 5 voxel (class 1, green; BGR) wins over z = 0
    assert image[3, 2].tolist() == [255, 0, 0]  # (2, 0): class 2 blue, BGR
    assert image[0, 0].tolist() == [255, 0, 0]  # (0, 3): north is up
    assert image[1, 1].tolist() == [255, 255, 255]  # empty cell


# ---------------------------------------------------------------- files


def _write_frames(root: Path, camera: CameraModel, count: int = 3) -> tuple[list[Path], Trajectory]:
    for folder in ("images", "depth", "masks"):
        (root / folder).mkdir(parents=True, exist_ok=True)
    image, labels, depth, _ = _scene(camera)
    poses = []
    for index in range(count):
        name = f"{index:04d}.png"
        cv2.imwrite(str(root / "images" / name), image)
        cv2.imwrite(str(root / "masks" / name), labels)
        cv2.imwrite(str(root / "depth" / name), (depth * 1000).astype(np.uint16))
        poses.append(_pose((2.0 + index, 3.0, 5.0), 10.0, 90.0))
    return sorted((root / "images").glob("*.png")), Trajectory.from_matrices(range(count), np.stack(poses))


def test_workers_do_not_change_the_map(tmp_path: Path) -> None:
    camera = _camera(96, 72)
    images, trajectory = _write_frames(tmp_path, camera, 4)
    classes = MapClasses.create(NAMES)
    frames = pair_frames(images, tmp_path / "depth", trajectory, "poses.txt", tmp_path / "masks")
    results = []
    for workers in (1, 3):
        mapper = SemanticMapper(camera, classes)
        results.append(fuse_frames(mapper, frames, trajectory.matrices(), FrameReader(camera, classes), workers, None))
    np.testing.assert_array_equal(results[0].keys, results[1].keys)
    np.testing.assert_array_equal(results[0].histograms, results[1].histograms)
    np.testing.assert_array_equal(results[0].centroids, results[1].centroids)


def test_inputs_that_disagree_are_refused_with_the_file_named(tmp_path: Path) -> None:
    camera = _camera(96, 72)
    images, trajectory = _write_frames(tmp_path, camera, 3)
    short = Trajectory.from_matrices(range(2), trajectory.matrices()[:2])
    with pytest.raises(InputError, match=r"poses.txt: 2 poses for 3 images.*0002.png"):
        pair_frames(images, tmp_path / "depth", short, "poses.txt")
    (tmp_path / "depth" / "0001.png").unlink()
    with pytest.raises(InputError, match=r"0001.png: no depth image"):
        pair_frames(images, tmp_path / "depth", trajectory, "poses.txt")
    (tmp_path / "masks" / "0002.png").unlink()
    with pytest.raises(InputError, match=r"0002.png: no class-id mask"):
        pair_frames(images[2:], tmp_path / "depth", Trajectory.from_matrices([0], trajectory.matrices()[:1]), "p",
                    tmp_path / "masks")
    eight_bit = tmp_path / "depth8.png"
    cv2.imwrite(str(eight_bit), np.full((72, 96), 5, np.uint8))
    with pytest.raises(FormatError, match=r"depth8.png: depth must be a single-channel uint16"):
        read_depth(eight_bit, (72, 96), 0.001)
    with pytest.raises(InputError, match=r"0000.png: depth is 96x72, its image 100x72"):
        read_depth(tmp_path / "depth" / "0000.png", (72, 100), 0.001)
    bad_mask = tmp_path / "bad_mask.png"
    cv2.imwrite(str(bad_mask), np.full((72, 96), 7, np.uint8))
    with pytest.raises(InputError, match=r"bad_mask.png: class id\(s\) 7 beyond the 6 classes"):
        read_labels(bad_mask, (72, 96), len(NAMES), 255)
    with pytest.raises(InputError, match=r"bad_mask.png: mask is 96x72, its image 96x70"):
        read_labels(bad_mask, (70, 96), len(NAMES), 255)
    with pytest.raises(InputError, match="depth scale"):
        FrameReader(camera, MapClasses.create(NAMES), depth_scale=0.0)


def test_memory_follows_the_voxels_not_the_frames() -> None:
    """Re-observing the same place adds no table rows and no capacity: the map's size is its voxel count."""
    camera = _camera(96, 72)
    mapper = SemanticMapper(camera, MapClasses.create(NAMES), voxel_size=0.1)
    image, labels, depth, pose = _scene(camera)
    mapper.integrate(image, labels, depth, pose)
    voxels, capacity = len(mapper.fusion), len(mapper.fusion._counts)
    for _ in range(20):
        mapper.integrate(image, labels, depth, pose)
    assert (len(mapper.fusion), len(mapper.fusion._counts)) == (voxels, capacity)
    assert mapper.result().observations.sum() == mapper.statistics.fused == 21 * (96 * 72)
