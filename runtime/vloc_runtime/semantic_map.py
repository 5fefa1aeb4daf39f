"""Dense semantic point-cloud mapping (seed 003): segmented images + depth + camera poses -> a voxel map.

Per frame, every pixel with a usable depth is

1. undistorted: its ray (x, y, 1) in the camera frame comes from ``cv2.undistortPoints``
   iterated to convergence (``geometry.undistort_points_iterated``; the default stops after 5 steps),
   computed once per camera for the whole pixel grid;
2. back-projected with its depth Z along the optical axis (REFERENCE.md):
   X = (u' - cx) Z / fx, Y = (v' - cy) Z / fy on the undistorted pixel (u', v'), i.e. Z times the ray;
3. moved into the world by the camera-to-world pose: p_world = R_wc p_cam + t_wc;
4. fused into a voxel grid (``voxel_size`` metres): each voxel keeps the number of points,
   the sum of their coordinates and colours, and a histogram of their class labels.

The map's point for a voxel is the centroid of its points, its colour the mean colour and
its label the **majority vote** of the histogram (ties go to the lower class id); the
histogram is kept, so the vote can be redone or turned into frequencies later.

Excluded before fusion: invalid depth (0), depth beyond ``max_depth_m``, the ignore label
(255 by default) and the excluded classes (sky and the dynamic classes by default): the
paper's Fig. 4 shows what sky points do to a map.

Memory grows with the number of voxels, never with the number of frames: the voxel table is
a sorted int64 key index over append-only accumulator arrays (capacity doubling); a frame's
points are reduced to its distinct voxels with ``np.unique`` + ``np.bincount`` first.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, FormatError, Trajectory
from vloc_runtime.geometry import undistort_points_iterated
from vloc_runtime.pointcloud import SemanticPointCloud
from vloc_runtime.segmentation import default_palette

Item = TypeVar("Item")
Result = TypeVar("Result")

DEFAULT_EXCLUDED = ("sky", "person", "animal")
DEFAULT_VOXEL_SIZE_M = 0.1
DEFAULT_MAX_DEPTH_M = 40.0
DEFAULT_DEPTH_SCALE = 0.001  # metres per depth-PNG unit: millimetres

# Voxel indices are packed into one int64 key, 21 bits per axis (offset so negatives fit).
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1


# ---------------------------------------------------------------- geometry


def undistorted_rays(camera: CameraModel, pixels: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates (OpenCV convention: pixel centres at integers) -> (N, 3) rays (x, y, 1).

    x = (u' - cx) / fx, y = (v' - cy) / fy of the undistorted pixel (u', v'), so a point at depth Z
    along the optical axis is Z times its ray.
    """
    normalised = undistort_points_iterated(pixels, camera.camera_matrix, camera.distortion_coefficients,
                                           iterations=100, epsilon=1e-12)
    return np.column_stack([normalised, np.ones(len(normalised))])


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """(H, W, 3) float64 rays through every pixel centre of ``camera``, cached per camera (read-only)."""
    return _pixel_rays_cached(camera.image_width, camera.image_height, camera.camera_matrix.tobytes(),
                              np.asarray(camera.distortion_coefficients, dtype=np.float64).tobytes())


@lru_cache(maxsize=4)
def _pixel_rays_cached(width: int, height: int, matrix: bytes, distortion: bytes) -> np.ndarray:
    camera = CameraModel(np.frombuffer(matrix).reshape(3, 3), np.frombuffer(distortion), width, height)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = undistorted_rays(camera, np.column_stack([u.ravel(), v.ravel()])).reshape(height, width, 3)
    rays.setflags(write=False)
    return rays


def back_project(camera: CameraModel, pixels: np.ndarray, depth_m: np.ndarray, camera_to_world: np.ndarray | None = None
                 ) -> np.ndarray:
    """World (or, without a pose, camera-frame) points of ``pixels`` (N, 2) at optical-axis depths ``depth_m`` (N,)."""
    depth_m = np.asarray(depth_m, dtype=np.float64).reshape(-1)
    points = undistorted_rays(camera, pixels) * depth_m[:, None]
    return points if camera_to_world is None else transform_points(points, camera_to_world)


