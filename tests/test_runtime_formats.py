"""Camera YAML, TUM/KITTI and marker-map files: round trips, OpenCV conventions and clear errors."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from vloc_runtime.formats import (
    CameraModel,
    FormatError,
    Marker,
    Trajectory,
    read_camera_yaml,
    read_kitti,
    read_markers_csv,
    read_trajectory,
    read_tum,
    write_camera_yaml,
    write_kitti,
    write_markers_csv,
    write_tum,
)
from vloc_runtime.geometry import (
    camera_to_world_to_rvec_tvec,
    quaternion_to_rotation,
    rotation_to_quaternion,
    rvec_tvec_to_camera_to_world,
)


def test_camera_yaml_round_trip_is_readable_by_opencv(tmp_path):
    camera = CameraModel.from_intrinsics(500.0, 501.0, 320.5, 239.5, 640, 480, (-0.1, 0.02, 0.001, -0.002, 0.003))
    path = tmp_path / "camera.yaml"
    write_camera_yaml(path, camera, rms=0.25)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(storage.getNode("camera_matrix").mat(), camera.camera_matrix)
    assert storage.getNode("rms").real() == pytest.approx(0.25)
    storage.release()
    loaded = read_camera_yaml(path)
    np.testing.assert_allclose(loaded.distortion_coefficients, camera.distortion_coefficients)
    assert (loaded.image_width, loaded.image_height) == (640, 480)


def test_camera_yaml_errors_name_the_field(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n")
    with pytest.raises(FormatError, match="camera_matrix"):
        read_camera_yaml(path)
    camera = CameraModel.from_intrinsics(-5.0, 500.0, 320.0, 240.0, 640, 480)
    write_camera_yaml(path, camera)
    with pytest.raises(FormatError, match=r"camera\.yaml:\d+: field camera_matrix"):
        read_camera_yaml(path)
    with pytest.raises(FormatError, match="not found"):
        read_camera_yaml(tmp_path / "missing.yaml")


def test_quaternions_agree_with_scipy():
    for quaternion in Rotation.random(50, random_state=1).as_quat():
        np.testing.assert_allclose(quaternion_to_rotation(quaternion), Rotation.from_quat(quaternion).as_matrix(), atol=1e-12)
        recovered = rotation_to_quaternion(Rotation.from_quat(quaternion).as_matrix())
        assert min(np.abs(recovered - quaternion).max(), np.abs(recovered + quaternion).max()) < 1e-9


def test_pose_conversion_matches_opencv_projection():
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [170, 5, 30], degrees=True).as_matrix()
    pose[:3, 3] = [3.0, -2.0, 10.0]
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    world_point = np.array([[3.5, -1.0, 0.0]])
    camera_point = np.linalg.inv(pose) @ np.append(world_point[0], 1.0)
    matrix = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    projected, _ = cv2.projectPoints(world_point, rvec, tvec, matrix, None)
    expected = matrix @ camera_point[:3]
    np.testing.assert_allclose(projected.reshape(2), expected[:2] / expected[2], atol=1e-9)
    np.testing.assert_allclose(rvec_tvec_to_camera_to_world(rvec, tvec), pose, atol=1e-12)


def test_tum_and_kitti_round_trip(tmp_path):
    matrices = np.tile(np.eye(4), (3, 1, 1))
    for index, angles in enumerate([(0, 0, 0), (10, 20, 30), (180, 0, 90)]):
        matrices[index, :3, :3] = Rotation.from_euler("xyz", angles, degrees=True).as_matrix()
        matrices[index, :3, 3] = [index, 2 * index, 3.5]
    trajectory = Trajectory.from_matrices([0, 1, 2], matrices)
    write_tum(tmp_path / "poses.txt", trajectory)
    write_kitti(tmp_path / "poses_kitti.txt", trajectory)
    for loaded in (read_tum(tmp_path / "poses.txt"), read_trajectory(tmp_path / "poses_kitti.txt")):
        np.testing.assert_allclose(loaded.matrices(), matrices, atol=1e-7)
    assert len(read_kitti(tmp_path / "poses_kitti.txt")) == 3


def test_tum_errors_name_the_line(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("# comment\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(FormatError, match=r"bad\.txt:3: expected 8 numbers"):
        read_tum(path)
    path.write_text("0 0 0 0 0 0 0 2\n")
    with pytest.raises(FormatError, match=r":1: quaternion norm"):
        read_tum(path)


def test_marker_corners_follow_documented_order(tmp_path):
    marker = Marker(3, 10.0, 5.0, 0.0, 1.0, 90.0)
    corners = marker.corners_world()
    # yaw 90 turns the local top-left (-s/2, +s/2) to (-s/2, -s/2) in world east/north offsets
    np.testing.assert_allclose(corners[0], [10.0 - 0.5, 5.0 - 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(corners.mean(axis=0), marker.center, atol=1e-12)
    edges = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)
    np.testing.assert_allclose(edges, 1.0)
    # clockwise seen from above: negative signed area in a right-handed x-east, y-north plane
    x, y = corners[:, 0], corners[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0
    write_markers_csv(tmp_path / "markers.csv", [marker, Marker(1, 0, 0, 0, 0.3, 0)])
    loaded = read_markers_csv(tmp_path / "markers.csv")
    assert sorted(loaded) == [1, 3]
    assert math.isclose(loaded[3].yaw_deg, 90.0)


@pytest.mark.parametrize(
    ("body", "pattern"),
    [
        ("id,x,y,z,size_m\n0,0,0,0,1\n", "missing column"),
        ("id,x,y,z,size_m,yaw_deg\n0,0,0,0,1,0\n0,1,1,0,1,0\n", r":3: field id: duplicate"),
        ("id,x,y,z,size_m,yaw_deg\n0,0,zero,0,1,0\n", r":2: field y"),
        ("id,x,y,z,size_m,yaw_deg\n0,0,0,0,-1,0\n", r":2: field size_m"),
    ],
)
def test_markers_csv_errors(tmp_path, body, pattern):
    path = tmp_path / "markers.csv"
    path.write_text(body)
    with pytest.raises(FormatError, match=pattern):
        read_markers_csv(path)
