"""Siamese place embeddings from an exported ONNX branch (numpy + OpenCV + onnxruntime only).

The ONNX file is one branch of the Siamese network: RGB image in [0, 1], (N, 3, H, W) ->
embedding (N, D). Its metadata says the input size, the distance the network was trained
with and the distance threshold chosen on validation. :func:`prepare_image` is also what
the training datamodule uses, so deployment sees exactly the tensors training saw.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vloc_runtime.images import image_to_tensor
from vloc_runtime.model import OnnxModel, load_onnx
from vloc_runtime.subcommands import CommandError

DISTANCES = ("euclidean", "l2_euclidean", "cosine")


def prepare_image(image_bgr: np.ndarray, input_size: tuple[int, int]) -> np.ndarray:
    """BGR uint8 (H, W, 3) -> RGB float32 (3, h, w) in [0, 1], resized with area interpolation."""
    return image_to_tensor(image_bgr, input_size, cv2.INTER_AREA)


def embedding_distance(query: np.ndarray, keys: np.ndarray, distance: str = "euclidean") -> np.ndarray:
    """Distance from one embedding (D,) to each row of ``keys`` (N, D), as in training."""
    query = np.asarray(query, dtype=np.float64).reshape(1, -1)
    keys = np.asarray(keys, dtype=np.float64).reshape(-1, query.shape[1])
    if distance in ("l2_euclidean", "cosine"):
        query = query / max(np.linalg.norm(query), 1e-12)
        keys = keys / np.maximum(np.linalg.norm(keys, axis=1, keepdims=True), 1e-12)
    if distance == "cosine":
        return 1.0 - keys @ query[0]
    if distance in ("euclidean", "l2_euclidean"):
        return np.sqrt(np.maximum(((keys - query) ** 2).sum(axis=1), 0.0))
    raise CommandError(f"unknown distance {distance!r}; this runtime knows {', '.join(DISTANCES)}")


@dataclass(frozen=True)
class EmbeddingContext:
    """What postprocess needs to know about the frame (kept for symmetry with the other pipelines)."""

    original_size: tuple[int, int]


class SiameseEmbedder:
    """Image -> place embedding, split into preprocess / infer / postprocess for benchmarking."""

    def __init__(self, model: str | Path | OnnxModel, providers: list[str] | None = None):
        """``model``: a path to the ONNX file, or an already loaded :class:`OnnxModel` (as vloc-bench passes)."""
        self.model = model if isinstance(model, OnnxModel) else load_onnx(Path(model), "siamese", providers)
        self.model_path = self.model.path
        metadata: dict[str, Any] = dict(self.model.metadata)
        for key in ("embedding_dim", "distance_threshold"):
            if key not in metadata:
                raise CommandError(f"{self.model_path}: not a vloc Siamese export (metadata {key!r} missing)")
        self.input_size = self.model.input_size
        try:
            self.embedding_dim = int(metadata["embedding_dim"])
            self.distance_threshold = float(metadata["distance_threshold"])
        except (TypeError, ValueError):
            raise CommandError(f"{self.model_path}: metadata embedding_dim / distance_threshold must be numbers") from None
        self.distance = str(metadata.get("distance", "euclidean"))
        if self.distance not in DISTANCES:
            raise CommandError(f"{self.model_path}: distance {self.distance!r} unknown to this runtime ({', '.join(DISTANCES)})")
        self.metadata = metadata

    def preprocess(self, image_bgr: np.ndarray) -> tuple[np.ndarray, EmbeddingContext]:
        return prepare_image(image_bgr, self.input_size)[None], EmbeddingContext(tuple(image_bgr.shape[:2]))

    def infer(self, tensor: np.ndarray) -> list[np.ndarray]:
        return self.model.run(tensor)

    def postprocess(self, outputs: list[np.ndarray], context: EmbeddingContext) -> np.ndarray:
        embedding = np.asarray(outputs[0], dtype=np.float32)
        if embedding.ndim != 2 or embedding.shape[1] != self.embedding_dim:
            raise CommandError(f"{self.model_path}: output shape {embedding.shape} does not match embedding_dim {self.embedding_dim}")
        return embedding[0]

    def __call__(self, image_bgr: np.ndarray) -> np.ndarray:
        tensor, context = self.preprocess(image_bgr)
        return self.postprocess(self.infer(tensor), context)

    def embed_batch(self, images_bgr: list[np.ndarray]) -> np.ndarray:
        """(N, D) embeddings for a list of images, in one onnxruntime call."""
        tensor = np.stack([prepare_image(image, self.input_size) for image in images_bgr])
        return np.asarray(self.infer(tensor)[0], dtype=np.float32)

    def distance_between(self, embedding_a: np.ndarray, embedding_b: np.ndarray) -> float:
        return float(embedding_distance(embedding_a, embedding_b[None], self.distance)[0])