def back_project_image(camera: CameraModel, depth_m: np.ndarray, camera_to_world: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) points of every pixel of a depth image (metres along the optical axis); invalid depth gives the origin."""
    rays = pixel_rays(camera)
    if depth_m.shape != rays.shape[:2]:
        raise InputError(f"depth image is {depth_m.shape[1]}x{depth_m.shape[0]}, the camera "
                         f"{camera.image_width}x{camera.image_height}")
    points = rays * np.asarray(depth_m, dtype=np.float64)[..., None]
    if camera_to_world is None:
        return points
    return transform_points(points.reshape(-1, 3), camera_to_world).reshape(points.shape)


def transform_points(points: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
    """p_world = R_wc p_cam + t_wc for (N, 3) points and a 4x4 camera-to-world pose."""
    pose = np.asarray(camera_to_world, dtype=np.float64)
    return points @ pose[:3, :3].T + pose[:3, 3]


# ---------------------------------------------------------------- classes and exclusions


@dataclass(frozen=True)
class MapClasses:
    """The class list a map is built over: names, RGB palette, excluded class ids, the ignore label."""

    names: tuple[str, ...]
    palette: tuple[tuple[int, int, int], ...]
    excluded: frozenset[int] = frozenset()
    ignore_index: int | None = 255

    @classmethod
    def create(cls, names: Sequence[str], palette: Sequence[Sequence[int]] | None = None,
               exclude: Sequence[str] | None = None, ignore_index: int | None = 255) -> MapClasses:
        """``exclude`` None: the default ``sky, person, animal`` where the list has them; otherwise every name
        must be in the list (case-insensitive)."""
        names = tuple(str(name) for name in names)
        if not names:
            raise InputError("the class list is empty")
        if len(names) > 255:
            raise InputError(f"{len(names)} classes; the PLY label is uint8 (at most 255 classes)")
        if palette is None or len(palette) < len(names):
            palette = default_palette(len(names))
        lowered = {name.lower(): index for index, name in enumerate(names)}
        if exclude is None:
            excluded = {lowered[name] for name in DEFAULT_EXCLUDED if name in lowered}
        else:
            unknown = [name for name in exclude if name.strip().lower() not in lowered]
            if unknown:
                raise InputError(f"--exclude names unknown class(es) {', '.join(unknown)}; the classes are {', '.join(names)}")
            excluded = {lowered[name.strip().lower()] for name in exclude}
        colours = tuple(tuple(int(c) for c in colour[:3]) for colour in palette[: len(names)])
        return cls(names, colours, frozenset(excluded), ignore_index)

    @property
    def sky_id(self) -> int | None:
        return next((index for index, name in enumerate(self.names) if name.lower() == "sky"), None)

    def with_excluded(self, excluded: Sequence[int]) -> MapClasses:
        return MapClasses(self.names, self.palette, frozenset(int(i) for i in excluded), self.ignore_index)


# ---------------------------------------------------------------- voxel fusion


def voxel_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) int64 voxel indices round(p / voxel_size): voxel centres lie on the multiples of the voxel size.

    Centred voxels keep surfaces at round coordinates (the ground z = 0, box faces) inside a voxel
    layer instead of on a boundary where the last bit of rounding would split them in two.
    Refuses points outside the packable range (+-2^20 voxels).
    """
    shifted = _shifted_indices(np.asarray(points, dtype=np.float64), voxel_size)
    return shifted - _KEY_OFFSET


