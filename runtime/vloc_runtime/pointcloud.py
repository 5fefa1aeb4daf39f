"""Semantic point clouds as binary PLY files (DESIGN.md: ``x y z red green blue label``), through ``plyfile``.

One ``vertex`` element with float32 ``x y z`` (metres, world frame), uint8 ``red green blue``
and a uint8 ``label`` (class id). Binary little-endian, so any PLY reader (CloudCompare,
Open3D, MeshLab, plyfile) opens it. Class names may ride along as ``comment class <id> <name>``
header lines, which readers that do not know them skip.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError, atomic_open

VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                         ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1")])
_CLASS_COMMENT = re.compile(r"^class (\d+) (.+)$")


@dataclass
class SemanticPointCloud:
    """``points`` (N, 3) metres, ``colours`` (N, 3) uint8 RGB, ``labels`` (N,) class ids."""

    points: np.ndarray
    colours: np.ndarray
    labels: np.ndarray
    class_names: list[str] = field(default_factory=list)
    comments: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.points)


def write_ply(path: str | os.PathLike, cloud: SemanticPointCloud) -> None:
    """Write ``cloud`` as binary little-endian PLY, atomically (readers never see half a file)."""
    points = np.asarray(cloud.points, dtype=np.float64).reshape(-1, 3)
    colours = np.asarray(cloud.colours).reshape(-1, 3)
    labels = np.asarray(cloud.labels).reshape(-1)
    if not (len(points) == len(colours) == len(labels)):
        raise InputError(f"{path}: {len(points)} points, {len(colours)} colours and {len(labels)} labels; expected one each per point")
    if len(labels) and (labels.min() < 0 or labels.max() > 255):
        raise InputError(f"{path}: labels must fit the PLY's uint8 label property (0..255)")
    if len(colours) and (colours.min() < 0 or colours.max() > 255):
        raise InputError(f"{path}: colours must be 0..255")
    if not np.all(np.isfinite(points)):
        raise InputError(f"{path}: points must be finite")
    vertices = np.empty(len(points), dtype=VERTEX_DTYPE)
    for axis, name in enumerate("xyz"):
        vertices[name] = points[:, axis]
    for channel, name in enumerate(("red", "green", "blue")):
        vertices[name] = colours[:, channel]
    vertices["label"] = labels
    comments = [f"class {index} {name}" for index, name in enumerate(cloud.class_names)] + list(cloud.comments)
    if any("\n" in comment or "\r" in comment for comment in comments):
        raise InputError(f"{path}: PLY comments and class names must be single lines")
    data = PlyData([PlyElement.describe(vertices, "vertex")], text=False, byte_order="<", comments=comments)
    with atomic_open(path) as handle:
        data.write(handle)


def read_ply(path: str | os.PathLike) -> SemanticPointCloud:
    """Read a semantic PLY; refuses files without the ``x y z red green blue label`` vertex properties."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "point cloud file not found")
    try:
        data = PlyData.read(str(path))
    except Exception as error:  # plyfile raises PlyParseError / PlyHeaderParseError / ValueError
        raise FormatError(path, f"not a readable PLY file ({error})") from None
    if "vertex" not in [element.name for element in data.elements]:
        raise FormatError(path, "no 'vertex' element")
    vertex = data["vertex"].data
    missing = [name for name in VERTEX_DTYPE.names if name not in vertex.dtype.names]
    if missing:
        raise FormatError(path, f"vertex lacks propert{'y' if len(missing) == 1 else 'ies'} {', '.join(missing)}; "
                                "expected x y z red green blue label")
    points = np.column_stack([vertex[name].astype(np.float64) for name in "xyz"]) if len(vertex) else np.zeros((0, 3))
    colours = (np.column_stack([vertex[name] for name in ("red", "green", "blue")]).astype(np.uint8)
               if len(vertex) else np.zeros((0, 3), np.uint8))
    labels = np.asarray(vertex["label"]).astype(np.int64)
    class_names: dict[int, str] = {}
    other: list[str] = []
    for comment in data.comments:
        match = _CLASS_COMMENT.match(comment)
        if match:
            class_names[int(match.group(1))] = match.group(2)
        else:
            other.append(comment)
    names = [class_names[index] for index in range(len(class_names))] if set(class_names) == set(range(len(class_names))) else []
    return SemanticPointCloud(points, colours, labels, names, other)
