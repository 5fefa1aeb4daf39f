"""Loop-closure queries over a keyframe database of place embeddings (no torch).

Each frame is embedded, compared with the keyframes stored so far, and the best match is
a loop closure when its distance is at or below the model's validation threshold. A frame
only becomes searchable ``min_frame_gap`` frames after it was stored, so consecutive
frames of the same pass (trivially similar) are never reported as loops.

The database is a linear scan over a numpy matrix, which answers thousands of keyframes
in well under a millisecond per query; with ``backend="faiss"`` (when the faiss package
is installed) it uses an exact FAISS index instead for very large maps.
"""

from __future__ import annotations

import importlib.util
from collections import deque
from dataclasses import dataclass

import numpy as np

from vloc_runtime.embedding import embedding_distance
from vloc_runtime.subcommands import CommandError

BACKENDS = ("auto", "linear", "faiss")


@dataclass(frozen=True)
class Match:
    keyframe: int  # frame index of the matched keyframe
    distance: float


class KeyframeDatabase:
    """Embeddings of stored keyframes with nearest-neighbour search under the model's distance."""

    def __init__(self, embedding_dim: int, distance: str = "euclidean", backend: str = "auto"):
        if backend not in BACKENDS:
            raise CommandError(f"unknown keyframe database backend {backend!r}; choose from {', '.join(BACKENDS)}")
        has_faiss = importlib.util.find_spec("faiss") is not None
        if backend == "faiss" and not has_faiss:
            raise CommandError("backend 'faiss' needs the faiss package (pip install faiss-cpu)")
        self.backend = "linear" if backend == "auto" else backend
        self.embedding_dim = embedding_dim
        self.distance = distance
        self.frame_ids: list[int] = []
        self._rows: list[np.ndarray] = []
        self._matrix: np.ndarray | None = None
        self._faiss_index = None

    def __len__(self) -> int:
        return len(self.frame_ids)

    def _prepared(self, embedding: np.ndarray) -> np.ndarray:
        vector = np.asarray(embedding, dtype=np.float32).reshape(-1)
        if vector.size != self.embedding_dim:
            raise CommandError(f"embedding has {vector.size} values, the database holds {self.embedding_dim}")
        if self.distance in ("l2_euclidean", "cosine"):
            vector = vector / max(float(np.linalg.norm(vector)), 1e-12)
        return vector

    def add(self, frame_id: int, embedding: np.ndarray) -> None:
        vector = self._prepared(embedding)
        self.frame_ids.append(frame_id)
        if self.backend == "faiss":
            import faiss

            if self._faiss_index is None:
                # Exact search; inner product on unit vectors for cosine, L2 otherwise.
                self._faiss_index = faiss.IndexFlatIP(self.embedding_dim) if self.distance == "cosine" else faiss.IndexFlatL2(self.embedding_dim)
            self._faiss_index.add(vector[None])
        else:
            self._rows.append(vector)
            self._matrix = None

    def nearest(self, embedding: np.ndarray) -> Match | None:
        if not self.frame_ids:
            return None
        vector = self._prepared(embedding)
        if self.backend == "faiss":
            scores, indices = self._faiss_index.search(vector[None], 1)
            score = float(scores[0, 0])
            distance = 1.0 - score if self.distance == "cosine" else float(np.sqrt(max(score, 0.0)))
            return Match(self.frame_ids[int(indices[0, 0])], distance)
        if self._matrix is None:
            self._matrix = np.stack(self._rows)
        distances = embedding_distance(vector, self._matrix, "cosine" if self.distance == "cosine" else "euclidean")
        best = int(np.argmin(distances))
        return Match(self.frame_ids[best], float(distances[best]))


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
            raise CommandError(f"min frame gap must be at least 1, got {min_frame_gap}")
        if keyframe_every < 1:
            raise CommandError(f"keyframe interval must be at least 1, got {keyframe_every}")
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
