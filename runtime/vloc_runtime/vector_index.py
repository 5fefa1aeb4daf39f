"""Nearest-neighbour search over place embeddings: exact (numpy), FAISS and hnswlib behind one interface.

Every backend answers in the Siamese model's own distance units (``vloc_runtime.embedding.DISTANCES``):

- ``euclidean``: |a - b| (not squared);
- ``l2_euclidean``: |a/|a| - b/|b||;
- ``cosine``: 1 - a.b / (|a| |b|).

Vectors are stored as float32; for ``l2_euclidean`` and ``cosine`` they are normalised to unit
length on the way in, so each backend only ever sees squared L2 (``euclidean``,
``l2_euclidean``) or inner product (``cosine``) on float32 rows.

Backends (``make_index(kind, ...)``):

- ``exact``: a capacity-doubling float32 buffer (amortised O(1) append, never re-stacked per
  query) searched with one BLAS product, ``|q|^2 - 2 X q + |x|^2``; the best ``k + 16``
  candidates of that float32 expansion are re-ranked with directly computed float64
  differences, so near-duplicates (distance ~ 0, where the expansion cancels) get exact
  distances and order.
- ``faiss-flat``: FAISS ``IndexFlatL2`` / ``IndexFlatIP`` (exact).
- ``faiss-hnsw``: FAISS ``IndexHNSWFlat`` (approximate graph search).
- ``hnsw``: hnswlib (approximate graph search; space ``l2`` or ``ip``), grown with
  ``resize_index`` (capacity doubling) and ``add_items``.
- ``faiss-pca-hnsw``: the FAISS graph over a PCA projection to ``reduce_dim`` dimensions
  (``IndexPreTransform(PCAMatrix, IndexHNSWFlat)``, PCA fitted on the first batch added), whose
  best ``candidates`` rows are re-ranked exactly on the full vectors of an :class:`ExactIndex`
  (its own, or the caller's ``store``). Sigmoid embeddings of a Linear(512, 1000) head have far
  fewer than 1000 effective dimensions, so the graph works in ~10x fewer.

The optional packages (``pip install vloc-runtime[index]``) are imported only when a backend
needing them is made; a missing one raises :class:`MissingDependencyError` naming the extra.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

from vloc_runtime.errors import InputError, MissingDependencyError

DISTANCES = ("euclidean", "l2_euclidean", "cosine")
INDEX_KINDS = ("exact", "faiss-flat", "faiss-hnsw", "faiss-pca-hnsw", "hnsw")
APPROXIMATE_KINDS = ("hnsw", "faiss-hnsw", "faiss-pca-hnsw")
INDEX_EXTRA = "pip install vloc-runtime[index]"

# HNSW defaults: chosen with scripts/bench_index.py (docs/keyframe_map.md has the table).
HNSW_M = 32
HNSW_EF_CONSTRUCTION = 100
HNSW_EF_SEARCH = 64
# hnswlib left some rows of structured (flight-like) embeddings unreachable at ef_construction 100
# (revisit recall@1 0.89-0.96 at 10k whatever ef_search); 400 gave 1.000 (docs/keyframe_map.md).
HNSWLIB_EF_CONSTRUCTION = 400

PCA_CANDIDATES = 32  # rows of the reduced-space search re-ranked on the full vectors

# The exact backend re-ranks this many candidates beyond k with float64 differences.
_RERANK_MARGIN = 16


def import_optional(module: str, feature: str) -> Any:
    """Import an optional package of the ``index`` extra, or say how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(
            f"{feature} needs the {module!r} package, which is not installed: {INDEX_EXTRA}"
        ) from None


