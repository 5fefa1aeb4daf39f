"""vloc_runtime.vector_index: exact search against float64 brute force; FAISS / hnswlib agree with it."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from vloc_runtime.embedding import embedding_distance
from vloc_runtime.errors import InputError, MissingDependencyError
from vloc_runtime.vector_index import ExactIndex, make_index, preferred_approximate_kind

DISTANCES = ("euclidean", "l2_euclidean", "cosine")


def random_embeddings(count: int, dim: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((count, dim), dtype=np.float32)


def structured_embeddings(count: int, dim: int, seed: int) -> np.ndarray:
    """Sigmoid outputs of a few clusters along smooth paths: near-duplicates, as a flight's keyframes are."""
    rng = np.random.default_rng(seed)
    latent = np.cumsum(rng.normal(0, 0.15, (count, 4)), axis=0) + rng.integers(0, 5, (count, 1)) * 3.0
    decoder = rng.normal(0, 1.0, (4, dim))
    return (1.0 / (1.0 + np.exp(-(latent @ decoder + rng.normal(0, 0.05, (count, dim)))))).astype(np.float32)


def brute_force(queries: np.ndarray, rows: np.ndarray, distance: str, k: int) -> tuple[np.ndarray, np.ndarray]:
    distances = np.stack([embedding_distance(query, rows, distance) for query in queries])
    order = np.argsort(distances, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(distances, order, axis=1), order


@pytest.mark.parametrize("distance", DISTANCES)
def test_exact_index_equals_float64_brute_force(distance: str) -> None:
    rows = random_embeddings(300, 24, 0)
    queries = np.vstack([rows[:5] + 0.01, random_embeddings(5, 24, 1)])
    index = ExactIndex(24, distance, capacity=1)
    for row in rows:  # one at a time, through several capacity doublings
        index.add(row)
    distances, found = index.search(queries, k=7)
    expected_distances, expected = brute_force(queries, rows, distance, 7)
    assert np.array_equal(found, expected)
    assert np.allclose(distances, expected_distances, rtol=1e-5, atol=1e-6)


def test_exact_index_gives_zero_for_a_stored_vector_despite_the_float32_expansion() -> None:
    """|q|^2 - 2qx + |x|^2 cancels to ~1e-5 for 1000-d sigmoid rows; the float64 re-rank gives exactly 0."""
    rows = random_embeddings(50, 1000, 2)
    index = ExactIndex(1000)
    index.add(rows)
    distances, found = index.search(rows[17], k=2)
    assert found[0, 0] == 17 and distances[0, 0] == 0.0 and distances[0, 1] > 1.0


def test_exact_index_grows_by_doubling_not_per_row() -> None:
    index = ExactIndex(8, capacity=1)
    buffers = set()
    for row in random_embeddings(5000, 8, 3):
        index.add(row)
        buffers.add(len(index._data))
    assert len(index) == 5000 and len(buffers) == 14  # 1, 2, 4, ..., 8192
    assert np.array_equal(index.vectors, random_embeddings(5000, 8, 3))
    assert not index.vectors.flags.writeable


def test_inputs_are_refused() -> None:
    index = ExactIndex(4)
    with pytest.raises(InputError, match="dimension 4"):
        index.add(np.zeros(5))
    with pytest.raises(InputError, match="NaN"):
        index.add(np.array([0, np.nan, 0, 0]))
    with pytest.raises(InputError, match="unknown embedding distance"):
        ExactIndex(4, "manhattan")
    with pytest.raises(InputError, match="unknown vector index"):
        make_index("annoy", 4)
    assert index.search(np.zeros(4), k=3)[1].shape == (1, 0)  # empty index: no rows


@pytest.mark.parametrize("kind", ["faiss-flat", "faiss-hnsw", "hnsw"])
@pytest.mark.parametrize("distance", DISTANCES)
@pytest.mark.parametrize("data", ["random", "structured"])
def test_faiss_and_hnswlib_return_the_exact_top1_on_a_small_map(kind: str, distance: str, data: str) -> None:
    pytest.importorskip("faiss" if kind.startswith("faiss") else "hnswlib")
    make = random_embeddings if data == "random" else structured_embeddings
    rows = make(400, 32, 4)
    rng = np.random.default_rng(5)
    revisits = rows[rng.choice(len(rows), 20, replace=False)] + rng.normal(0, 0.02, (20, 32)).astype(np.float32)
    queries = np.vstack([revisits, make(20, 32, 6)])
    exact = ExactIndex(32, distance)
    exact.add(rows)
    parameters = {} if kind == "faiss-flat" else {"ef_search": 128}
    index = make_index(kind, 32, distance, **parameters)
    for start in range(0, len(rows), 64):  # incremental adds (hnswlib resizes past its first capacity)
        index.add(rows[start : start + 64])
    assert len(index) == len(rows)
    exact_distances, exact_rows = exact.search(queries, 1)
    distances, found = index.search(queries, 1)
    assert np.array_equal(found[:, 0], exact_rows[:, 0])
    assert np.allclose(distances[:, 0], exact_distances[:, 0], rtol=1e-4, atol=1e-5)


def test_missing_extra_names_the_pip_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "faiss", None)  # import faiss -> ImportError
    monkeypatch.setitem(sys.modules, "hnswlib", None)
    for kind in ("faiss-flat", "faiss-hnsw", "hnsw"):
        with pytest.raises(MissingDependencyError, match=r"pip install vloc-runtime\[index\]"):
            make_index(kind, 8)
    assert preferred_approximate_kind() is None


