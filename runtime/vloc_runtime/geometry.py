"""Rigid-body helpers in OpenCV's convention: X_cam = R X_world + t, camera centre C = -R^T t."""

from __future__ import annotations

import cv2
import numpy as np


def quaternion_to_rotation(quaternion: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) to a 3x3 rotation matrix."""
    x, y, z, w = np.asarray(quaternion, dtype=np.float64) / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix to a unit quaternion (x, y, z, w) with w >= 0."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array([s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s])
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array([(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array([(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def camera_to_world_to_rvec_tvec(camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A 4x4 camera-to-world pose to OpenCV's world-to-camera (rvec, tvec)."""
    rotation_cw = camera_to_world[:3, :3]
    centre = camera_to_world[:3, 3]
    rotation_wc = rotation_cw.T
    tvec = -rotation_wc @ centre
    rvec, _ = cv2.Rodrigues(rotation_wc)
    return rvec.reshape(3), tvec.reshape(3)


def rvec_tvec_to_camera_to_world(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV's world-to-camera (rvec, tvec) to a 4x4 camera-to-world pose."""
    rotation_wc, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    pose = np.eye(4)
    pose[:3, :3] = rotation_wc.T
    pose[:3, 3] = -rotation_wc.T @ np.asarray(tvec, dtype=np.float64).reshape(3)
    return pose


def undistort_points_iterated(points: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray,
                              new_camera_matrix: np.ndarray | None = None, iterations: int = 20,
                              epsilon: float = 1e-9) -> np.ndarray:
    """Raw pixels (N, 2) -> undistorted points (N, 2), iterated to ``epsilon`` (OpenCV's default stops after 5 steps).

    Normalised coordinates without ``new_camera_matrix``, pixels of that matrix with it.
    """
    points = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 2))
    if len(points) == 0:
        return np.zeros((0, 2), np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, epsilon)
    return cv2.undistortPoints(points, camera_matrix, distortion, R=None, P=new_camera_matrix,
                               criteria=criteria).reshape(-1, 2)