def installed(module: str) -> bool:
    """Whether an optional package can be imported (without importing it)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def check_distance(distance: str) -> str:
    if distance not in DISTANCES:
        raise InputError(f"unknown embedding distance {distance!r}; choose from {', '.join(DISTANCES)}")
    return distance


def prepare_vectors(vectors: np.ndarray, dim: int, distance: str) -> np.ndarray:
    """(n, dim) C-contiguous float32, unit rows for ``l2_euclidean`` / ``cosine``; refuses a wrong width."""
    array = np.asarray(vectors, dtype=np.float32)
    if array.ndim == 1:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != dim:
        raise InputError(f"embedding of shape {np.shape(vectors)} does not match the index's dimension {dim}")
    if not np.all(np.isfinite(array)):
        raise InputError("embedding contains NaN or infinite values")
    if distance in ("l2_euclidean", "cosine"):
        norms = np.linalg.norm(array, axis=1, keepdims=True)
        array = array / np.maximum(norms, 1e-12)
    return np.ascontiguousarray(array, dtype=np.float32)


def exact_distances(query: np.ndarray, rows: np.ndarray, distance: str) -> np.ndarray:
    """Model-unit distances of one prepared query (D,) to prepared ``rows`` (n, D), in float64 differences."""
    query64 = np.asarray(query, dtype=np.float64).reshape(1, -1)
    rows64 = np.asarray(rows, dtype=np.float64).reshape(-1, query64.shape[1])
    # Row-wise sums (not a BLAS product): each row's value does not depend on which other rows came along.
    if distance == "cosine":
        return 1.0 - (rows64 * query64).sum(axis=1)
    return np.sqrt(((rows64 - query64) ** 2).sum(axis=1))


def _metric_to_distance(values: np.ndarray, distance: str, space: str) -> np.ndarray:
    """Backend scores to model units: squared L2 -> sqrt; inner product -> 1 - ip; hnswlib 'ip' is 1 - ip already."""
    values = np.asarray(values, dtype=np.float64)
    if distance == "cosine":
        return values if space == "hnsw-ip" else 1.0 - values
    return np.sqrt(np.maximum(values, 0.0))


class VectorIndex(ABC):
    """Rows numbered 0..n-1 in insertion order; ``search`` returns (distances, indices), nearest first."""

    kind: str = ""
    approximate: bool = False
    file_name: str | None = None  # the index file in a saved map, None when nothing is saved

    def __init__(self, dim: int, distance: str = "euclidean"):
        if int(dim) < 1:
            raise InputError(f"embedding dimension must be positive, got {dim}")
        self.dim = int(dim)
        self.distance = check_distance(distance)

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def _add_prepared(self, vectors: np.ndarray) -> None: ...

    @abstractmethod
    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]: ...

    def add(self, vectors: np.ndarray) -> None:
        """Append (n, dim) or (dim,) vectors; they get the next row numbers."""
        prepared = prepare_vectors(vectors, self.dim, self.distance)
        if len(prepared):
            self._add_prepared(prepared)

    def search(self, queries: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(Q, k') float64 distances and int64 row indices, k' = min(k, len); nearest first."""
        if k < 1:
            raise InputError(f"k must be at least 1, got {k}")
        prepared = prepare_vectors(queries, self.dim, self.distance)
        k = min(int(k), len(self))
        if k == 0:
            return np.zeros((len(prepared), 0)), np.zeros((len(prepared), 0), dtype=np.int64)
        return self._search_prepared(prepared, k)

    def parameters(self) -> dict[str, Any]:
        """The settings a saved map records to rebuild or reload this index."""
        return {}

    def save(self, path: str | os.PathLike) -> None:
        raise InputError(f"the {self.kind} index has no file of its own")

    def memory_bytes(self) -> int:
        """Bytes held by the index's own storage (vectors + graph), as far as the library reports it."""
        return 0


