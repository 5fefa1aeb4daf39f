"""Places from pairs files, and batches of P places x K views for in-batch hard-negative mining.

A pairs CSV says which two images show the same place (label 1). :func:`places_from_pairs`
joins them into places (connected components of the label-1 pairs: a place seen in three
pairs gets all its images); an image that only ever appears in negative pairs is a place of
its own. :class:`PlaceBatchSampler` then draws batches of ``places_per_batch`` distinct places
with ``views_per_place`` views each: a place's images in a random order, repeated (as further
augmented copies) when it has fewer than K. Every image in such a batch has K - 1 positives and
(P - 1) K negatives, which is what batch-hard mining needs.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset


def places_from_pairs(records: Sequence) -> list[tuple[Path, ...]]:
    """Places (tuples of image paths, sorted) from pair records: label-1 pairs joined transitively.

    Images that appear only in label-0 pairs become one-image places. The order is
    deterministic (sorted by each place's first image).
    """
    parent: dict[Path, Path] = {}

    def find(path: Path) -> Path:
        root = path
        while parent[root] != root:
            root = parent[root]
        while parent[path] != root:  # path compression
            parent[path], path = root, parent[path]
        return root

    for record in records:
        for path in (record.image_a, record.image_b):
            parent.setdefault(path, path)
        if int(record.label) == 1:
            root_a, root_b = find(record.image_a), find(record.image_b)
            if root_a != root_b:
                parent[max(root_a, root_b)] = min(root_a, root_b)
    groups: dict[Path, list[Path]] = {}
    for path in parent:
        groups.setdefault(find(path), []).append(path)
    return sorted(tuple(sorted(group)) for group in groups.values())


class PlaceBatchSampler:
    """Batches of (place, view) keys: ``places_per_batch`` distinct places x ``views_per_place`` views.

    Each epoch visits the places in a new random order (a function of ``seed`` and the epoch),
    ``len(self)`` batches of P places; the last incomplete group is dropped. Views of a place
    are its images in a random order, cycled when it has fewer than K (the augmentation makes
    the repeats differ). ``place_weights`` (optional, one per place) draw places with
    replacement in proportion to the weights instead, e.g. to balance two datasets.
    """

    def __init__(
        self,
        view_counts: Sequence[int],
        places_per_batch: int,
        views_per_place: int = 2,
        seed: int = 0,
        batches_per_epoch: int | None = None,
        place_weights: Sequence[float] | None = None,
    ):
        if places_per_batch < 2:
            raise ValueError(f"places_per_batch must be >= 2 (negatives come from other places), got {places_per_batch}")
        if views_per_place < 2:
            raise ValueError(f"views_per_place must be >= 2 (positives come from other views), got {views_per_place}")
        if len(view_counts) < places_per_batch:
            raise ValueError(f"{len(view_counts)} places cannot fill a batch of {places_per_batch} places")
        if any(count < 1 for count in view_counts):
            raise ValueError("every place needs at least one image")
        self.view_counts = np.asarray(view_counts, dtype=np.int64)
        self.places_per_batch = int(places_per_batch)
        self.views_per_place = int(views_per_place)
        self.seed = int(seed)
        self.epoch = 0
        self.weights = None
        if place_weights is not None:
            weights = np.asarray(place_weights, dtype=np.float64)
            if weights.shape != self.view_counts.shape or (weights < 0).any() or weights.sum() <= 0:
                raise ValueError("place_weights needs one non-negative weight per place, not all zero")
            self.weights = weights / weights.sum()
        self.batches_per_epoch = batches_per_epoch or len(self.view_counts) // self.places_per_batch

    def set_epoch(self, epoch: int) -> None:
        """Lightning calls this before each training epoch; the draw is a function of (seed, epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.batches_per_epoch

    def _places(self, rng: np.random.Generator) -> Iterator[np.ndarray]:
        count, size = len(self.view_counts), self.places_per_batch
        if self.weights is not None:
            for _ in range(self.batches_per_epoch):
                yield rng.choice(count, size=size, replace=False, p=self.weights)
            return
        # Consecutive slices of a random order; a fresh order when one pass is used up.
        order = rng.permutation(count)
        start = 0
        for _ in range(self.batches_per_epoch):
            if start + size > count:
                order, start = rng.permutation(count), 0
            yield order[start : start + size]
            start += size

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        self.epoch += 1  # a second iteration without set_epoch still gets a new draw
        for places in self._places(rng):
            batch = []
            for place in places.tolist():
                views = rng.permutation(int(self.view_counts[place]))
                batch.extend((place, int(views[k % len(views)])) for k in range(self.views_per_place))
            yield batch


class PlaceViews(Dataset):
    """``dataset[(place, view)]`` -> {"image": (3, H, W) float RGB in [0, 1], "place": int64}.

    ``load`` returns the BGR uint8 image of a path (cached or read); ``to_tensor`` turns an
    (augmented) image into the network's input.
    """

    def __init__(self, places: Sequence[tuple[Path, ...]], load, to_tensor):
        self.places = list(places)
        self.load = load
        self.to_tensor = to_tensor

    def __len__(self) -> int:
        return len(self.places)

    def view_counts(self) -> list[int]:
        return [len(place) for place in self.places]

    def __getitem__(self, key: tuple[int, int]) -> dict[str, torch.Tensor]:
        place, view = key
        return {"image": self.to_tensor(self.load(self.places[place][view])), "place": torch.tensor(place)}