def _shifted_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Voxel indices plus the key offset, for (N, 3) points or (3, N) coordinate rows (same layout out)."""
    # floor(p / s + 1/2) + offset through one truncation: the offset keeps the argument positive
    shifted = (points * (1.0 / voxel_size) + (_KEY_OFFSET + 0.5)).astype(np.int64)
    if shifted.size and (shifted.min() <= 0 or shifted.max() > _KEY_MASK):
        limit = (_KEY_OFFSET - 1) * voxel_size
        raise InputError(f"points beyond +-{limit:.0f} m of the world origin do not fit the voxel key at voxel size {voxel_size} m")
    return shifted


def pack_keys(indices: np.ndarray) -> np.ndarray:
    """(N, 3) voxel indices -> (N,) int64 keys, ordered by x, then y, then z index."""
    return _pack_shifted(np.asarray(indices, dtype=np.int64) + _KEY_OFFSET)


def _pack_shifted(shifted: np.ndarray, rows: bool = False) -> np.ndarray:
    x, y, z = shifted if rows else shifted.T
    keys = x << (2 * _KEY_BITS)
    keys |= y << _KEY_BITS
    keys |= z
    return keys


def unpack_keys(keys: np.ndarray) -> np.ndarray:
    keys = np.asarray(keys, dtype=np.int64)
    return np.column_stack([(keys >> (2 * _KEY_BITS)) & _KEY_MASK, (keys >> _KEY_BITS) & _KEY_MASK, keys & _KEY_MASK]) - _KEY_OFFSET


def voxel_centres(keys: np.ndarray, voxel_size: float) -> np.ndarray:
    return unpack_keys(keys) * float(voxel_size)


@dataclass
class VoxelBatch:
    """Points reduced to their distinct voxels: sorted keys, accumulator rows, and the sparse label votes."""

    keys: np.ndarray  # (U,) int64, sorted
    counts: np.ndarray  # (U,) int64 points per voxel
    sums: np.ndarray  # (3, U) float64 coordinate sums
    colour_sums: np.ndarray  # (3, U) int64 RGB sums
    vote_voxels: np.ndarray  # (M,) index into keys of each (voxel, label) pair present
    vote_labels: np.ndarray  # (M,) int64 class id
    vote_counts: np.ndarray  # (M,) int64 points of that class in that voxel

    def __len__(self) -> int:
        return len(self.keys)


def reduce_to_voxels(points: np.ndarray, colours_rgb: np.ndarray, labels: np.ndarray, voxel_size: float,
                     num_classes: int) -> VoxelBatch:
    """Sum (N, 3) points, their (N, 3) uint8 RGB colours and (N,) class ids per voxel.

    Pure (no shared state), so frames can be reduced on several threads and merged in order.
    """
    return _reduce_rows(np.asarray(points, dtype=np.float64).reshape(-1, 3).T, np.asarray(colours_rgb).reshape(-1, 3).T,
                        np.asarray(labels).reshape(-1), voxel_size, num_classes)


def _reduce_rows(xyz: np.ndarray, rgb: np.ndarray, labels: np.ndarray, voxel_size: float, num_classes: int) -> VoxelBatch:
    """``reduce_to_voxels`` on (3, N) coordinate rows and (3, N) colour rows: every pass runs over contiguous memory."""
    count = xyz.shape[1]
    if count == 0:
        empty = np.zeros(0, np.int64)
        return VoxelBatch(empty, empty, np.zeros((3, 0)), np.zeros((3, 0), np.int64), empty, empty, empty)
    if labels.min() < 0 or labels.max() >= num_classes:
        raise InputError(f"labels must be class ids 0..{num_classes - 1}")
    keys = _pack_shifted(_shifted_indices(xyz, voxel_size), rows=True)
    # one stable sort groups each voxel's points; sums then run over contiguous runs (reduceat)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    boundary = np.empty(count, bool)
    boundary[0] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=boundary[1:])
    starts = np.flatnonzero(boundary)
    counts = np.diff(np.append(starts, count))
    sums = np.stack([np.add.reduceat(row[order], starts, dtype=np.float64) for row in xyz])
    colour_sums = np.stack([np.add.reduceat(row[order], starts, dtype=np.int64) for row in rgb])
    group = np.cumsum(boundary) - 1
    votes = np.bincount(group * num_classes + labels[order], minlength=len(starts) * num_classes)
    # most voxels see one or two classes in a frame: keep only the (voxel, class) pairs that occur
    pairs = np.flatnonzero(votes)
    return VoxelBatch(sorted_keys[starts], counts, sums, colour_sums, pairs // num_classes, pairs % num_classes, votes[pairs])


@dataclass
class FusedMap:
    """The map, one entry per voxel, in voxel-key order."""

    voxel_size: float
    keys: np.ndarray  # (V,) int64 packed voxel indices
    centroids: np.ndarray  # (V, 3) float64 metres
    colours: np.ndarray  # (V, 3) uint8 RGB, mean of the fused pixels
    labels: np.ndarray  # (V,) int64 majority label
    observations: np.ndarray  # (V,) int64 points fused into the voxel
    histograms: np.ndarray  # (V, C) int64 label votes

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def indices(self) -> np.ndarray:
        return unpack_keys(self.keys)

    def point_cloud(self, class_names: Sequence[str] = (), comments: Sequence[str] = ()) -> SemanticPointCloud:
        return SemanticPointCloud(self.centroids, self.colours, self.labels, list(class_names), list(comments))

    def class_counts(self, class_names: Sequence[str]) -> dict[str, int]:
        counts = np.bincount(self.labels, minlength=len(class_names)) if len(self.labels) else np.zeros(len(class_names), int)
        return {name: int(counts[index]) for index, name in enumerate(class_names)}


class VoxelFusion:
    """Per-voxel accumulators keyed by packed voxel index; memory bounded by the number of voxels."""

    def __init__(self, voxel_size: float, num_classes: int, initial_capacity: int = 1 << 16):
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise InputError(f"voxel size must be a positive number of metres, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.num_classes = int(num_classes)
        self._sorted_keys = np.zeros(0, np.int64)
        self._sorted_slots = np.zeros(0, np.int64)
        self._size = 0
        self._allocate(initial_capacity)

    def _allocate(self, capacity: int) -> None:
        """(Re)allocate the accumulators: one contiguous row per quantity, so updates are 1-D gathers/scatters."""
        old = self._size
        counts = np.zeros(capacity, np.int64)
        sums = np.zeros((3, capacity))
        colour_sums = np.zeros((3, capacity), np.int64)
        votes = np.zeros(capacity * self.num_classes, np.int64)  # voxel-major: slot * C + class
        if old:
            counts[:old] = self._counts[:old]
            sums[:, :old] = self._sums[:, :old]
            colour_sums[:, :old] = self._colour_sums[:, :old]
            votes[: old * self.num_classes] = self._votes[: old * self.num_classes]
        self._counts, self._sums, self._colour_sums, self._votes = counts, sums, colour_sums, votes

    def __len__(self) -> int:
        return self._size

    def integrate(self, points: np.ndarray, colours_rgb: np.ndarray, labels: np.ndarray) -> None:
        """Add (N, 3) world points with their (N, 3) uint8 RGB colours and (N,) class ids."""
        self.merge(reduce_to_voxels(points, colours_rgb, labels, self.voxel_size, self.num_classes))

    def merge(self, batch: VoxelBatch) -> None:
        """Add a reduced batch (of this voxel size and class count) to the table."""
        if len(batch) == 0:
            return
        if len(batch.vote_labels) and batch.vote_labels.max() >= self.num_classes:
            raise InputError(f"a batch with class id {int(batch.vote_labels.max())} merged into a map of {self.num_classes} classes")
        slots = self._slots_for(batch.keys)
        # slots are distinct within a batch, so buffered fancy-index += adds each value exactly once
        self._counts[slots] += batch.counts
        for axis in range(3):
            self._sums[axis][slots] += batch.sums[axis]
            self._colour_sums[axis][slots] += batch.colour_sums[axis]
        self._votes[slots[batch.vote_voxels] * self.num_classes + batch.vote_labels] += batch.vote_counts

    def _slots_for(self, unique_keys: np.ndarray) -> np.ndarray:
        """Accumulator slots of sorted distinct ``unique_keys``, creating those not in the table yet."""
        position = np.searchsorted(self._sorted_keys, unique_keys)
        clipped = np.minimum(position, max(len(self._sorted_keys) - 1, 0))
        found = (position < len(self._sorted_keys)) & (self._sorted_keys[clipped] == unique_keys) if len(self._sorted_keys) \
            else np.zeros(len(unique_keys), bool)
        slots = np.empty(len(unique_keys), np.int64)
        slots[found] = self._sorted_slots[position[found]]
        new = ~found
        added = int(new.sum())
        if added:
            if self._size + added > len(self._counts):
                self._allocate(max(2 * len(self._counts), self._size + added))
            new_slots = np.arange(self._size, self._size + added, dtype=np.int64)
            slots[new] = new_slots
            # unique_keys is sorted, so np.insert at the searchsorted positions keeps the index sorted
            self._sorted_keys = np.insert(self._sorted_keys, position[new], unique_keys[new])
            self._sorted_slots = np.insert(self._sorted_slots, position[new], new_slots)
            self._size += added
        return slots

    def result(self) -> FusedMap:
        slots = self._sorted_slots
        counts = self._counts[slots]
        histograms = self._votes.reshape(-1, self.num_classes)[slots]
        centroids = (self._sums[:, slots] / counts).T
        colours = np.clip(np.rint(self._colour_sums[:, slots] / counts), 0, 255).astype(np.uint8).T
        labels = histograms.argmax(axis=1).astype(np.int64)  # first maximum: ties go to the lower class id
        return FusedMap(self.voxel_size, self._sorted_keys.copy(), np.ascontiguousarray(centroids), np.ascontiguousarray(colours),
                        labels, counts, histograms)


# ---------------------------------------------------------------- frames


@dataclass
class FrameStatistics:
    """Pixel counts of one integrated frame, by fate."""

    fused: int = 0
    invalid_depth: int = 0
    far_depth: int = 0
    ignored_label: int = 0
    excluded_by_class: dict[str, int] = field(default_factory=dict)

    def add(self, other: FrameStatistics) -> None:
        self.fused += other.fused
        self.invalid_depth += other.invalid_depth
        self.far_depth += other.far_depth
        self.ignored_label += other.ignored_label
        for name, count in other.excluded_by_class.items():
            self.excluded_by_class[name] = self.excluded_by_class.get(name, 0) + count

    def as_dict(self) -> dict:
        return {"fused": self.fused, "invalid_depth": self.invalid_depth, "far_depth": self.far_depth,
                "ignored_label": self.ignored_label, "excluded_by_class": dict(self.excluded_by_class)}


class SemanticMapper:
    """Frames (BGR image, class-id image, depth in metres, camera-to-world pose) -> a fused semantic voxel map."""

    def __init__(self, camera: CameraModel, classes: MapClasses, voxel_size: float = DEFAULT_VOXEL_SIZE_M,
                 max_depth_m: float = DEFAULT_MAX_DEPTH_M, pixel_step: int = 1):
        if not (np.isfinite(max_depth_m) and max_depth_m > 0):
            raise InputError(f"max depth must be a positive number of metres, got {max_depth_m}")
        if pixel_step < 1:
            raise InputError(f"pixel step must be >= 1, got {pixel_step}")
        self.camera = camera
        self.classes = classes
        self.max_depth_m = float(max_depth_m)
        self.pixel_step = int(pixel_step)
        self.fusion = VoxelFusion(voxel_size, len(classes.names))
        self.statistics = FrameStatistics()
        self.frames = 0
        rays = pixel_rays(camera)[:: self.pixel_step, :: self.pixel_step].reshape(-1, 3)
        self._ray_x = np.ascontiguousarray(rays[:, 0], dtype=np.float32)
        self._ray_y = np.ascontiguousarray(rays[:, 1], dtype=np.float32)
        # lookup: which class ids are fused (the ignore label and ids beyond the list are not)
        self._keep_class = np.zeros(256, bool)
        self._keep_class[: len(classes.names)] = True
        for index in classes.excluded:
            self._keep_class[index] = False
        self._known_value = np.zeros(256, bool)
        self._known_value[: len(classes.names)] = True
        if classes.ignore_index is not None and 0 <= classes.ignore_index < 256:
            self._known_value[classes.ignore_index] = True

    def integrate(self, image_bgr: np.ndarray, labels: np.ndarray, depth_m: np.ndarray, camera_to_world: np.ndarray
                  ) -> FrameStatistics:
        """Fuse one frame; returns what happened to its pixels. Arrays must have the camera's size."""
        batch, stats = self.prepare(image_bgr, labels, depth_m, camera_to_world)
        self.commit(batch, stats)
        return stats

    def prepare(self, image_bgr: np.ndarray, labels: np.ndarray, depth_m: np.ndarray, camera_to_world: np.ndarray
                ) -> tuple[VoxelBatch, FrameStatistics]:
        """Exclusions, back-projection and the frame's own voxel reduction, without touching the map.

        Thread-safe: the command prepares frames on worker threads and commits them in frame order.
        """
        expected = (self.camera.image_height, self.camera.image_width)
        for name, array in (("image", image_bgr), ("labels", labels), ("depth", depth_m)):
            if array.shape[:2] != expected:
                raise InputError(f"{name} is {array.shape[1]}x{array.shape[0]}, the camera {expected[1]}x{expected[0]}")
        step = self.pixel_step
        depth = np.ascontiguousarray(depth_m[::step, ::step]).reshape(-1)
        label = np.ascontiguousarray(labels[::step, ::step]).reshape(-1)
        if label.dtype != np.uint8:
            if label.size and (label.min() < 0 or label.max() > 255):
                raise InputError("labels must be class ids 0..255")
            label = label.astype(np.uint8)
        unknown = ~self._known_value[label]
        if unknown.any():
            raise InputError(f"labels hold class id {int(label[unknown][0])}, beyond the {len(self.classes.names)} classes")
        stats = FrameStatistics()
        valid = depth > 0
        stats.invalid_depth = int(label.size - np.count_nonzero(valid))
        near = depth <= self.max_depth_m
        stats.far_depth = int(np.count_nonzero(valid & ~near))
        in_range = valid & near
        keep_class = self._keep_class[label]
        ignore = self.classes.ignore_index
        if ignore is not None:
            stats.ignored_label = int(np.count_nonzero(in_range & (label == ignore)))
        dropped = in_range & ~keep_class
        if dropped.any():
            counts = np.bincount(label[dropped], minlength=len(self.classes.names))
            stats.excluded_by_class = {self.classes.names[i]: int(counts[i]) for i in sorted(self.classes.excluded) if counts[i]}
        keep = np.flatnonzero(in_range & keep_class)
        stats.fused = int(keep.size)
        batch = _reduce_rows(self._world_rows(keep, depth, camera_to_world), self._colour_rows(image_bgr, keep),
                             label[keep], self.fusion.voxel_size, self.fusion.num_classes)
        return batch, stats

    def _world_rows(self, keep: np.ndarray, depth: np.ndarray, camera_to_world: np.ndarray) -> np.ndarray:
        """(3, K) world coordinates of the kept pixels: p = R (Z x, Z y, Z) + t, one row per axis.

        float32 keeps micrometres at the world's scale (relative precision 6e-8) and halves memory traffic.
        """
        pose = np.asarray(camera_to_world, dtype=np.float64)
        z = depth[keep].astype(np.float32, copy=False)
        x = self._ray_x[keep] * z
        y = self._ray_y[keep] * z
        rows = np.empty((3, len(keep)), np.float32)
        for axis in range(3):
            r0, r1, r2 = (np.float32(v) for v in pose[axis, :3])
            row = rows[axis]
            np.multiply(x, r0, out=row)
            row += y * r1
            row += z * r2
            row += np.float32(pose[axis, 3])
        return rows

    def _colour_rows(self, image_bgr: np.ndarray, keep: np.ndarray) -> np.ndarray:
        pixels = np.ascontiguousarray(image_bgr[:: self.pixel_step, :: self.pixel_step]).reshape(-1, 3)
        return np.stack([pixels[:, 2][keep], pixels[:, 1][keep], pixels[:, 0][keep]])

    def commit(self, batch: VoxelBatch, stats: FrameStatistics) -> None:
        """Merge a prepared frame into the map (call in frame order for a reproducible map)."""
        self.fusion.merge(batch)
        self.statistics.add(stats)
        self.frames += 1

    def result(self) -> FusedMap:
        return self.fusion.result()


