"""Loop-closure queries over a keyframe database of place embeddings (no torch).

Each frame is embedded, compared with the keyframes stored so far, and the best match is
a loop closure when its distance is at or below the model's validation threshold. A frame
only becomes searchable ``min_frame_gap`` frames after it was stored, so consecutive
frames of the same pass (trivially similar) are never reported as loops.

The database searches with :mod:`vloc_runtime.vector_index` (the keyframe map's code):
``linear`` / ``exact`` is the numpy scan over a capacity-doubling buffer (thousands of
keyframes in well under a millisecond per query), ``faiss`` an exact FAISS index, ``hnsw``
an hnswlib graph (approximate; ``pip install vloc-runtime[index]``). ``auto`` is the numpy
scan: a loop detector's database is one flight's keyframes.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.vector_index import make_index

BACKENDS = ("auto", "linear", "exact", "faiss", "hnsw")
_INDEX_KIND = {"auto": "exact", "linear": "exact", "exact": "exact", "faiss": "faiss-flat", "hnsw": "hnsw"}


@dataclass(frozen=True)
class Match:
    keyframe: int  # frame index of the matched keyframe
    distance: float


class KeyframeDatabase:
    """Embeddings of stored keyframes with nearest-neighbour search under the model's distance."""

    def __init__(self, embedding_dim: int, distance: str = "euclidean", backend: str = "auto"):
        if backend not in BACKENDS:
            raise InputError(f"unknown keyframe database backend {backend!r}; choose from {', '.join(BACKENDS)}")
        # faiss / hnsw without their package: MissingDependencyError naming the pip extra.
        self._index = make_index(_INDEX_KIND[backend], embedding_dim, distance)
        self.backend = "linear" if backend == "auto" else backend
        self.embedding_dim = embedding_dim
        self.distance = distance
        self.frame_ids: list[int] = []

    def __len__(self) -> int:
        return len(self.frame_ids)

    def add(self, frame_id: int, embedding: np.ndarray) -> None:
        self._index.add(np.asarray(embedding, dtype=np.float32).reshape(1, -1))
        self.frame_ids.append(frame_id)

    def nearest(self, embedding: np.ndarray) -> Match | None:
        if not self.frame_ids:
            return None
        distances, rows = self._index.search(np.asarray(embedding, dtype=np.float32).reshape(1, -1), 1)
        return Match(self.frame_ids[int(rows[0, 0])], float(distances[0, 0]))


@dataclass(frozen=True)
class LoopResult:
    frame: int
    match: Match | None
    is_loop: bool


class LoopDetector:
    """Per-frame loop queries with a minimum frame gap and a keyframe every ``keyframe_every`` frames."""

    def __init__(
        self,
        embedding_dim: int,
        distance: str,
        threshold: float,
        min_frame_gap: int = 20,
        keyframe_every: int = 1,
        backend: str = "auto",
    ):
        if min_frame_gap < 1:
            raise InputError(f"min frame gap must be at least 1, got {min_frame_gap}")
        if keyframe_every < 1:
            raise InputError(f"keyframe interval must be at least 1, got {keyframe_every}")
        self.database = KeyframeDatabase(embedding_dim, distance, backend)
        self.threshold = threshold
        self.min_frame_gap = min_frame_gap
        self.keyframe_every = keyframe_every
        self._pending: deque[tuple[int, np.ndarray]] = deque()

    def add_keyframe(self, frame: int, embedding: np.ndarray, searchable_now: bool = False) -> None:
        """Store a keyframe; it becomes searchable once the query frame is ``min_frame_gap`` later."""
        if searchable_now:
            self.database.add(frame, embedding)
        else:
            self._pending.append((frame, np.asarray(embedding, dtype=np.float32)))

    def query(self, frame: int, embedding: np.ndarray, store: bool = True) -> LoopResult:
        """Best earlier keyframe at least ``min_frame_gap`` frames back; then store this frame if it is a keyframe.

        ``store=False`` queries a fixed map (e.g. a learning pass) without growing it.
        """
        while self._pending and self._pending[0][0] <= frame - self.min_frame_gap:
            self.database.add(*self._pending.popleft())
        match = self.database.nearest(embedding)
        is_loop = match is not None and match.distance <= self.threshold
        if store and frame % self.keyframe_every == 0:
            self.add_keyframe(frame, embedding)
        return LoopResult(frame, match, is_loop)
