"""vloc_runtime.keyframe_map: search agreement between indexes, save/load round trip, refusals."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_vector_index import random_embeddings, structured_embeddings
from vloc_runtime.embedding import embedding_distance
from vloc_runtime.errors import InputError, MissingDependencyError
from vloc_runtime.formats import FormatError
from vloc_runtime.keyframe_map import KEYFRAME_COLUMNS, KeyframeMap, MapMatch

INDEXES = ["exact", "faiss", "hnsw"]
LIBRARY = {"faiss": "faiss", "hnsw": "hnswlib"}


def random_poses(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.random(count, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 10, (count, 3))
    return poses


def filled_map(
    count: int = 200, dim: int = 16, index: str = "exact", distance: str = "euclidean", data: str = "random", **kwargs
) -> KeyframeMap:
    if index in LIBRARY:
        pytest.importorskip(LIBRARY[index])
    embeddings = (random_embeddings if data == "random" else structured_embeddings)(count, dim, 0)
    keyframe_map = KeyframeMap(
        dim, distance, index, metadata={"vloc_task": "siamese", "distance_threshold": 0.5, "lsr_m": 0.125}, **kwargs
    )
    for row, (pose, embedding) in enumerate(zip(random_poses(count, 1), embeddings)):
        assert keyframe_map.add(f"img_{row:05d}", 0.1 * row + 1e-7, pose, embedding, f"images/{row:05d}.png") == row
    return keyframe_map


def test_add_and_search_report_model_distances() -> None:
    keyframe_map = filled_map(50, 8, distance="cosine")
    assert len(keyframe_map) == 50 and keyframe_map.poses.shape == (50, 4, 4) and keyframe_map.positions.shape == (50, 3)
    assert keyframe_map.embeddings.shape == (50, 8) and keyframe_map.embeddings.dtype == np.float32
    query = keyframe_map.embeddings[7] * 3.0  # cosine ignores the scale
    matches = keyframe_map.search(query, k=4)
    expected = embedding_distance(query, keyframe_map.embeddings, "cosine")
    assert matches[0] == MapMatch(7, "img_00007", pytest.approx(0.0, abs=1e-6))
    assert [m.index for m in matches] == list(np.argsort(expected)[:4])
    assert [m.distance for m in matches] == pytest.approx(np.sort(expected)[:4], abs=1e-6)
    assert keyframe_map.search(query, k=500)[-1].index == int(np.argmax(expected))  # k beyond the map: all rows
    assert KeyframeMap(8).search(query) == []


@pytest.mark.parametrize("distance", ["euclidean", "l2_euclidean", "cosine"])
@pytest.mark.parametrize("data", ["random", "structured"])
def test_faiss_hnsw_and_exact_maps_return_the_same_top1(distance: str, data: str) -> None:
    pytest.importorskip("faiss")
    pytest.importorskip("hnswlib")
    maps = {index: filled_map(300, 24, index, distance, data, index_parameters={"ef_search": 128}) for index in INDEXES}
    assert {index: m.index_kind for index, m in maps.items()} == {"exact": "exact", "faiss": "faiss-hnsw", "hnsw": "hnsw"}
    rng = np.random.default_rng(2)
    stored = maps["exact"].embeddings
    queries = np.vstack([stored[rng.choice(300, 15)] + rng.normal(0, 0.02, (15, 24)), random_embeddings(15, 24, 3)])
    for query in queries:
        results = {index: m.search(query, k=1)[0] for index, m in maps.items()}
        assert results["faiss"] == results["exact"] and results["hnsw"] == results["exact"]  # ids and exact distances


def test_auto_switches_to_an_approximate_index_above_the_threshold(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("faiss")
    pytest.importorskip("hnswlib")
    small = filled_map(40, 8, "auto", approximate_above=40)
    assert small.index_kind == "exact"
    small.add("extra", 99.0, np.eye(4), np.full(8, 0.5, np.float32))
    assert small.index_kind in ("hnsw", "faiss-hnsw")
    assert small.search(np.full(8, 0.5))[0] == MapMatch(40, "extra", 0.0)
    assert small.search(small.embeddings[3])[0].index == 3  # rows added before the switch are in the graph
    monkeypatch.setitem(sys.modules, "faiss", None)
    monkeypatch.setitem(sys.modules, "hnswlib", None)
    assert filled_map(40, 8, "auto", approximate_above=10).index_kind == "exact"  # neither installed: exact


@pytest.mark.parametrize("index", ["faiss", "hnsw"])
def test_a_missing_extra_is_named(index: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, LIBRARY[index], None)
    with pytest.raises(MissingDependencyError, match=r"pip install vloc-runtime\[index\]"):
        KeyframeMap(8, index=index)


def test_add_refuses_bad_keyframes() -> None:
    keyframe_map = filled_map(3, 4)
    with pytest.raises(InputError, match="already in the map"):
        keyframe_map.add("img_00001", 0.0, np.eye(4), np.zeros(4))
    with pytest.raises(InputError, match="dimension 4"):
        keyframe_map.add("new", 0.0, np.eye(4), np.zeros(5))
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    with pytest.raises(InputError, match="not a rotation"):
        keyframe_map.add("new", 0.0, sheared, np.zeros(4))
    with pytest.raises(InputError, match="4x4 camera-to-world"):
        keyframe_map.add("new", 0.0, np.eye(3), np.zeros(4))
    assert len(keyframe_map) == 3  # nothing half-added


@pytest.mark.parametrize("index", INDEXES)
@pytest.mark.parametrize("distance", ["euclidean", "cosine"])
def test_save_load_round_trip(index: str, distance: str, tmp_path: Path) -> None:
    original = filled_map(120, 16, index, distance, "structured")
    original.save(tmp_path / "map")
    loaded = KeyframeMap.load(tmp_path / "map")
    assert loaded.image_ids == original.image_ids and loaded.file_names == original.file_names
    assert np.array_equal(loaded.timestamps, original.timestamps)
    assert np.allclose(loaded.poses, original.poses, atol=1e-9, rtol=0)
    assert loaded.embeddings.dtype == np.float32 and np.array_equal(loaded.embeddings, original.embeddings)
    assert loaded.metadata == original.metadata and loaded.distance == distance
    assert loaded.index_kind == original.index_kind
    files = sorted(path.name for path in (tmp_path / "map").iterdir())
    index_file = {"exact": [], "faiss": ["index.faiss"], "hnsw": ["index.hnsw"]}[index]
    assert files == sorted(["embeddings.npy", "keyframes.csv", "map.json", *index_file])
    queries = np.vstack([original.embeddings[::7] + 0.01, random_embeddings(10, 16, 9)])
    for query in queries:
        assert loaded.search(query, k=3) == original.search(query, k=3)
    # The reloaded map keeps growing.
    loaded.add("later", 1e3, np.eye(4), queries[0])
    assert loaded.search(queries[0])[0].image_id == "later"


def test_saved_files_follow_the_documented_format(tmp_path: Path) -> None:
    keyframe_map = filled_map(5, 4)
    keyframe_map.save(tmp_path / "map")
    rows = list(csv.reader((tmp_path / "map" / "keyframes.csv").open()))
    assert tuple(rows[0]) == KEYFRAME_COLUMNS and len(rows) == 6
    pose = keyframe_map.poses[2]
    quaternion = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x y z w, as TUM
    values = np.array(rows[3][1:9], dtype=float)
    assert rows[3][0] == "img_00002" and rows[3][9] == "images/00002.png"
    assert np.allclose(values[1:4], pose[:3, 3]) and np.allclose(np.abs(values[4:]), np.abs(quaternion))
    description = json.loads((tmp_path / "map" / "map.json").read_text())
    assert description["count"] == 5 and description["embedding_dim"] == 4 and description["index"]["kind"] == "exact"
    assert description["metadata"]["lsr_m"] == 0.125
    assert np.array_equal(np.load(tmp_path / "map" / "embeddings.npy"), keyframe_map.embeddings)


def test_save_replaces_a_map_and_leaves_no_temporary_directory(tmp_path: Path) -> None:
    filled_map(10, 4).save(tmp_path / "map")
    filled_map(7, 4).save(tmp_path / "map")
    assert len(KeyframeMap.load(tmp_path / "map")) == 7
    assert [path.name for path in tmp_path.iterdir()] == ["map"]
    other = tmp_path / "photos"
    other.mkdir()
    (other / "a.png").write_bytes(b"x")
    with pytest.raises(InputError, match="not a keyframe map"):
        filled_map(3, 4).save(other)
    assert (other / "a.png").exists()


def test_load_with_another_index_rebuilds(tmp_path: Path) -> None:
    pytest.importorskip("hnswlib")
    original = filled_map(60, 8, "hnsw")
    original.save(tmp_path / "map")
    exact = KeyframeMap.load(tmp_path / "map", index="exact")
    assert exact.index_kind == "exact"
    assert exact.search(original.embeddings[5])[0] == original.search(original.embeddings[5])[0]


def _saved(tmp_path: Path, index: str = "exact") -> Path:
    filled_map(20, 4, index).save(tmp_path / "map")
    return tmp_path / "map"


def test_load_refuses_malformed_directories(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="not found"):
        KeyframeMap.load(tmp_path / "nothing")
    directory = _saved(tmp_path)
    # embeddings with fewer rows than the CSV: the embeddings file is named
    np.save(directory / "embeddings.npy", np.zeros((19, 4), np.float32))
    with pytest.raises(FormatError, match=r"embeddings\.npy: 19 embedding rows.*20 keyframes"):
        KeyframeMap.load(directory)
    np.save(directory / "embeddings.npy", np.zeros((20, 4), np.float64))
    with pytest.raises(FormatError, match=r"embeddings\.npy: expected float32"):
        KeyframeMap.load(directory)
    np.save(directory / "embeddings.npy", np.zeros((20, 4), np.float32))
    # a CSV row with a bad number: file and line
    lines = (directory / "keyframes.csv").read_text().splitlines()
    broken = lines[3].split(",")
    broken[3] = "north"
    (directory / "keyframes.csv").write_text("\n".join([*lines[:3], ",".join(broken), *lines[4:]]) + "\n")
    with pytest.raises(FormatError, match=r"keyframes\.csv:4: non-numeric"):
        KeyframeMap.load(directory)
    (directory / "keyframes.csv").write_text("\n".join(lines[:-1]) + "\n")  # one keyframe row short
    with pytest.raises(FormatError, match=r"keyframes\.csv: 19 keyframe rows, but map\.json says 20"):
        KeyframeMap.load(directory)
    (directory / "keyframes.csv").write_text("id,t\n")
    with pytest.raises(FormatError, match=r"keyframes\.csv:1: header"):
        KeyframeMap.load(directory)
    (directory / "map.json").write_text("{broken")
    with pytest.raises(FormatError, match=r"map\.json: not valid JSON"):
        KeyframeMap.load(directory)
    (directory / "map.json").unlink()
    with pytest.raises(FormatError, match=r"map\.json: missing"):
        KeyframeMap.load(directory)


def test_load_refuses_a_wrong_version_or_dimension(tmp_path: Path) -> None:
    directory = _saved(tmp_path)
    description = json.loads((directory / "map.json").read_text())
    (directory / "map.json").write_text(json.dumps({**description, "format_version": 99}))
    with pytest.raises(FormatError, match="format_version 99"):
        KeyframeMap.load(directory)
    (directory / "map.json").write_text(json.dumps({**description, "embedding_dim": 5}))
    with pytest.raises(FormatError, match=r"embeddings\.npy: expected float32 \(N, 5\)"):
        KeyframeMap.load(directory)


@pytest.mark.parametrize("index", ["faiss", "hnsw"])
def test_load_refuses_a_missing_or_foreign_index_file(index: str, tmp_path: Path) -> None:
    directory = _saved(tmp_path / "a", index)
    name = {"faiss": "index.faiss", "hnsw": "index.hnsw"}[index]
    # an index of another map with the same count: caught by the vector check
    other = KeyframeMap(4, index=index)
    for row, embedding in enumerate(random_embeddings(20, 4, 42)):
        other.add(f"x{row}", float(row), np.eye(4), embedding)
    other.save(tmp_path / "b")
    (directory / name).write_bytes((tmp_path / "b" / name).read_bytes())
    with pytest.raises(FormatError, match=rf"{name}: index vectors differ"):
        KeyframeMap.load(directory)
    (directory / name).unlink()
    with pytest.raises(FormatError, match=rf"{name}: missing"):
        KeyframeMap.load(directory)
    assert len(KeyframeMap.load(directory, index="exact")) == 20  # the embeddings alone still serve exact search


def test_pca_graph_map_switches_saves_and_reloads(tmp_path: Path) -> None:
    pytest.importorskip("faiss")
    keyframe_map = filled_map(150, 32, "auto", data="structured", approximate_above=100, index_parameters={"reduce_dim": 8})
    assert keyframe_map.index_kind == "faiss-pca-hnsw"
    exact = filled_map(150, 32, "exact", data="structured")
    queries = exact.embeddings[::10] + 0.01
    for query in queries:
        assert keyframe_map.search(query, k=1) == exact.search(query, k=1)
    keyframe_map.save(tmp_path / "map")
    loaded = KeyframeMap.load(tmp_path / "map")
    assert loaded.index_kind == "faiss-pca-hnsw" and loaded.index_parameters["reduce_dim"] == 8
    for query in queries:
        assert loaded.search(query, k=2) == keyframe_map.search(query, k=2)
    with pytest.raises(InputError, match="needs index 'auto' or 'faiss'"):
        KeyframeMap(32, index="hnsw", index_parameters={"reduce_dim": 8})
    with pytest.raises(InputError, match="approximate_above >= 15"):
        KeyframeMap(32, approximate_above=10, index_parameters={"reduce_dim": 8})
