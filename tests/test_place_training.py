"""Place batches, the real-change augmentation and the metric-learning recipes, end to end.

Fast tests: places from pairs, the P x K sampler, PlaceAugment (config reaches the transform,
deterministic under a seed, never stretches a frame), the recipes compose, one training step
of the Siamese module on a place batch. The slow test trains a recipe through vloc-train on a
tiny self-made set and reloads its checkpoint the way vloc-eval does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import OmegaConf
from siamese_data import make_pairs_dataset

from vloc_train.data.formats.pairs import PairRecord
from vloc_train.data.place_augment import PlaceAugment
from vloc_train.data.places import PlaceBatchSampler, places_from_pairs
from vloc_train.data.places_datamodule import PlaceDataModule
from vloc_train.lit.siamese import SiameseModule

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
RECIPES = ("siamese_nordland_triplet_cpu", "siamese_nordland_ms_cpu", "siamese_mixed_cpu", "siamese_synthetic_ms_cpu")
QUIET = dict(perspective_p=0.0, jitter_p=0.0, gamma_p=0.0, grey_p=0.0, blur_p=0.0, motion_blur_p=0.0, noise_p=0.0)


def compose_train(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)  # paths.* interpolate hydra:runtime
    return cfg


def frame(height: int = 32, width: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


# --------------------------------------------------------------------------- places and batches
def test_places_join_positive_pairs_transitively() -> None:
    a, b, c, d = (Path(f"/p/{name}.png") for name in "abcd")
    records = [PairRecord(a, b, 1), PairRecord(c, b, 1), PairRecord(a, d, 0)]
    assert places_from_pairs(records) == [(a, b, c), (d,)]


def test_sampler_gives_p_distinct_places_by_k_views_deterministically() -> None:
    counts = [2, 2, 1, 3, 2, 2, 2, 2, 1]
    sampler = PlaceBatchSampler(counts, places_per_batch=4, views_per_place=3, seed=5)
    sampler.set_epoch(0)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 2  # 9 places // 4
    for batch in batches:
        places = [place for place, _ in batch]
        assert len(batch) == 12 and len(set(places)) == 4
        for place in set(places):
            views = [view for p, view in batch if p == place]
            assert len(views) == 3 and all(0 <= view < counts[place] for view in views)
            # Views cycle through the place's images before repeating one.
            assert len(set(views)) == min(3, counts[place])
    assert len({place for batch in batches for place, _ in batch}) == 8  # no place twice in an epoch
    again = PlaceBatchSampler(counts, 4, 3, seed=5)
    again.set_epoch(0)
    assert list(again) == batches
    again.set_epoch(1)
    assert list(again) != batches


def test_sampler_weights_draw_only_weighted_places() -> None:
    sampler = PlaceBatchSampler([2] * 10, places_per_batch=3, seed=0, batches_per_epoch=20,
                                place_weights=[1.0] * 5 + [0.0] * 5)
    assert {place for batch in sampler for place, _ in batch} <= set(range(5))
    with pytest.raises(ValueError, match="places_per_batch"):
        PlaceBatchSampler([2] * 10, places_per_batch=1)
    with pytest.raises(ValueError, match="cannot fill"):
        PlaceBatchSampler([2] * 3, places_per_batch=4)


# --------------------------------------------------------------------------- augmentation
def test_augmentation_is_deterministic_under_a_seed() -> None:
    image = frame()
    first = [PlaceAugment(size=(32, 64), seed=7)(image) for _ in range(1)]
    stream_a, stream_b = PlaceAugment(size=(32, 64), seed=7), PlaceAugment(size=(32, 64), seed=7)
    outputs_a = [stream_a(image) for _ in range(4)]
    outputs_b = [stream_b(image) for _ in range(4)]
    assert all(np.array_equal(x, y) for x, y in zip(outputs_a, outputs_b))
    assert np.array_equal(first[0], outputs_a[0])
    assert not np.array_equal(outputs_a[0], outputs_a[1])  # a stream, not one fixed draw
    other = PlaceAugment(size=(32, 64), seed=8)(image)
    assert not np.array_equal(other, outputs_a[0])


def test_full_crop_keeps_the_frame_and_crops_follow_its_aspect() -> None:
    image = frame()
    identity = PlaceAugment(size=(32, 64), crop_scale=(1.0, 1.0), crop_ratio=(1.0, 1.0), seed=0, **QUIET)
    assert np.array_equal(identity(image), image)  # a 2:1 frame is cropped whole, not squeezed
    # A horizontal ramp: a crop at the frame's aspect keeps the ramp's slope within the crop's
    # zoom; the paper-style square crop (ratio 0.9-1.1 absolute) would stretch it ~1.8x.
    ramp = np.repeat(np.repeat(np.linspace(0, 252, 64).astype(np.uint8)[None, :, None], 32, 0), 3, 2)
    zoom = PlaceAugment(size=(32, 64), crop_scale=(0.8, 0.8), crop_ratio=(1.0, 1.0), seed=1, **QUIET)
    slope = np.diff(zoom(ramp)[16, 8:56, 0].astype(float)).mean()
    assert slope == pytest.approx(4.0 * np.sqrt(0.8), rel=0.1)


def test_augment_config_reaches_the_transform() -> None:
    cfg = compose_train(["experiment=siamese_nordland_triplet_cpu", "augment.grey_p=1.0", "augment.noise_p=0.0", "augment.seed=3"])
    datamodule = instantiate(cfg.data, _convert_="all")
    assert isinstance(datamodule, PlaceDataModule)
    augmentation = datamodule.augmentation
    assert isinstance(augmentation, PlaceAugment) and augmentation.size == (32, 64) and augmentation.seed == 3
    grey = augmentation(frame())
    assert np.array_equal(grey[..., 0], grey[..., 1]) and np.array_equal(grey[..., 1], grey[..., 2])
    # data.augment=false switches it off.
    cfg = compose_train(["experiment=siamese_nordland_triplet_cpu", "data.augment=false"])
    assert instantiate(cfg.data, _convert_="all").augmentation is None


@pytest.mark.parametrize("experiment", RECIPES)
def test_recipes_compose(experiment: str) -> None:
    cfg = compose_train([f"experiment={experiment}"])
    assert cfg.data._target_ == "vloc_train.data.places_datamodule.PlaceDataModule"
    assert cfg.data.augmentation._target_ == "vloc_train.data.place_augment.PlaceAugment"
    assert cfg.model.loss.name in ("batch_hard_triplet", "multi_similarity")
    module = instantiate(OmegaConf.masked_copy(cfg, ["model"]).model, _convert_="all", embedding_dim=16)
    assert module.place_loss.name == cfg.model.loss.name


@pytest.mark.parametrize("experiment", ["siamese_yolov5", "siamese_resnet_cpu", "siamese_nordland_cpu", "quickstart"])
def test_paper_rows_keep_the_contrastive_loss(experiment: str) -> None:
    cfg = compose_train([f"experiment={experiment}"])
    assert OmegaConf.select(cfg, "model.loss", default="contrastive") in (None, "contrastive")


# --------------------------------------------------------------------------- training
def test_one_training_step_on_a_place_batch(tmp_path: Path) -> None:
    data = make_pairs_dataset(tmp_path / "pairs", places=6, pairs_per_split={"train": 16, "val": 8, "test": 8}, image_size=40)
    datamodule = PlaceDataModule(
        data_dir=str(data), image_size=32, places_per_batch=4, views_per_place=2, sampler_seed=0,
        augmentation={"_target_": "vloc_train.data.place_augment.PlaceAugment", "size": [32, 32], "seed": 0},
    )  # fmt: skip
    datamodule.setup()
    batch = next(iter(datamodule.train_dataloader()))
    assert batch["images"].shape == (8, 3, 32, 32) and batch["places"].tolist()[::2] == batch["places"].tolist()[1::2]
    module = SiameseModule(backbone="yolov5", yolo_scale="n", embedding_dim=16, distance="l2_euclidean", input_size=32,
                           loss={"name": "batch_hard_triplet", "margin": 0.2})
    loss = module.training_step(batch, 0)
    assert torch.isfinite(loss) and loss.item() > 0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    # Val/test stay pairs: a pairs batch goes through the same loss (pair labels -> places).
    pairs = next(iter(datamodule.val_dataloader()))
    module._eval_step("val", pairs)
    assert module._outputs["val"][0][0].shape == pairs["label"].shape


def test_mixed_sources_and_weights(tmp_path: Path) -> None:
    first = make_pairs_dataset(tmp_path / "a", places=4, pairs_per_split={"train": 8, "val": 4, "test": 4}, image_size=32)
    second = make_pairs_dataset(tmp_path / "b", places=4, pairs_per_split={"train": 4}, image_size=32, seed=1)
    datamodule = PlaceDataModule(data_dir=str(first), image_size=32, places_per_batch=2, extra_train=[{"data_dir": str(second)}],
                                 source_weights=[0.0, 1.0], cache_images=True)
    datamodule.setup()
    assert set(datamodule.place_sources) == {0, 1}
    paths = {p for batch in datamodule.train_dataloader().batch_sampler for place, _ in batch for p in datamodule.places[place]}
    assert paths and all(second.resolve() in p.parents for p in paths)
    with pytest.raises(ValueError, match="source_weights"):
        PlaceDataModule(data_dir=str(first), extra_train=[str(second)], source_weights=[1.0])


@pytest.mark.slow
def test_recipe_trains_through_vloc_train_and_reloads(tmp_path: Path) -> None:
    from spine_run import inprocess

    from vloc_train.cli import train as train_cli
    from vloc_train.lit.base import load_module_from_checkpoint

    data = make_pairs_dataset(tmp_path / "pairs", places=6, pairs_per_split={"train": 24, "val": 12, "test": 12}, image_size=40)
    arguments = [
        "experiment=siamese_nordland_triplet_cpu", f"data.data_dir={data}", "data.image_size=[32,32]",
        "data.places_per_batch=4", "model.embedding_dim=16", "trainer.max_epochs=1", "logger=csv", "seed=1",
    ]  # fmt: skip
    code, out, err = inprocess(train_cli.main, arguments, tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    (run,) = (tmp_path / "outputs" / "siamese" / "siamese_nordland_triplet_cpu").iterdir()
    metrics = json.loads((run / "metrics.json").read_text())
    assert 0.0 <= metrics["test/auc_roc"] <= 1.0
    module = load_module_from_checkpoint(run / "checkpoints" / "best.ckpt", "siamese")
    assert module.place_loss.name == "batch_hard_triplet" and module.place_loss.options == {"margin": 0.2, "soft": False}


def test_pair_augment_crops_follow_the_frames_aspect() -> None:
    """The paper's augmentation on a 2:1 frame: crops are 2:1 windows, not the stretched middle.

    Before the fix every crop of a 64x32 Nordland frame was the central ~35x32 window stretched
    to 64 px wide (an absolute aspect ratio of 0.9-1.1 cannot fit a 2:1 frame at 70 % of its area).
    """
    from vloc_train.data.augment import PairAugment

    ramp = np.repeat(np.repeat(np.linspace(0, 252, 64).astype(np.uint8)[None, :, None], 32, 0), 3, 2)
    augment = PairAugment(size=(32, 64), crop_scale=(1.0, 1.0), crop_ratio=(1.0, 1.0), blur_p=0.0, jitter_p=0.0, seed=0)
    assert np.array_equal(augment(ramp), ramp)
    spans = [np.ptp(PairAugment(size=(32, 64), blur_p=0.0, jitter_p=0.0, seed=s)(ramp)[16].astype(int)) for s in range(5)]
    assert min(spans) > 0.75 * 252  # a crop of >= 70 % of the area spans most of the ramp


def test_place_augment_takes_the_pair_datamodules_square_size() -> None:
    # data=pairs gives image_size 224 (one int): the synthetic place recipes hand it straight to the augmentation.
    from vloc_train.data.place_augment import PlaceAugment

    augment = PlaceAugment(size=48, seed=0)
    assert augment.size == (48, 48)
    out = augment(np.full((60, 80, 3), 128, np.uint8))
    assert out.shape[:2] == (48, 48)
    with pytest.raises(ValueError, match="one int or \\[height, width\\]"):
        PlaceAugment(size=[48])
