"""Semantic PLY files (vloc_runtime.pointcloud) read back with plyfile itself: dtype, count, values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError
from vloc_runtime.pointcloud import SemanticPointCloud, read_ply, write_ply


def _cloud(count: int = 50) -> SemanticPointCloud:
    rng = np.random.default_rng(0)
    return SemanticPointCloud(rng.uniform(-40, 80, (count, 3)), rng.integers(0, 256, (count, 3)).astype(np.uint8),
                              rng.integers(0, 12, count), ["sky", "road", "grass"], ["voxel_size_m 0.1"])


def test_written_ply_is_binary_with_the_design_properties(tmp_path: Path) -> None:
    cloud = _cloud()
    path = tmp_path / "map.ply"
    write_ply(path, cloud)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    data = PlyData.read(str(path))
    vertex = data["vertex"]
    assert vertex.count == 50
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "red", "green", "blue", "label"]
    assert [vertex.data.dtype[name].str for name in ("x", "red", "label")] == ["<f4", "|u1", "|u1"]
    np.testing.assert_allclose(np.column_stack([vertex["x"], vertex["y"], vertex["z"]]), cloud.points, atol=1e-5)
    np.testing.assert_array_equal(np.column_stack([vertex["red"], vertex["green"], vertex["blue"]]), cloud.colours)
    np.testing.assert_array_equal(vertex["label"], cloud.labels)
    assert "class 1 road" in data.comments


def test_read_ply_round_trip(tmp_path: Path) -> None:
    cloud = _cloud()
    write_ply(tmp_path / "m.ply", cloud)
    back = read_ply(tmp_path / "m.ply")
    assert len(back) == 50
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-5)
    np.testing.assert_array_equal(back.colours, cloud.colours)
    np.testing.assert_array_equal(back.labels, cloud.labels)
    assert back.class_names == ["sky", "road", "grass"] and back.comments == ["voxel_size_m 0.1"]


def test_empty_cloud_round_trips(tmp_path: Path) -> None:
    write_ply(tmp_path / "e.ply", SemanticPointCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, int)))
    assert len(read_ply(tmp_path / "e.ply")) == 0


def test_bad_clouds_and_files_are_refused(tmp_path: Path) -> None:
    cloud = _cloud(3)
    with pytest.raises(InputError, match="3 points, 2 colours"):
        write_ply(tmp_path / "x.ply", SemanticPointCloud(cloud.points, cloud.colours[:2], cloud.labels))
    with pytest.raises(InputError, match="uint8 label"):
        write_ply(tmp_path / "x.ply", SemanticPointCloud(cloud.points, cloud.colours, np.array([0, 1, 300])))
    assert not (tmp_path / "x.ply").exists()
    plain = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(plain, "vertex")]).write(str(tmp_path / "plain.ply"))
    with pytest.raises(FormatError, match="plain.ply: vertex lacks properties red, green, blue, label"):
        read_ply(tmp_path / "plain.ply")
    (tmp_path / "junk.ply").write_text("not a ply")
    with pytest.raises(FormatError, match="junk.ply: not a readable PLY"):
        read_ply(tmp_path / "junk.ply")