class ExactIndex(VectorIndex):
    """Brute force over a growable float32 buffer (capacity doubling, so appends are amortised O(1))."""

    kind = "exact"

    def __init__(self, dim: int, distance: str = "euclidean", capacity: int = 1024):
        super().__init__(dim, distance)
        self._data = np.empty((max(int(capacity), 1), self.dim), dtype=np.float32)
        self._squared_norms = np.empty(len(self._data), dtype=np.float32)
        self._count = 0

    def __len__(self) -> int:
        return self._count

    @classmethod
    def adopt(cls, vectors: np.ndarray, distance: str = "euclidean") -> ExactIndex:
        """An index over an existing (n, dim) float32 C-contiguous array of prepared rows, without copying it."""
        array = np.asarray(vectors)
        if array.dtype != np.float32 or array.ndim != 2 or not array.flags.c_contiguous:
            raise InputError("adopt needs a C-contiguous float32 (n, dim) array")
        if distance != "euclidean" and not np.allclose(np.linalg.norm(array[:100], axis=1), 1.0, atol=1e-4):
            raise InputError(f"adopt with distance {distance!r} needs unit rows (prepare_vectors)")
        index = cls(array.shape[1], distance, capacity=1)
        index._data, index._count = array, len(array)
        index._squared_norms = np.einsum("ij,ij->i", array, array)
        return index

    @property
    def vectors(self) -> np.ndarray:
        """(n, dim) read-only view of the stored (prepared) rows; no copy."""
        view = self._data[: self._count]
        view.flags.writeable = False
        return view

    def reserve(self, capacity: int) -> None:
        """Grow the buffer to hold at least ``capacity`` rows (one copy now instead of several later)."""
        if capacity > len(self._data):
            grown = np.empty((int(capacity), self.dim), dtype=np.float32)
            grown[: self._count] = self._data[: self._count]
            norms = np.empty(int(capacity), dtype=np.float32)
            norms[: self._count] = self._squared_norms[: self._count]
            self._data, self._squared_norms = grown, norms

    def _add_prepared(self, vectors: np.ndarray) -> None:
        needed = self._count + len(vectors)
        if needed > len(self._data):
            self.reserve(max(needed, 2 * len(self._data)))
        self._data[self._count : needed] = vectors
        self._squared_norms[self._count : needed] = np.einsum("ij,ij->i", vectors, vectors)
        self._count = needed

    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        stored = self._data[: self._count]
        products = queries @ stored.T  # (Q, n) float32, one BLAS call
        if self.distance == "cosine":
            scores = -products  # smaller is nearer
        else:
            scores = self._squared_norms[: self._count][None, :] - 2.0 * products
        candidates = min(self._count, k + _RERANK_MARGIN)
        if candidates < self._count:
            shortlist = np.argpartition(scores, candidates - 1, axis=1)[:, :candidates]
        else:
            shortlist = np.broadcast_to(np.arange(self._count), (len(queries), self._count))
        distances = np.empty((len(queries), k))
        indices = np.empty((len(queries), k), dtype=np.int64)
        for row, query in enumerate(queries):
            exact = exact_distances(query, stored[shortlist[row]], self.distance)
            order = np.lexsort((shortlist[row], exact))[:k]  # ties: the earlier row first
            distances[row], indices[row] = exact[order], shortlist[row][order]
        return distances, indices

    def memory_bytes(self) -> int:
        return int(self._data.nbytes + self._squared_norms.nbytes)


class FaissFlatIndex(VectorIndex):
    """FAISS exact search: ``IndexFlatL2`` (euclidean, l2_euclidean) or ``IndexFlatIP`` on unit vectors (cosine)."""

    kind = "faiss-flat"
    file_name = "index.faiss"

    def __init__(self, dim: int, distance: str = "euclidean", threads: int = 1):
        super().__init__(dim, distance)
        self._faiss = import_optional("faiss", "the FAISS keyframe index")
        self.threads = int(threads)
        self._index = self._new_index()

    def _new_index(self):
        if self.distance == "cosine":
            return self._faiss.IndexFlatIP(self.dim)
        return self._faiss.IndexFlatL2(self.dim)

    def __len__(self) -> int:
        return int(self._index.ntotal)

    def _threads(self) -> None:
        if self.threads > 0:
            self._faiss.omp_set_num_threads(self.threads)

    def _add_prepared(self, vectors: np.ndarray) -> None:
        self._threads()
        self._index.add(vectors)

    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self._threads()
        scores, indices = self._index.search(queries, k)
        return _metric_to_distance(scores, self.distance, "faiss"), indices.astype(np.int64)

    def parameters(self) -> dict[str, Any]:
        return {"threads": self.threads}

    def save(self, path: str | os.PathLike) -> None:
        self._faiss.write_index(self._index, str(path))

    @classmethod
    def load(cls, path: str | os.PathLike, dim: int, distance: str, **parameters: Any) -> FaissFlatIndex:
        index = cls(dim, distance, threads=int(parameters.get("threads", 1)))
        index._index = index._faiss.read_index(str(path))
        return index

    def memory_bytes(self) -> int:
        return int(self._index.ntotal) * self.dim * 4