# ---------------------------------------------------------------- top view


def top_view(fused: FusedMap, palette: Sequence[Sequence[int]], cell_m: float | None = None, max_side_px: int = 4000,
             background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Orthographic top-down BGR image of the map, north up: each cell takes the class colour of its highest voxel.

    ``cell_m`` defaults to the voxel size, grown when the map would exceed ``max_side_px`` on a side.
    """
    cell = float(cell_m or fused.voxel_size)
    if len(fused) == 0:
        return np.full((1, 1, 3), background[::-1], np.uint8)
    xy = fused.centroids[:, :2]
    low, high = xy.min(axis=0), xy.max(axis=0)
    cell = max(cell, float((high - low).max()) / max_side_px)
    columns = np.floor((xy[:, 0] - low[0]) / cell).astype(np.int64)
    rows_from_south = np.floor((xy[:, 1] - low[1]) / cell).astype(np.int64)
    width, height = int(columns.max()) + 1, int(rows_from_south.max()) + 1
    rows = height - 1 - rows_from_south
    pixel = rows * width + columns
    # the highest voxel of each cell wins: sort by (cell, z) and keep the last of each cell
    order = np.lexsort((fused.centroids[:, 2], pixel))
    sorted_pixels = pixel[order]
    last = np.r_[sorted_pixels[1:] != sorted_pixels[:-1], True]
    winners = order[last]
    lookup = np.array([list(colour[:3]) for colour in palette] + [[0, 0, 0]] * 256, np.uint8)[:256]
    image = np.empty((height * width, 3), np.uint8)
    image[:] = background
    image[pixel[winners]] = lookup[np.clip(fused.labels[winners], 0, 255)]
    return image.reshape(height, width, 3)[:, :, ::-1].copy()


def with_legend(image_bgr: np.ndarray, class_names: Sequence[str], palette: Sequence[Sequence[int]],
                shown: Sequence[int]) -> np.ndarray:
    """The top view with a legend strip (class colour swatches and names) on its right."""
    row_height, width = 22, 150
    height = max(image_bgr.shape[0], row_height * len(shown) + 8)
    canvas = np.full((height, image_bgr.shape[1] + width, 3), 255, np.uint8)
    canvas[: image_bgr.shape[0], : image_bgr.shape[1]] = image_bgr
    left = image_bgr.shape[1] + 8
    for row, index in enumerate(shown):
        top = 6 + row * row_height
        red, green, blue = (int(c) for c in palette[index][:3])
        cv2.rectangle(canvas, (left, top), (left + 16, top + 16), (blue, green, red), -1)
        cv2.rectangle(canvas, (left, top), (left + 16, top + 16), (0, 0, 0), 1)
        cv2.putText(canvas, str(class_names[index]), (left + 22, top + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return canvas


# ---------------------------------------------------------------- input files


@dataclass(frozen=True)
class FrameFiles:
    """One frame's files: image, depth, optional class-id mask; ``index`` in sorted file-name order."""

    index: int
    image: Path
    depth: Path
    labels: Path | None = None


def _by_stem(directory: Path, what: str) -> dict[str, Path]:
    if not directory.is_dir():
        raise InputError(f"{directory}: {what} folder not found")
    files: dict[str, Path] = {}
    for path in sorted(directory.iterdir()):
        if path.is_file() and path.suffix.lower() in (".png", ".tif", ".tiff"):
            files.setdefault(path.stem, path)
    return files


def pair_frames(images: Sequence[Path], depth_dir: Path, poses: Trajectory, poses_path: str | os.PathLike,
                labels_dir: Path | None = None) -> list[FrameFiles]:
    """Match each image (sorted by file name) with its depth PNG (and mask) by file stem, and with a pose by order.

    Refuses, naming the file: an image without depth (or mask), and a pose count that differs from
    the image count (one camera-to-world pose per image in sorted file-name order, DESIGN.md).
    """
    depth_files = _by_stem(Path(depth_dir), "depth")
    label_files = _by_stem(Path(labels_dir), "labels") if labels_dir is not None else {}
    frames = []
    for index, image in enumerate(sorted(images, key=lambda p: p.name)):
        depth = depth_files.get(image.stem)
        if depth is None:
            raise InputError(f"{image}: no depth image {image.stem}.png in {depth_dir}")
        labels = None
        if labels_dir is not None:
            labels = label_files.get(image.stem)
            if labels is None:
                raise InputError(f"{image}: no class-id mask {image.stem}.png in {labels_dir}")
        frames.append(FrameFiles(index, image, depth, labels))
    if len(poses) != len(frames):
        missing = f"; {frames[len(poses)].image} and later images have no pose" if len(poses) < len(frames) else ""
        raise InputError(f"{poses_path}: {len(poses)} poses for {len(frames)} images (one camera-to-world pose per image "
                         f"in sorted file-name order){missing}")
    return frames


def read_image(path: Path, camera: CameraModel) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FormatError(path, "cannot decode image")
    if image.shape[:2] != (camera.image_height, camera.image_width):
        raise InputError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, the camera file says "
                         f"{camera.image_width}x{camera.image_height}")
    return image