def test_preferred_approximate_kind_falls_back_to_the_other_library(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("faiss")
    pytest.importorskip("hnswlib")
    both = preferred_approximate_kind()
    assert both in ("hnsw", "faiss-hnsw")
    other = "hnswlib" if both == "faiss-hnsw" else "faiss"
    monkeypatch.setitem(sys.modules, "faiss" if both == "faiss-hnsw" else "hnswlib", None)
    assert preferred_approximate_kind() == ("hnsw" if other == "hnswlib" else "faiss-hnsw")


@pytest.mark.parametrize("distance", DISTANCES)
def test_pca_graph_reranks_exactly_on_low_rank_embeddings(distance: str) -> None:
    pytest.importorskip("faiss")
    rows = structured_embeddings(400, 32, 7)  # rank-4 latent: 8 PCA dimensions keep the neighbours
    rng = np.random.default_rng(8)
    queries = rows[rng.choice(400, 30, replace=False)] + rng.normal(0, 0.01, (30, 32)).astype(np.float32)
    exact = ExactIndex(32, distance)
    exact.add(rows)
    shared = make_index("faiss-pca-hnsw", 32, distance, reduce_dim=8, candidates=16, store=exact)
    shared.add(rows)  # the store already holds the rows: only the graph is filled
    own = make_index("faiss-pca-hnsw", 32, distance, reduce_dim=8, candidates=16)
    own.add(rows)
    expected_distances, expected = exact.search(queries, 3)
    for index in (shared, own):
        distances, found = index.search(queries, 3)
        assert np.array_equal(found[:, 0], expected[:, 0])
        assert np.array_equal(distances[:, 0], expected_distances[:, 0])  # the same float64 re-rank
    assert len(exact) == 400 and len(own.store) == 400


def test_pca_graph_needs_a_first_batch_to_fit() -> None:
    pytest.importorskip("faiss")
    index = make_index("faiss-pca-hnsw", 32, reduce_dim=8)
    with pytest.raises(InputError, match="at least 16 needed"):
        index.add(random_embeddings(10, 32, 0))
    with pytest.raises(InputError, match="reduce_dim"):
        make_index("faiss-pca-hnsw", 32, reduce_dim=64)
