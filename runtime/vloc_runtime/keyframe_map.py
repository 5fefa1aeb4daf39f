"""The keyframe map of a learning flight: image id, camera pose and Siamese embedding per keyframe.

A localization flight asks the map for the stored keyframes whose embeddings are nearest to
the current image's (:meth:`KeyframeMap.search`), in the model's distance units. Search is
exact (numpy) for small maps and an HNSW graph (hnswlib or FAISS, ``pip install
vloc-runtime[index]``) above ``approximate_above`` keyframes; the returned distances are
always recomputed exactly from the stored embeddings, so a threshold means the same thing
whichever index found the candidate.

On disk a map is one directory (docs/keyframe_map.md)::

    map.json        format name and version, counts, embedding dim and distance, the index kind and
                    parameters, the model's metadata and the map settings (e.g. lsr_m)
    keyframes.csv   image_id,timestamp,tx,ty,tz,qx,qy,qz,qw,file_name  (TUM pose, camera-to-world)
    embeddings.npy  float32 (N, D), row i = CSV data row i
    index.hnsw | index.faiss   the approximate index, when one is built

:meth:`KeyframeMap.save` writes everything into a temporary directory beside the target and
renames it into place; :meth:`KeyframeMap.load` refuses a directory whose files disagree
(counts, dimension, header, numbers) with a :class:`FormatError` naming the file.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import FormatError, atomic_write_bytes, atomic_write_text
from vloc_runtime.geometry import quaternion_to_rotation, rotation_to_quaternion
from vloc_runtime.vector_index import (
    APPROXIMATE_KINDS,
    DISTANCES,
    ExactIndex,
    FaissPcaHnswIndex,
    VectorIndex,
    exact_distances,
    load_index,
    make_index,
    preferred_approximate_kind,
    prepare_vectors,
)

MAP_FORMAT = "vloc-keyframe-map"
MAP_FORMAT_VERSION = 1
MAP_FILE = "map.json"
KEYFRAMES_FILE = "keyframes.csv"
EMBEDDINGS_FILE = "embeddings.npy"
KEYFRAME_COLUMNS = ("image_id", "timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "file_name")
# index= choices: exact always; hnsw / faiss an HNSW graph of that library from the first keyframe;
# auto exact up to approximate_above keyframes, then the preferred installed library.
INDEX_CHOICES = ("auto", "exact", "faiss", "hnsw")
_LIBRARY_KIND = {"hnsw": "hnsw", "faiss": "faiss-hnsw"}
_INDEX_FILES = {"hnsw": "index.hnsw", "faiss-hnsw": "index.faiss", "faiss-pca-hnsw": "index.faiss"}
_PARAMETER_NAMES = ("M", "ef_construction", "ef_search", "threads", "reduce_dim", "candidates")


@dataclass(frozen=True)
class MapMatch:
    index: int  # row in the map (keyframe order)
    image_id: str
    distance: float  # in the model's distance units


def _check_pose(pose: np.ndarray, what: str) -> np.ndarray:
    matrix = np.asarray(pose, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise InputError(f"{what}: pose must be a 4x4 camera-to-world matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise InputError(f"{what}: pose contains NaN or infinite values")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{what}: pose's last row must be 0 0 0 1, got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) <= 0:
        raise InputError(f"{what}: pose's upper-left 3x3 block is not a rotation")
    return matrix


class KeyframeMap:
    """Keyframes (id, timestamp, camera-to-world pose, file name) and their embeddings, searchable by embedding."""

    def __init__(
        self,
        embedding_dim: int,
        distance: str = "euclidean",
        index: str = "auto",
        approximate_above: int = 20000,
        metadata: dict | None = None,
        index_parameters: dict[str, Any] | None = None,
    ):
        """``index_parameters``: HNSW settings (``M``, ``ef_construction``, ``ef_search``, ``threads``)."""
        if distance not in DISTANCES:
            raise InputError(f"unknown embedding distance {distance!r}; choose from {', '.join(DISTANCES)}")
        if index not in INDEX_CHOICES:
            raise InputError(f"unknown keyframe index {index!r}; choose from {', '.join(INDEX_CHOICES)}")
        if approximate_above < 0:
            raise InputError(f"approximate_above must be non-negative, got {approximate_above}")
        self.embedding_dim = int(embedding_dim)
        self.distance = distance
        self.index_choice = index
        self.approximate_above = int(approximate_above)
        self.index_parameters = dict(index_parameters or {})
        self.metadata: dict = dict(metadata or {})
        self.image_ids: list[str] = []
        self.file_names: list[str] = []
        self._id_rows: dict[str, int] = {}
        self._timestamps = np.empty(64)
        self._poses = np.empty((64, 4, 4))
        # The exact store always holds every row: it answers exact search, refines approximate
        # distances and is what save() writes. For normalising distances it holds unit rows,
        # so the raw embeddings are kept beside it (embeddings must round-trip unchanged).
        self._store = ExactIndex(self.embedding_dim, distance)
        self._raw = None if distance == "euclidean" else ExactIndex(self.embedding_dim, "euclidean")
        self._approximate: VectorIndex | None = None
        self._auto_kind = preferred_approximate_kind() if index == "auto" else None
        if "reduce_dim" in self.index_parameters:
            # The PCA graph learns its projection from the keyframes stored when it is built, so it
            # is built (FAISS only) once the map outgrows approximate_above, as auto does.
            if index not in ("auto", "faiss"):
                raise InputError(f"index_parameters reduce_dim needs index 'auto' or 'faiss' (FAISS PCA graph), not {index!r}")
            reduce_dim = int(self.index_parameters["reduce_dim"])
            if self.approximate_above + 1 < 2 * reduce_dim:
                raise InputError(f"reduce_dim {reduce_dim} needs approximate_above >= {2 * reduce_dim - 1} keyframes to fit its PCA")
            make_index("faiss-pca-hnsw", self.embedding_dim, distance, store=self._store, **self.index_parameters)  # checks now
            self._auto_kind = "faiss-pca-hnsw"
        elif index in _LIBRARY_KIND:
            self._approximate = make_index(_LIBRARY_KIND[index], self.embedding_dim, distance, **self.index_parameters)

    # ------------------------------------------------------------------ contents
    def __len__(self) -> int:
        return len(self.image_ids)

    @property
    def timestamps(self) -> np.ndarray:
        return self._timestamps[: len(self)]

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses (a view)."""
        return self._poses[: len(self)]

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame."""
        return self._poses[: len(self), :3, 3]

    @property
    def embeddings(self) -> np.ndarray:
        """(N, D) float32 embeddings as added (a read-only view, no copy)."""
        return (self._raw if self._raw is not None else self._store).vectors

    @property
    def index_kind(self) -> str:
        """The index answering searches now: exact, hnsw or faiss-hnsw."""
        return self._approximate.kind if self._approximate is not None else "exact"

    def row_of(self, image_id: str) -> int:
        """Row of a stored image id (KeyError if absent)."""
        return self._id_rows[image_id]

    def reserve(self, count: int) -> None:
        """Make room for ``count`` keyframes at once (saves the doubling copies of a big build)."""
        self._store.reserve(count)
        if self._raw is not None:
            self._raw.reserve(count)
        self._grow_rows(count)

    def _grow_rows(self, needed: int) -> None:
        if needed > len(self._timestamps):
            capacity = max(needed, 2 * len(self._timestamps))
            timestamps, poses = np.empty(capacity), np.empty((capacity, 4, 4))
            timestamps[: len(self)], poses[: len(self)] = self.timestamps, self.poses
            self._timestamps, self._poses = timestamps, poses

    def add(
        self, image_id: str, timestamp: float, pose: np.ndarray, embedding: np.ndarray, file_name: str = ""
    ) -> int:
        """Store one keyframe; returns its row. Ids are unique; the pose is camera-to-world 4x4."""
        return self.add_many([image_id], [timestamp], np.asarray(pose)[None], np.asarray(embedding)[None], [file_name])[0]

    def add_many(
        self,
        image_ids: Sequence[str],
        timestamps: Sequence[float],
        poses: np.ndarray,
        embeddings: np.ndarray,
        file_names: Sequence[str] | None = None,
    ) -> list[int]:
        """Store several keyframes in one go (one index insertion); returns their rows."""
        count = len(image_ids)
        file_names = [""] * count if file_names is None else list(file_names)
        embeddings = np.asarray(embeddings, dtype=np.float32)
        embeddings = embeddings.reshape(0, self.embedding_dim) if embeddings.size == 0 else embeddings
        poses = np.asarray(poses, dtype=np.float64)
        poses = poses.reshape(0, 4, 4) if poses.size == 0 else poses
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise InputError(f"poses must be 4x4 camera-to-world matrices, got shape {poses.shape[1:]}")
        if embeddings.ndim != 2:
            raise InputError(f"embeddings must be an (N, D) array, got shape {embeddings.shape}")
        if not (len(timestamps) == len(poses) == len(embeddings) == len(file_names) == count):
            raise InputError(
                f"add_many: {count} ids, {len(timestamps)} timestamps, {len(poses)} poses, "
                f"{len(embeddings)} embeddings and {len(file_names)} file names"
            )
        seen = set()
        checked_poses, stamps = [], []
        for image_id, stamp, pose in zip(image_ids, timestamps, poses):
            if not isinstance(image_id, str) or not image_id:
                raise InputError(f"image id must be a non-empty string, got {image_id!r}")
            if image_id in self._id_rows or image_id in seen:
                raise InputError(f"image id {image_id!r} is already in the map")
            seen.add(image_id)
            if not math.isfinite(float(stamp)):
                raise InputError(f"keyframe {image_id!r}: timestamp must be finite, got {stamp}")
            stamps.append(float(stamp))
            checked_poses.append(_check_pose(pose, f"keyframe {image_id!r}"))
        prepared = prepare_vectors(embeddings, self.embedding_dim, self.distance)  # refuses a wrong width / NaN
        first = len(self)
        self._grow_rows(first + count)
        if count:
            self._store._add_prepared(prepared)
            if self._raw is not None:
                self._raw.add(embeddings)
        for offset, (image_id, stamp, pose, name) in enumerate(zip(image_ids, stamps, checked_poses, file_names)):
            self._timestamps[first + offset] = stamp
            self._poses[first + offset] = pose
            self._id_rows[image_id] = first + offset
            self.image_ids.append(image_id)
            self.file_names.append(str(name))
        self._update_approximate(prepared, first)
        return list(range(first, first + count))

    def _update_approximate(self, prepared: np.ndarray, first: int) -> None:
        if self._approximate is not None:
            if len(prepared):
                self._approximate._add_prepared(prepared)
        elif self._auto_kind is not None and len(self) > self.approximate_above:
            # The map just outgrew exact search: build the graph over everything stored so far.
            extra = {"store": self._store} if self._auto_kind == "faiss-pca-hnsw" else {}
            self._approximate = make_index(self._auto_kind, self.embedding_dim, self.distance, **self.index_parameters, **extra)
            if hasattr(self._approximate, "reserve"):
                self._approximate.reserve(max(len(self), 1024))
            self._approximate._add_prepared(np.ascontiguousarray(self._store.vectors))

    # ------------------------------------------------------------------ search
    def search(self, embedding: np.ndarray, k: int = 1) -> list[MapMatch]:
        """The ``k`` nearest keyframes, nearest first, with exact distances in the model's units."""
        if k < 1:
            raise InputError(f"k must be at least 1, got {k}")
        if len(self) == 0:
            return []
        query = prepare_vectors(embedding, self.embedding_dim, self.distance)
        if len(query) != 1:
            raise InputError(f"search takes one embedding, got {len(query)}")
        if self._approximate is None:
            distances, rows = self._store._search_prepared(query, min(k, len(self)))
            distances, rows = distances[0], rows[0]
        else:
            _, found = self._approximate._search_prepared(query, min(k, len(self)))
            rows = found[0][found[0] >= 0]
            # Exact distances from the stored rows: the same numbers an exact search gives.
            distances = exact_distances(query[0], self._store.vectors[rows], self.distance)
            order = np.lexsort((rows, distances))
            distances, rows = distances[order], rows[order]
        return [MapMatch(int(row), self.image_ids[int(row)], float(d)) for row, d in zip(rows, distances)]

    # ------------------------------------------------------------------ files
    def _description(self) -> dict:
        approximate = self._approximate
        return {
            "format": MAP_FORMAT,
            "format_version": MAP_FORMAT_VERSION,
            "count": len(self),
            "embedding_dim": self.embedding_dim,
            "distance": self.distance,
            "index": {
                "requested": self.index_choice,
                "kind": self.index_kind,
                "file": approximate.file_name if approximate is not None else None,
                "parameters": approximate.parameters() if approximate is not None else dict(self.index_parameters),
                "approximate_above": self.approximate_above,
            },
            "files": {"keyframes": KEYFRAMES_FILE, "embeddings": EMBEDDINGS_FILE},
            "metadata": self.metadata,
        }

    def _keyframes_csv(self) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(KEYFRAME_COLUMNS)
        for row in range(len(self)):
            pose = self._poses[row]
            quaternion = rotation_to_quaternion(pose[:3, :3])
            # repr keeps every float bit: poses and timestamps round-trip exactly.
            numbers = [self._timestamps[row], *pose[:3, 3], *quaternion]
            writer.writerow([self.image_ids[row], *(repr(float(v)) for v in numbers), self.file_names[row]])
        return buffer.getvalue()

    def save(self, directory: str | os.PathLike) -> None:
        """Write the map into ``directory`` (replacing a previous map there) via a temporary sibling directory."""
        directory = Path(directory)
        try:
            description = json.dumps(self._description(), indent=2, allow_nan=False) + "\n"
        except (TypeError, ValueError) as error:
            raise InputError(f"map metadata is not JSON-serialisable ({error})") from None
        if directory.exists() and (not directory.is_dir() or (any(directory.iterdir()) and not (directory / MAP_FILE).is_file())):
            raise InputError(f"{directory}: exists and is not a keyframe map directory; refusing to replace it")
        directory.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".tmp", dir=directory.parent))
        try:
            atomic_write_text(staging / KEYFRAMES_FILE, self._keyframes_csv())
            buffer = io.BytesIO()
            np.save(buffer, np.ascontiguousarray(self.embeddings, dtype=np.float32), allow_pickle=False)
            atomic_write_bytes(staging / EMBEDDINGS_FILE, buffer.getvalue())
            if self._approximate is not None:
                self._approximate.save(staging / self._approximate.file_name)
            atomic_write_text(staging / MAP_FILE, description)
            os.chmod(staging, 0o777 & ~_umask())
            if directory.exists():
                retired = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", suffix=".old", dir=directory.parent))
                os.replace(directory, retired / "map")
                os.replace(staging, directory)
                shutil.rmtree(retired, ignore_errors=True)
            else:
                os.replace(staging, directory)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise

    @classmethod
    def load(cls, directory: str | os.PathLike, index: str | None = None) -> KeyframeMap:
        """Read a saved map. ``index=None`` keeps the saved index (its file is loaded); another choice rebuilds."""
        directory = Path(directory)
        if not directory.is_dir():
            raise FormatError(directory, "keyframe map directory not found")
        description = _read_description(directory / MAP_FILE)
        ids, stamps, poses, names = _read_keyframes(directory / KEYFRAMES_FILE)
        embeddings = _read_embeddings(directory / EMBEDDINGS_FILE, description["embedding_dim"])
        count = description["count"]
        if len(ids) != count:
            raise FormatError(directory / KEYFRAMES_FILE, f"{len(ids)} keyframe rows, but {MAP_FILE} says {count}")
        if len(embeddings) != count:
            raise FormatError(directory / EMBEDDINGS_FILE, f"{len(embeddings)} embedding rows, but {KEYFRAMES_FILE} has {count} keyframes")
        saved = description["index"]
        choice = saved["requested"] if index is None else index
        parameters = {key: value for key, value in saved.get("parameters", {}).items() if key in _PARAMETER_NAMES}
        # Build without the approximate index first; attach the saved one when it is kept.
        keep_saved = index is None and saved["kind"] in APPROXIMATE_KINDS
        keyframe_map = cls(
            description["embedding_dim"],
            description["distance"],
            "exact" if keep_saved else choice,
            saved["approximate_above"],
            description["metadata"],
            None if keep_saved else parameters,
        )
        keyframe_map.index_choice, keyframe_map.index_parameters = choice, parameters
        try:
            keyframe_map.reserve(count)
            keyframe_map.add_many(ids, stamps, poses, embeddings, names)
        except InputError as error:
            raise FormatError(directory / KEYFRAMES_FILE, str(error)) from None
        if keep_saved:
            keyframe_map._approximate = _read_index(directory, saved, keyframe_map)
        return keyframe_map


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _read_description(path: Path) -> dict:
    if not path.is_file():
        raise FormatError(path, "missing: not a keyframe map directory")
    try:
        description = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise FormatError(path, f"not valid JSON ({error})") from None
    if not isinstance(description, dict) or description.get("format") != MAP_FORMAT:
        raise FormatError(path, f"not a keyframe map description (field format is not {MAP_FORMAT!r})")
    if description.get("format_version") != MAP_FORMAT_VERSION:
        raise FormatError(path, f"format_version {description.get('format_version')!r}; this runtime reads version {MAP_FORMAT_VERSION}")
    for field, kind in (("count", int), ("embedding_dim", int), ("distance", str), ("index", dict), ("metadata", dict)):
        if not isinstance(description.get(field), kind) or isinstance(description.get(field), bool):
            raise FormatError(path, f"field {field}: expected {kind.__name__}, got {description.get(field)!r}")
    if description["distance"] not in DISTANCES:
        raise FormatError(path, f"field distance: {description['distance']!r} is not one of {', '.join(DISTANCES)}")
    if description["count"] < 0 or description["embedding_dim"] < 1:
        raise FormatError(path, "fields count / embedding_dim: expected a count >= 0 and a dimension >= 1")
    index = description["index"]
    if index.get("requested") not in INDEX_CHOICES or index.get("kind") not in ("exact", *APPROXIMATE_KINDS):
        raise FormatError(path, f"field index: requested {index.get('requested')!r} / kind {index.get('kind')!r} unknown")
    if not isinstance(index.get("approximate_above"), int) or not isinstance(index.get("parameters", {}), dict):
        raise FormatError(path, "field index: approximate_above must be an integer and parameters an object")
    return description