def read_depth(path: Path, shape: tuple[int, int], depth_scale: float) -> np.ndarray:
    """A uint16 depth PNG -> metres along the optical axis (float32; 0 = invalid). Refuses other types and sizes."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise FormatError(path, "cannot decode depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        kind = f"{raw.dtype} with {1 if raw.ndim == 2 else raw.shape[2]} channel(s)"
        raise FormatError(path, f"depth must be a single-channel uint16 PNG (units of --depth-scale m), got {kind}")
    if raw.shape != shape:
        raise InputError(f"{path}: depth is {raw.shape[1]}x{raw.shape[0]}, its image {shape[1]}x{shape[0]}")
    return raw.astype(np.float32) * np.float32(depth_scale)


def read_labels(path: Path, shape: tuple[int, int], num_classes: int, ignore_index: int | None) -> np.ndarray:
    """A single-channel class-id PNG; refuses other sizes and values beyond the class list (the ignore label aside)."""
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise FormatError(path, "cannot decode mask")
    if mask.ndim != 2 or mask.dtype != np.uint8:
        raise FormatError(path, f"expected a single-channel uint8 PNG of class ids, got {mask.dtype} {mask.shape}")
    if mask.shape != shape:
        raise InputError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, its image {shape[1]}x{shape[0]}")
    values = np.unique(mask)
    bad = [int(v) for v in values if v >= num_classes and v != ignore_index]
    if bad:
        raise InputError(f"{path}: class id(s) {', '.join(map(str, bad[:5]))} beyond the {num_classes} classes "
                         f"(0..{num_classes - 1}{f', ignore {ignore_index}' if ignore_index is not None else ''})")
    return mask


class FrameReader:
    """Reads one frame's image, class ids and depth (metres), checking them against the camera and class list.

    Class ids come from the frame's mask file, or from ``segment(image_bgr)`` (a segmentation model)
    when one is given.
    """

    def __init__(self, camera: CameraModel, classes: MapClasses, depth_scale: float = DEFAULT_DEPTH_SCALE,
                 segment: Callable[[np.ndarray], np.ndarray] | None = None):
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise InputError(f"depth scale must be a positive number of metres per unit, got {depth_scale}")
        self.camera, self.classes, self.depth_scale, self.segment = camera, classes, float(depth_scale), segment

    def __call__(self, frame: FrameFiles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        image = read_image(frame.image, self.camera)
        shape = image.shape[:2]
        depth = read_depth(frame.depth, shape, self.depth_scale)
        if self.segment is not None:
            labels = self.segment(image)
            if labels.shape != shape:
                raise InputError(f"{frame.image}: the segmentation is {labels.shape[1]}x{labels.shape[0]}, the image "
                                 f"{shape[1]}x{shape[0]}")
        elif frame.labels is not None:
            labels = read_labels(frame.labels, shape, len(self.classes.names), self.classes.ignore_index)
        else:
            raise InputError(f"{frame.image}: no class ids (give a mask folder or a segmentation model)")
        return image, labels, depth


def ordered_map(function: Callable[[Item], Result], items: Iterable[Item], workers: int, window: int | None = None
                ) -> Iterator[Result]:
    """``map(function, items)`` on ``workers`` threads, results in input order, at most ``window`` in flight.

    The bound keeps memory flat when producing is faster than consuming (decoded frames never pile up).
    """
    if workers <= 1:
        yield from map(function, items)
        return
    window = window or 2 * workers
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque[Future] = deque()
        for item in items:
            pending.append(pool.submit(function, item))
            if len(pending) >= window:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def fuse_frames(mapper: SemanticMapper, frames: Sequence[FrameFiles], poses: np.ndarray,
                read: Callable[[FrameFiles], tuple[np.ndarray, np.ndarray, np.ndarray]], workers: int = 2,
                progress_label: str | None = "mapping") -> FusedMap:
    """Read, back-project and reduce frames on ``workers`` threads; merge them into ``mapper`` in frame order.

    ``poses`` (N, 4, 4) camera-to-world, one per frame. Merging in order makes the map the same
    for any number of workers.
    """
    if len(poses) != len(frames):
        raise InputError(f"{len(poses)} poses for {len(frames)} frames")

    def prepare(item: tuple[FrameFiles, np.ndarray]) -> tuple[VoxelBatch, FrameStatistics]:
        frame, pose = item
        image, labels, depth = read(frame)
        try:
            return mapper.prepare(image, labels, depth, pose)
        except InputError as error:
            raise InputError(f"{frame.image}: {error}") from None

    items: Sequence[tuple[FrameFiles, np.ndarray]] = list(zip(frames, poses))
    if progress_label:
        from vloc_runtime.progress import progress

        items = progress(items, progress_label, minimum=2)
    for batch, stats in ordered_map(prepare, items, workers):
        mapper.commit(batch, stats)
    return mapper.result()