class FaissHnswIndex(FaissFlatIndex):
    """FAISS ``IndexHNSWFlat`` (approximate): ``M`` links per node, ``ef_construction`` / ``ef_search`` beams."""

    kind = "faiss-hnsw"
    approximate = True

    def __init__(
        self,
        dim: int,
        distance: str = "euclidean",
        M: int = HNSW_M,  # noqa: N803 (the HNSW paper's name)
        ef_construction: int = HNSW_EF_CONSTRUCTION,
        ef_search: int = HNSW_EF_SEARCH,
        threads: int = 1,
    ):
        self.M, self.ef_construction, self.ef_search = int(M), int(ef_construction), int(ef_search)
        if min(self.M, self.ef_construction, self.ef_search) < 1:
            raise InputError(f"HNSW parameters must be positive: M={M}, ef_construction={ef_construction}, ef_search={ef_search}")
        super().__init__(dim, distance, threads)

    def _new_index(self):
        metric = self._faiss.METRIC_INNER_PRODUCT if self.distance == "cosine" else self._faiss.METRIC_L2
        index = self._faiss.IndexHNSWFlat(self.dim, self.M, metric)
        index.hnsw.efConstruction = self.ef_construction
        index.hnsw.efSearch = self.ef_search
        return index

    def set_ef_search(self, ef_search: int) -> None:
        self.ef_search = int(ef_search)
        self._index.hnsw.efSearch = self.ef_search

    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self._index.hnsw.efSearch = max(self.ef_search, k)
        return super()._search_prepared(queries, k)

    def parameters(self) -> dict[str, Any]:
        return {"M": self.M, "ef_construction": self.ef_construction, "ef_search": self.ef_search, "threads": self.threads}

    @classmethod
    def load(cls, path: str | os.PathLike, dim: int, distance: str, **parameters: Any) -> FaissHnswIndex:
        index = cls(dim, distance, **_hnsw_parameters(parameters))
        index._index = index._faiss.read_index(str(path))
        index._index.hnsw.efSearch = index.ef_search
        return index

    def memory_bytes(self) -> int:
        # vectors + level-0 links (2M ints per node) + upper levels (~ M ints per node / ln M, small)
        return int(self._index.ntotal) * (self.dim * 4 + 2 * self.M * 4 + self.M * 4 // 2)


class FaissPcaHnswIndex(FaissHnswIndex):
    """FAISS HNSW over a PCA projection, re-ranked exactly on the full vectors (see the module docstring).

    ``store``: an :class:`ExactIndex` the caller fills with the same prepared rows first (a
    keyframe map's own store; no second copy). Without one the index keeps its own copy.
    """

    kind = "faiss-pca-hnsw"

    def __init__(
        self,
        dim: int,
        distance: str = "euclidean",
        reduce_dim: int = 128,
        candidates: int = PCA_CANDIDATES,
        M: int = HNSW_M,  # noqa: N803 (the HNSW paper's name)
        ef_construction: int = HNSW_EF_CONSTRUCTION,
        ef_search: int = HNSW_EF_SEARCH,
        threads: int = 1,
        store: ExactIndex | None = None,
    ):
        self.reduce_dim, self.candidates = int(reduce_dim), int(candidates)
        if not 1 <= self.reduce_dim <= int(dim) or self.candidates < 1:
            raise InputError(f"reduce_dim must be in [1, {dim}] and candidates positive, got {reduce_dim} and {candidates}")
        self._own_store = store is None
        self.store = ExactIndex(dim, distance) if store is None else store
        super().__init__(dim, distance, M, ef_construction, ef_search, threads)

    def _new_index(self):
        projection = self._faiss.PCAMatrix(self.dim, self.reduce_dim)
        graph = self._faiss.IndexHNSWFlat(self.reduce_dim, self.M, self._faiss.METRIC_L2)
        graph.hnsw.efConstruction = self.ef_construction
        graph.hnsw.efSearch = self.ef_search
        index = self._faiss.IndexPreTransform(projection, graph)
        # The Python proxies own the two parts (faiss's wrapper also keeps them referenced from the
        # pre-transform); own_fields stays False so C++ never frees them a second time.
        self._parts = (projection, graph)
        return index

    def _hnsw(self):
        return self._faiss.downcast_index(self._index.index).hnsw

    def set_ef_search(self, ef_search: int) -> None:
        self.ef_search = int(ef_search)
        self._hnsw().efSearch = self.ef_search

    def _add_prepared(self, vectors: np.ndarray) -> None:
        self._threads()
        if not self._index.is_trained:
            if len(vectors) < 2 * self.reduce_dim:
                raise InputError(
                    f"the PCA index learns its projection from its first batch: {len(vectors)} vectors given, "
                    f"at least {2 * self.reduce_dim} needed for reduce_dim {self.reduce_dim}"
                )
            sample = vectors if len(vectors) <= 100000 else vectors[np.linspace(0, len(vectors) - 1, 100000).astype(int)]
            self._index.train(np.ascontiguousarray(sample))
        if self._own_store:
            self.store._add_prepared(vectors)
        self._index.add(vectors)

    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        self._threads()
        wanted = min(max(k, self.candidates), len(self))
        self._hnsw().efSearch = max(self.ef_search, wanted)
        _, shortlist = self._index.search(queries, wanted)
        stored = self.store.vectors
        distances = np.full((len(queries), k), np.inf)
        indices = np.full((len(queries), k), -1, dtype=np.int64)
        for row, query in enumerate(queries):
            rows = shortlist[row][shortlist[row] >= 0]
            exact = exact_distances(query, stored[rows], self.distance)
            order = np.lexsort((rows, exact))[:k]
            distances[row, : len(order)], indices[row, : len(order)] = exact[order], rows[order]
        return distances, indices

    def parameters(self) -> dict[str, Any]:
        return {**super().parameters(), "reduce_dim": self.reduce_dim, "candidates": self.candidates}

    @classmethod
    def load(
        cls, path: str | os.PathLike, dim: int, distance: str, store: ExactIndex | None = None, **parameters: Any
    ) -> FaissPcaHnswIndex:
        settings = _hnsw_parameters(parameters)
        index = cls(dim, distance, int(parameters.get("reduce_dim", 128)), int(parameters.get("candidates", PCA_CANDIDATES)), store=store, **settings)
        index._index = index._faiss.read_index(str(path))  # owns its parts (read_index sets own_fields)
        index._parts = ()
        index._hnsw().efSearch = index.ef_search
        return index

    def reduced_rows(self, rows: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(the graph's stored reduced vectors, the projection of the store's full rows) for a consistency check."""
        projection = self._faiss.downcast_VectorTransform(self._index.chain.at(0))
        graph = self._faiss.downcast_index(self._index.index)
        stored = np.stack([graph.reconstruct(int(row)) for row in rows])
        return stored, projection.apply(np.ascontiguousarray(self.store.vectors[rows]))

    def memory_bytes(self) -> int:
        graph = int(self._index.ntotal) * (self.reduce_dim * 4 + 2 * self.M * 4 + self.M * 4 // 2)
        return graph + (self.store.memory_bytes() if self._own_store else 0)


class HnswlibIndex(VectorIndex):
    """hnswlib graph index (approximate): space ``l2`` (squared, answered as its square root) or ``ip`` (cosine)."""

    kind = "hnsw"
    approximate = True
    file_name = "index.hnsw"

    def __init__(
        self,
        dim: int,
        distance: str = "euclidean",
        M: int = HNSW_M,  # noqa: N803 (the HNSW paper's name)
        ef_construction: int = HNSWLIB_EF_CONSTRUCTION,
        ef_search: int = HNSW_EF_SEARCH,
        threads: int = 1,
        capacity: int = 1024,
        seed: int = 100,
    ):
        super().__init__(dim, distance)
        self._hnswlib = import_optional("hnswlib", "the hnswlib keyframe index")
        self.M, self.ef_construction, self.ef_search = int(M), int(ef_construction), int(ef_search)
        if min(self.M, self.ef_construction, self.ef_search) < 1:
            raise InputError(f"HNSW parameters must be positive: M={M}, ef_construction={ef_construction}, ef_search={ef_search}")
        self.threads, self.seed = int(threads), int(seed)
        self._space = "ip" if distance == "cosine" else "l2"
        self._index = self._hnswlib.Index(space=self._space, dim=self.dim)
        self._index.init_index(
            max_elements=max(int(capacity), 1), M=self.M, ef_construction=self.ef_construction, random_seed=self.seed
        )
        self._index.set_ef(self.ef_search)

    def __len__(self) -> int:
        return int(self._index.get_current_count())

    def reserve(self, capacity: int) -> None:
        if capacity > self._index.get_max_elements():
            self._index.resize_index(int(capacity))

    def set_ef_search(self, ef_search: int) -> None:
        self.ef_search = int(ef_search)
        self._index.set_ef(self.ef_search)

    def _add_prepared(self, vectors: np.ndarray) -> None:
        count = len(self)
        needed = count + len(vectors)
        if needed > self._index.get_max_elements():
            self._index.resize_index(max(needed, 2 * self._index.get_max_elements()))
        # threads=1 inserts in order: the same graph on every run (more threads are faster, not reproducible).
        self._index.add_items(vectors, np.arange(count, needed), num_threads=self.threads)

    def _search_prepared(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self.ef_search < k:
            self._index.set_ef(k)
        labels, scores = self._index.knn_query(queries, k=k, num_threads=self.threads)
        if self.ef_search < k:
            self._index.set_ef(self.ef_search)
        return _metric_to_distance(scores, self.distance, f"hnsw-{self._space}"), labels.astype(np.int64)

    def parameters(self) -> dict[str, Any]:
        return {
            "M": self.M,
            "ef_construction": self.ef_construction,
            "ef_search": self.ef_search,
            "threads": self.threads,
            "seed": self.seed,
        }

    def save(self, path: str | os.PathLike) -> None:
        self._index.save_index(str(path))

    @classmethod
    def load(cls, path: str | os.PathLike, dim: int, distance: str, **parameters: Any) -> HnswlibIndex:
        settings = _hnsw_parameters(parameters)
        index = cls(dim, distance, capacity=1, seed=int(parameters.get("seed", 100)), **settings)
        index._index = index._hnswlib.Index(space=index._space, dim=index.dim)
        index._index.load_index(str(path))
        index._index.set_ef(index.ef_search)
        return index

    def memory_bytes(self) -> int:
        # hnswlib's level-0 block: per element the vector, 2M links + a count, and a label.
        per_element = self.dim * 4 + (2 * self.M + 1) * 4 + 8
        return int(self._index.get_max_elements()) * per_element


def _hnsw_parameters(parameters: dict[str, Any]) -> dict[str, int]:
    return {
        name: int(parameters[name])
        for name in ("M", "ef_construction", "ef_search", "threads")
        if parameters.get(name) is not None
    }


_BACKENDS: dict[str, type[VectorIndex]] = {
    "exact": ExactIndex,
    "faiss-flat": FaissFlatIndex,
    "faiss-hnsw": FaissHnswIndex,
    "faiss-pca-hnsw": FaissPcaHnswIndex,
    "hnsw": HnswlibIndex,
}


def index_class(kind: str) -> type[VectorIndex]:
    if kind not in _BACKENDS:
        raise InputError(f"unknown vector index {kind!r}; choose from {', '.join(INDEX_KINDS)}")
    return _BACKENDS[kind]


def make_index(kind: str, dim: int, distance: str = "euclidean", **parameters: Any) -> VectorIndex:
    """A new empty index of ``kind`` (``INDEX_KINDS``); ``parameters`` are the backend's keyword arguments."""
    return index_class(kind)(dim, distance, **parameters)


def load_index(kind: str, path: str | os.PathLike, dim: int, distance: str, **parameters: Any) -> VectorIndex:
    """An index saved by ``VectorIndex.save`` (FAISS / hnswlib backends)."""
    cls = index_class(kind)
    if not hasattr(cls, "load"):
        raise InputError(f"the {kind} index has no file of its own")
    return cls.load(Path(path), dim, distance, **parameters)


def preferred_approximate_kind() -> str | None:
    """The approximate backend ``auto`` picks: FAISS first (higher recall on structured embeddings at similar
    latency in scripts/bench_index.py, docs/keyframe_map.md), then hnswlib."""
    if installed("faiss"):
        return "faiss-hnsw"
    if installed("hnswlib"):
        return "hnsw"
    return None
