"""Place batches for metric learning: P places x K views per training batch, pairs for val/test.

:class:`PlaceDataModule` is a :class:`~vloc_train.data.pairs_datamodule.PairDataModule`
whose *training* loader yields batches of ``places_per_batch`` places with ``views_per_place``
augmented views each (``{"images": (P*K, 3, H, W), "places": (P*K,)}``), the form batch-hard
triplet and multi-similarity mining need. Places come from the pairs CSVs
(:func:`vloc_train.data.places.places_from_pairs`): for Nordland a place is its summer and
winter frame, for the synthetic pairs set a positive pair's two views (an image seen only in
negative pairs is a place of its own, whose K views differ by augmentation only).

Training can mix datasets: ``data_dir``'s train.csv plus each of ``extra_train`` (for example
the synthetic pairs set beside Nordland); ``source_weights`` sets each dataset's share of the
drawn places (default: in proportion to their place counts). Validation and test stay pairs
of ``data_dir`` (its val.csv / test.csv), scored exactly as for the pairs datamodule, so the
threshold, checkpoint choice and metrics mean the same for every recipe.

The training augmentation is ``augmentation``: a callable, a Hydra config with ``_target_``
(``configs/augment/place_recognition.yaml``: :class:`vloc_train.data.place_augment.PlaceAugment`),
or None for the pairs datamodule's own (the paper's crop + blur, from its flat options).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from vloc_runtime.embedding import prepare_image
from vloc_runtime.formats import FormatError

from vloc_train.data.augment import build_augment
from vloc_train.data.loaders import worker_context
from vloc_train.data.pairs_datamodule import PairDataModule, read_image
from vloc_train.data.places import PlaceBatchSampler, PlaceViews, places_from_pairs

log = logging.getLogger(__name__)


def _extra_set(entry: Mapping[str, Any] | str, index: int) -> dict[str, Any]:
    spec = {"data_dir": entry} if isinstance(entry, (str, Path)) else dict(entry)
    unknown = sorted(set(spec) - {"data_dir", "train_csv", "max_pairs"})
    if "data_dir" not in spec or unknown:
        raise ValueError(
            f"extra_train[{index}] takes data_dir (required), train_csv, max_pairs; got {sorted(spec)}"
        )
    return {"data_dir": Path(spec["data_dir"]), "train_csv": spec.get("train_csv", "train.csv"), "max_pairs": spec.get("max_pairs")}


class PlaceDataModule(PairDataModule):
    """Training batches of places (for in-batch mining); val/test pairs as :class:`PairDataModule`.

    Args (beyond :class:`PairDataModule`'s):
        places_per_batch: P, distinct places per training batch.
        views_per_place: K, views per place (a place with fewer images repeats them, augmented anew).
        batches_per_epoch: training batches per epoch (None: one pass over the places).
        extra_train: further training sets, each ``{data_dir, train_csv, max_pairs}`` (or a path).
        source_weights: each training set's share of the drawn places (``data_dir`` first);
            None draws every place equally often.
        augmentation: the training augmentation (callable, ``_target_`` config, or None; see above).
        sampler_seed: seed of the place draw (None: the run seed, ``torch.initial_seed()``).
    """

    def __init__(
        self,
        *args: Any,
        places_per_batch: int = 16,
        views_per_place: int = 2,
        batches_per_epoch: int | None = None,
        extra_train: Sequence[Mapping[str, Any] | str] | None = None,
        source_weights: Sequence[float] | None = None,
        augmentation: Callable | Mapping[str, Any] | None = None,
        sampler_seed: int | None = None,
        **kwargs: Any,
    ):
        super().__init__(*args, **kwargs)
        # The augmentation is an object once Hydra has built it: keep it out of the checkpoint's
        # hyperparameters (they are loaded with weights_only); the run config records it.
        self.save_hyperparameters(ignore=["augmentation"])
        self.extra_sets = [_extra_set(entry, i) for i, entry in enumerate(extra_train or [])]
        if source_weights is not None and len(source_weights) != 1 + len(self.extra_sets):
            raise ValueError(
                f"source_weights has {len(source_weights)} entries for {1 + len(self.extra_sets)} training sets "
                "(data_dir first, then each extra_train)"
            )
        if augmentation is not None:
            built = build_augment(augmentation)
            if not callable(built):
                raise ValueError(f"augmentation must build a callable image -> image, got {type(built).__name__}")
            self.augmentation = built if self.hparams.augment else None
        self.places: list[tuple[Path, ...]] = []
        self.place_sources: list[int] = []

    # ------------------------------------------------------------------ setup
    def _read_extra(self, spec: dict[str, Any]) -> list:
        from vloc_train.data.formats.pairs import read_pairs_csv

        path = spec["data_dir"] / spec["train_csv"]
        if not path.is_file():
            raise FormatError(path, "extra training pair file not found (expected a CSV image_a,image_b,label)")
        records = read_pairs_csv(path)
        return records[: spec["max_pairs"]] if spec["max_pairs"] else records

    def setup(self, stage: str | None = None) -> None:
        if self.records:
            return
        extra = [self._read_extra(spec) for spec in self.extra_sets]  # fail on a missing file before decoding
        super().setup(stage)
        places, sources = [], []
        for source, records in enumerate([self.records["train"], *extra]):
            found = places_from_pairs(records)
            places.extend(found)
            sources.extend([source] * len(found))
            log.info("training set %d: %d pairs -> %d places", source, len(records), len(found))
        self.places, self.place_sources = places, sources
        if extra and self._cache is not None:
            for path in sorted({p for place in places for p in place} - set(self._cache)):
                self._cache[path] = read_image(path)
        elif extra:
            for path in sorted({p for records in extra for r in records for p in (r.image_a, r.image_b)}):
                read_image(path)  # a corrupt file fails here with its name

    def place_weights(self) -> list[float] | None:
        """Per-place draw weights giving each training set its ``source_weights`` share, or None."""
        weights = self.hparams.source_weights
        if weights is None:
            return None
        counts = [self.place_sources.count(source) for source in range(len(weights))]
        return [float(weights[source]) / counts[source] for source in self.place_sources]

    # ------------------------------------------------------------------ loaders
    def _load(self, path: Path):
        if self._cache is not None and path in self._cache:
            return self._cache[path]
        return read_image(path)

    def _to_tensor(self, image) -> torch.Tensor:
        if self.augmentation is not None:
            image = self.augmentation(image)
        return torch.from_numpy(prepare_image(image, self.input_size))

    def train_dataloader(self) -> DataLoader:
        self.setup()
        seed = self.hparams.sampler_seed if self.hparams.sampler_seed is not None else torch.initial_seed()
        sampler = PlaceBatchSampler(
            [len(place) for place in self.places],
            self.hparams.places_per_batch,
            self.hparams.views_per_place,
            seed=int(seed) % (2**63),
            batches_per_epoch=self.hparams.batches_per_epoch,
            place_weights=self.place_weights(),
        )
        return DataLoader(
            PlaceViews(self.places, self._load, self._to_tensor),
            batch_sampler=sampler,
            num_workers=self.hparams.num_workers,
            persistent_workers=self.hparams.num_workers > 0,
            multiprocessing_context=worker_context(self.hparams.num_workers),
            collate_fn=collate_places,
        )


def collate_places(items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """{"images": (B, 3, H, W), "places": (B,)} from PlaceViews items."""
    return {"images": torch.stack([item["image"] for item in items]), "places": torch.stack([item["place"] for item in items])}
