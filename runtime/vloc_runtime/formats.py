"""File formats shared by the training side and the runtime.

Camera intrinsics (OpenCV FileStorage YAML), trajectories (TUM, KITTI) and marker
maps (``id,x,y,z,size_m,yaw_deg`` CSV). Every reader reports bad input as a
:class:`FormatError` naming the file, the line (where there is one) and the field.

World frame: x east, y north, z up, metres. The ground is the plane z = 0.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from vloc_runtime.geometry import quaternion_to_rotation, rotation_to_quaternion


class FormatError(ValueError):
    """A file does not follow its format. The message names file, line and field."""

    def __init__(self, path: str | os.PathLike, message: str, line: int | None = None):
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.line = line


def _chmod_like_open(fd: int) -> None:
    """mkstemp creates 0600 files; give the final file the mode a plain open() would (0666 & ~umask)."""
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.fchmod(fd, 0o666 & ~umask)
    except (AttributeError, OSError):  # no fchmod on Windows: keep mkstemp's mode
        pass


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary handle whose content replaces ``path`` only when the block ends without error.

    The temporary file lives beside the target (so the final ``os.replace`` never becomes a
    cross-device copy) and is fsynced first: readers see either the old file or the whole new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        _chmod_like_open(fd)
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` so that readers see either the old file or the whole new one."""
    with atomic_open(path) as handle:
        handle.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3)."""

    camera_matrix: np.ndarray
    distortion_coefficients: np.ndarray
    image_width: int
    image_height: int

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @classmethod
    def from_intrinsics(
        cls,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        distortion: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0),
    ) -> CameraModel:
        matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)
        return cls(matrix, np.asarray(distortion, dtype=np.float64).reshape(-1), int(width), int(height))


_CAMERA_FIELDS = ("camera_matrix", "distortion_coefficients", "image_width", "image_height")


def _yaml_field_line(path: Path, field: str) -> int | None:
    try:
        for number, text in enumerate(path.read_text(errors="replace").splitlines(), start=1):
            if text.lstrip().startswith(f"{field}:"):
                return number
    except OSError:
        return None
    return None


def read_camera_yaml(path: str | os.PathLike) -> CameraModel:
    """Read an OpenCV FileStorage camera file, refusing anything incomplete or inconsistent."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "camera file not found")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as error:
        raise FormatError(path, f"not an OpenCV FileStorage YAML file ({error.msg.strip()})") from None
    try:
        if not storage.isOpened():
            raise FormatError(path, "not an OpenCV FileStorage YAML file")
        missing = [name for name in _CAMERA_FIELDS if storage.getNode(name).empty()]
        if missing:
            raise FormatError(path, f"missing field(s) {', '.join(missing)}; expected {', '.join(_CAMERA_FIELDS)}")
        matrix = storage.getNode("camera_matrix").mat()
        distortion = storage.getNode("distortion_coefficients").mat()
        width = storage.getNode("image_width").real()
        height = storage.getNode("image_height").real()
    finally:
        storage.release()

    def fail(field: str, message: str) -> FormatError:
        return FormatError(path, f"field {field}: {message}", _yaml_field_line(path, field))

    if matrix is None or matrix.shape != (3, 3):
        raise fail("camera_matrix", "expected a 3x3 !!opencv-matrix")
    matrix = matrix.astype(np.float64)
    if not np.all(np.isfinite(matrix)) or matrix[0, 0] <= 0 or matrix[1, 1] <= 0:
        raise fail("camera_matrix", "fx and fy must be positive finite numbers")
    if abs(matrix[2, 2] - 1.0) > 1e-9 or np.any(matrix[1:, 0] != 0) or matrix[2, 1] != 0:
        raise fail("camera_matrix", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    if distortion is None or distortion.size not in (4, 5, 8, 12, 14):
        raise fail("distortion_coefficients", "expected 4, 5, 8, 12 or 14 OpenCV coefficients (k1 k2 p1 p2 [k3 ...])")
    distortion = distortion.astype(np.float64).reshape(-1)
    if not np.all(np.isfinite(distortion)):
        raise fail("distortion_coefficients", "coefficients must be finite")
    if width < 1 or height < 1 or width != int(width) or height != int(height):
        raise fail("image_width" if width < 1 or width != int(width) else "image_height", "expected a positive integer")
    return CameraModel(matrix, distortion, int(width), int(height))


def write_camera_yaml(path: str | os.PathLike, camera: CameraModel, **extra: float | str) -> None:
    """Write ``camera`` as OpenCV FileStorage YAML (atomically). ``extra`` adds scalar fields such as rms."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".yaml", dir=path.parent)
    os.close(fd)
    try:
        storage = cv2.FileStorage(tmp, cv2.FILE_STORAGE_WRITE)
        storage.write("image_width", int(camera.image_width))
        storage.write("image_height", int(camera.image_height))
        storage.write("camera_matrix", np.asarray(camera.camera_matrix, dtype=np.float64))
        storage.write("distortion_coefficients", np.asarray(camera.distortion_coefficients, dtype=np.float64).reshape(1, -1))
        for key, value in extra.items():
            storage.write(key, value)
        storage.release()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


@dataclass(frozen=True)
class Trajectory:
    """Camera-to-world poses: ``positions`` (N, 3) metres, ``quaternions`` (N, 4) as x, y, z, w."""

    timestamps: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamps)

    def rotations(self) -> np.ndarray:
        """(N, 3, 3) camera-to-world rotation matrices."""
        return np.stack([quaternion_to_rotation(q) for q in self.quaternions]) if len(self) else np.zeros((0, 3, 3))

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world homogeneous transforms."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = self.rotations()
        out[:, :3, 3] = self.positions
        return out

    @classmethod
    def from_matrices(cls, timestamps: Iterable[float], matrices: np.ndarray) -> Trajectory:
        matrices = np.asarray(matrices, dtype=np.float64)
        quaternions = np.array([rotation_to_quaternion(m[:3, :3]) for m in matrices]).reshape(-1, 4)
        return cls(np.asarray(list(timestamps), dtype=np.float64), matrices[:, :3, 3].copy(), quaternions)


def _parse_numbers(path: Path, line_number: int, text: str, expected: int, what: str) -> list[float]:
    fields = text.replace(",", " ").split()
    if len(fields) != expected:
        raise FormatError(path, f"expected {expected} numbers ({what}), found {len(fields)}", line_number)
    try:
        values = [float(field) for field in fields]
    except ValueError:
        raise FormatError(path, f"non-numeric value in {text.strip()!r}; expected {what}", line_number) from None
    if not all(math.isfinite(value) for value in values):
        raise FormatError(path, "values must be finite", line_number)
    return values


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM trajectory (``timestamp tx ty tz qx qy qz qw``; ``#`` comments allowed)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "trajectory file not found")
    rows = []
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        values = _parse_numbers(path, number, text, 8, "timestamp tx ty tz qx qy qz qw")
        norm = math.sqrt(sum(v * v for v in values[4:]))
        if abs(norm - 1.0) > 1e-3:
            raise FormatError(path, f"quaternion norm is {norm:.6f}; expected a unit quaternion qx qy qz qw", number)
        rows.append(values)
    if not rows:
        raise FormatError(path, "no poses found")
    data = np.asarray(rows, dtype=np.float64)
    quaternions = data[:, 4:] / np.linalg.norm(data[:, 4:], axis=1, keepdims=True)
    return Trajectory(data[:, 0], data[:, 1:4], quaternions)


def format_tum(trajectory: Trajectory) -> str:
    lines = [
        " ".join(f"{value:.9g}" for value in (t, *p, *q))
        for t, p, q in zip(trajectory.timestamps, trajectory.positions, trajectory.quaternions)
    ]
    return "\n".join(lines) + ("\n" if lines else "")


def write_tum(path: str | os.PathLike, trajectory: Trajectory) -> None:
    atomic_write_text(path, format_tum(trajectory))


def read_kitti(path: str | os.PathLike) -> Trajectory:
    """Read a KITTI pose file (12 numbers a line, row-major 3x4); timestamps are line indices."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "trajectory file not found")
    matrices = []
    for number, text in enumerate(path.read_text().splitlines(), start=1):
        if not text.strip():
            continue
        values = _parse_numbers(path, number, text, 12, "a row-major 3x4 pose")
        matrix = np.eye(4)
        matrix[:3, :] = np.asarray(values).reshape(3, 4)
        matrices.append(matrix)
    if not matrices:
        raise FormatError(path, "no poses found")
    return Trajectory.from_matrices(range(len(matrices)), np.stack(matrices))


def write_kitti(path: str | os.PathLike, trajectory: Trajectory) -> None:
    lines = [" ".join(f"{v:.9g}" for v in m[:3, :].reshape(-1)) for m in trajectory.matrices()]
    atomic_write_text(path, "\n".join(lines) + "\n")


TRAJECTORY_FORMATS = ("tum", "kitti")


def trajectory_format(path: str | os.PathLike) -> str:
    """``"kitti"`` when the first pose line has 12 values, else ``"tum"`` (its reader checks the 8)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "trajectory file not found")
    for text in path.read_text().splitlines():
        if text.strip() and not text.lstrip().startswith("#"):
            return "kitti" if len(text.replace(",", " ").split()) == 12 else "tum"
    raise FormatError(path, "no poses found")


def read_trajectory(path: str | os.PathLike) -> Trajectory:
    """Read TUM or KITTI, telling them apart by the number of values on the first pose line."""
    return read_kitti(path) if trajectory_format(path) == "kitti" else read_tum(path)


MARKER_COLUMNS = ("id", "x", "y", "z", "size_m", "yaw_deg")


@dataclass(frozen=True)
class Marker:
    """A flat square marker centred at (x, y, z), rotated by ``yaw_deg`` about the vertical (world z).

    Corner order (the order of the label keypoints too): in the marker's own frame, whose
    +x axis is world east rotated by yaw and whose +y axis points 90 degrees further
    counter-clockwise, the corners are top-left (-s/2, +s/2), top-right (+s/2, +s/2),
    bottom-right (+s/2, -s/2) and bottom-left (-s/2, -s/2): clockwise when seen from above,
    as OpenCV's ArUco corners are. The centre follows as the fifth keypoint.
    """

    id: int
    x: float
    y: float
    z: float
    size_m: float
    yaw_deg: float

    @property
    def center(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z], dtype=np.float64)

    def corners_world(self) -> np.ndarray:
        """(4, 3) world coordinates of the corners in the documented order."""
        half = self.size_m / 2.0
        local = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
        yaw = math.radians(self.yaw_deg)
        rotation = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        planar = local @ rotation.T
        return np.column_stack([planar[:, 0] + self.x, planar[:, 1] + self.y, np.full(4, self.z)])

    def keypoints_world(self) -> np.ndarray:
        """(5, 3): the four corners, then the centre."""
        return np.vstack([self.corners_world(), self.center])


def read_csv_rows(path: str | os.PathLike, columns: Sequence[str], what: str) -> list[tuple[int, dict[str, str]]]:
    """(line number, row) of a headed CSV that must exist (``what``: what the file is, for the error)
    and name every one of ``columns``."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, f"{what} not found")
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise FormatError(path, f"missing column(s) {', '.join(missing)}", 1)
        return list(enumerate(reader, start=2))


def read_markers_csv(path: str | os.PathLike) -> dict[int, Marker]:
    """Read a marker map; refuses missing columns, bad numbers, non-positive sizes and duplicate ids."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "markers file not found")
    markers: dict[int, Marker] = {}
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        header = [name.strip() for name in (reader.fieldnames or [])]
        missing = [name for name in MARKER_COLUMNS if name not in header]
        if missing:
            raise FormatError(path, f"missing column(s) {', '.join(missing)}; expected header {','.join(MARKER_COLUMNS)}", 1)
        for row in reader:
            line = reader.line_num
            row = {key.strip(): (value or "").strip() for key, value in row.items() if key is not None}
            values = {}
            for name in MARKER_COLUMNS:
                try:
                    values[name] = float(row[name])
                except ValueError:
                    raise FormatError(path, f"field {name}: {row[name]!r} is not a number", line) from None
                if not math.isfinite(values[name]):
                    raise FormatError(path, f"field {name}: value must be finite", line)
            if values["id"] != int(values["id"]) or values["id"] < 0:
                raise FormatError(path, f"field id: {row['id']!r} is not a non-negative integer", line)
            if values["size_m"] <= 0:
                raise FormatError(path, f"field size_m: {row['size_m']} must be positive", line)
            marker_id = int(values["id"])
            if marker_id in markers:
                raise FormatError(path, f"field id: duplicate marker id {marker_id}", line)
            markers[marker_id] = Marker(marker_id, values["x"], values["y"], values["z"], values["size_m"], values["yaw_deg"])
    if not markers:
        raise FormatError(path, "no markers found")
    return markers


def write_markers_csv(path: str | os.PathLike, markers: Iterable[Marker]) -> None:
    lines = [",".join(MARKER_COLUMNS)]
    for m in sorted(markers, key=lambda marker: marker.id):
        lines.append(f"{m.id},{m.x:.6f},{m.y:.6f},{m.z:.6f},{m.size_m:.6f},{m.yaw_deg:.6f}")
    atomic_write_text(path, "\n".join(lines) + "\n")