def _read_keyframes(path: Path) -> tuple[list[str], list[float], np.ndarray, list[str]]:
    if not path.is_file():
        raise FormatError(path, "missing keyframes file")
    ids, stamps, poses, names = [], [], [], []
    with path.open(newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None or tuple(column.strip() for column in header) != KEYFRAME_COLUMNS:
            raise FormatError(path, f"header must be {','.join(KEYFRAME_COLUMNS)}", 1)
        for row in reader:
            line = reader.line_num
            if not row:
                continue
            if len(row) != len(KEYFRAME_COLUMNS):
                raise FormatError(path, f"expected {len(KEYFRAME_COLUMNS)} fields, found {len(row)}", line)
            try:
                numbers = [float(value) for value in row[1:9]]
            except ValueError:
                raise FormatError(path, f"non-numeric timestamp / pose in {row[1:9]}", line) from None
            if not all(math.isfinite(value) for value in numbers):
                raise FormatError(path, "timestamp and pose values must be finite", line)
            quaternion = np.asarray(numbers[4:8])
            if abs(np.linalg.norm(quaternion) - 1.0) > 1e-6:
                raise FormatError(path, f"quaternion norm {np.linalg.norm(quaternion):.9f}; expected a unit qx qy qz qw", line)
            pose = np.eye(4)
            pose[:3, :3] = quaternion_to_rotation(quaternion)
            pose[:3, 3] = numbers[1:4]
            ids.append(row[0])
            stamps.append(numbers[0])
            poses.append(pose)
            names.append(row[9])
    return ids, stamps, np.asarray(poses).reshape(-1, 4, 4), names


def _read_embeddings(path: Path, dim: int) -> np.ndarray:
    if not path.is_file():
        raise FormatError(path, "missing embeddings file")
    try:
        embeddings = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise FormatError(path, f"not a readable .npy array ({error})") from None
    if embeddings.dtype != np.float32 or embeddings.ndim != 2 or embeddings.shape[1] != dim:
        raise FormatError(path, f"expected float32 (N, {dim}) embeddings, found {embeddings.dtype} {embeddings.shape}")
    return embeddings


def _read_index(directory: Path, saved: dict, keyframe_map: KeyframeMap) -> VectorIndex:
    name = saved.get("file")
    expected = _INDEX_FILES[saved["kind"]]
    if name != expected:
        raise FormatError(directory / MAP_FILE, f"field index.file: expected {expected!r} for a {saved['kind']} index, got {name!r}")
    path = directory / name
    if not path.is_file():
        raise FormatError(path, f"missing: {MAP_FILE} says the map has a {saved['kind']} index")
    try:
        parameters = {key: value for key, value in saved.get("parameters", {}).items() if key in _PARAMETER_NAMES}
        if saved["kind"] == "faiss-pca-hnsw":
            parameters["store"] = keyframe_map._store
        index = load_index(saved["kind"], path, keyframe_map.embedding_dim, keyframe_map.distance, **parameters)
    except (RuntimeError, ValueError, TypeError) as error:  # the libraries' own complaints about a bad file
        raise FormatError(path, f"not a readable {saved['kind']} index ({error})") from None
    if len(index) != len(keyframe_map):
        raise FormatError(path, f"index holds {len(index)} vectors, the map {len(keyframe_map)} keyframes")
    if len(keyframe_map) and not _index_holds_embeddings(index, keyframe_map._store.vectors):
        raise FormatError(path, f"index vectors differ from {EMBEDDINGS_FILE} (built from another map?)")
    return index


def _index_holds_embeddings(index: VectorIndex, stored: np.ndarray) -> bool:
    """The first and last stored vectors must be the index's rows 0 and n-1 (cheap consistency check)."""
    rows = [0, len(stored) - 1]
    if isinstance(index, FaissPcaHnswIndex):
        reduced, projected = index.reduced_rows(rows)
        return reduced.shape == projected.shape and np.allclose(reduced, projected, atol=1e-4)
    if index.kind == "hnsw":
        vectors = np.asarray(index._index.get_items(rows), dtype=np.float32)
    else:
        vectors = np.stack([index._index.reconstruct(row) for row in rows])
    return vectors.shape == (2, stored.shape[1]) and np.allclose(vectors, stored[rows], atol=1e-6)
