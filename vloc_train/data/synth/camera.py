"""The synthetic camera: intrinsics with OpenCV distortion, gimbal poses and cached pixel rays.

Camera frame is OpenCV's (x right, y down, z forward). A pose is camera-to-world. ``yaw``
is the heading the top of the image points to, counter-clockwise from east (world +x);
``tilt`` is the angle of the optical axis below the horizon (90 = nadir, 45 = oblique);
``roll`` turns the image about the optical axis.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from vloc_runtime.formats import CameraModel

# Mild barrel distortion, like a small drone camera after calibration.
DEFAULT_DISTORTION: tuple[float, float, float, float, float] = (-0.12, 0.035, 0.0006, -0.0004, -0.004)


def default_camera(
    width: int = 640,
    height: int = 480,
    horizontal_fov_deg: float = 66.0,
    distortion: tuple[float, ...] = DEFAULT_DISTORTION,
) -> CameraModel:
    """A pinhole camera with square pixels, principal point slightly off centre and OpenCV distortion."""
    focal = (width / 2.0) / math.tan(math.radians(horizontal_fov_deg) / 2.0)
    return CameraModel.from_intrinsics(
        fx=focal,
        fy=focal,
        cx=width / 2.0 - 0.5 + width * 0.004,
        cy=height / 2.0 - 0.5 - height * 0.003,
        width=width,
        height=height,
        distortion=distortion,
    )


def gimbal_rotation(yaw_deg: float, tilt_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation (columns: camera x, y, z axes in the world) for a gimbal pose."""
    yaw, tilt, roll = (math.radians(v) for v in (yaw_deg, tilt_deg, roll_deg))
    heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    forward = math.cos(tilt) * heading + math.sin(tilt) * np.array([0.0, 0.0, -1.0])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(forward, right)
    base = np.column_stack([right, down, forward])
    c, s = math.cos(roll), math.sin(roll)
    about_optical_axis = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return base @ about_optical_axis


def camera_pose(position: np.ndarray | tuple[float, float, float], yaw_deg: float, tilt_deg: float,
                roll_deg: float = 0.0) -> np.ndarray:
    """4x4 camera-to-world pose at ``position`` (metres) with the given gimbal angles."""
    pose = np.eye(4)
    pose[:3, :3] = gimbal_rotation(yaw_deg, tilt_deg, roll_deg)
    pose[:3, 3] = np.asarray(position, dtype=np.float64)
    return pose


def distort_normalised(camera: CameraModel, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion model (k1 k2 p1 p2 [k3]) on normalised image coordinates."""
    k1, k2, p1, p2, k3 = _coefficients(camera)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _coefficients(camera: CameraModel) -> tuple[float, float, float, float, float]:
    coefficients = np.asarray(camera.distortion_coefficients, dtype=np.float64).reshape(-1)
    if coefficients.size not in (4, 5) and np.any(coefficients[5:] != 0):
        raise ValueError("the synthetic renderer supports the 5-coefficient model (k1 k2 p1 p2 k3) only")
    padded = np.zeros(5)
    padded[: min(5, coefficients.size)] = coefficients[:5]
    return tuple(float(v) for v in padded)  # type: ignore[return-value]


def _camera_key(camera: CameraModel) -> tuple:
    return (camera.image_width, camera.image_height, camera.camera_matrix.tobytes(),
            np.asarray(camera.distortion_coefficients, dtype=np.float64).tobytes())


@lru_cache(maxsize=8)
def _rays_for_key(key: tuple) -> np.ndarray:
    width, height, matrix_bytes, distortion_bytes = key
    matrix = np.frombuffer(matrix_bytes, dtype=np.float64).reshape(3, 3)
    camera = CameraModel(matrix, np.frombuffer(distortion_bytes, dtype=np.float64), width, height)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    # Pixel -> distorted normalised coordinates (skew included), then invert the distortion.
    yd = (v - camera.cy) / camera.fy
    xd = (u - camera.cx - matrix[0, 1] * yd) / camera.fx
    x, y = xd.copy(), yd.copy()
    # Fixed-point iteration converges for calibrated lenses; Newton-like refinement would only
    # matter for fisheyes, which this camera model does not describe anyway.
    for _ in range(60):
        k1, k2, p1, p2, k3 = _coefficients(camera)
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        delta_x = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        delta_y = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - delta_x) / radial
        y = (yd - delta_y) / radial
    check_x, check_y = distort_normalised(camera, x, y)
    residual_px = float(np.max(np.hypot((check_x - xd) * camera.fx, (check_y - yd) * camera.fy)))
    if residual_px > 1e-3:
        raise ValueError(f"distortion too strong to invert exactly (residual {residual_px:.3g} px)")
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays.setflags(write=False)
    return rays


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """(H, W, 3) camera-frame ray directions (x, y, 1) through every pixel centre, distortion undone.

    Cached per camera: the costly undistortion runs once, every render reuses it.
    """
    return _rays_for_key(_camera_key(camera))


def max_ray_radius(camera: CameraModel) -> float:
    """Largest normalised radius sqrt(x^2 + y^2) of any pixel's ray.

    Beyond it (times a margin) the polynomial distortion model is not valid and
    ``cv2.projectPoints`` can fold far-off points back into the image, so callers treat such
    points as outside the view.
    """
    return _max_radius_for_key(_camera_key(camera))


@lru_cache(maxsize=8)
def _max_radius_for_key(key: tuple) -> float:
    rays = _rays_for_key(key)
    return float(np.sqrt((rays[..., 0] ** 2 + rays[..., 1] ** 2).max()))
