"""PairDataModule: splits, augmentation, determinism and the errors users see on bad data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from siamese_data import make_pairs_dataset
from vloc_runtime.embedding import prepare_image
from vloc_runtime.formats import FormatError

from vloc_train.data.pairs_datamodule import PairDataModule, split_records


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory) -> Path:
    return make_pairs_dataset(tmp_path_factory.mktemp("pairs"), places=6, pairs_per_split={"train": 20, "val": 8, "test": 8}, image_size=40)


def test_loaders_shapes_and_labels(pairs_dir: Path) -> None:
    datamodule = PairDataModule(str(pairs_dir), image_size=[32, 48], batch_size=4, validate=True)
    datamodule.setup()
    assert [len(datamodule.records[s]) for s in ("train", "val", "test")] == [20, 8, 8]
    batch = next(iter(datamodule.val_dataloader()))
    assert batch["image_a"].shape == (8, 3, 32, 48) and batch["image_a"].dtype == torch.float32
    assert batch["label"].tolist() == [1.0, 0.0] * 4
    assert float(batch["image_a"].min()) >= 0.0 and float(batch["image_a"].max()) <= 1.0
    train = next(iter(datamodule.train_dataloader()))
    assert train["image_b"].shape == (4, 3, 32, 48)


def test_eval_tensors_equal_the_runtime_preprocessing(pairs_dir: Path) -> None:
    datamodule = PairDataModule(str(pairs_dir), image_size=32, augment=True)
    datamodule.setup()
    item = datamodule.dataset("val")[0]  # no augmentation outside training
    record = datamodule.records["val"][0]
    expected = prepare_image(cv2.imread(str(record.image_a)), (32, 32))
    np.testing.assert_array_equal(item["image_a"].numpy(), expected)


def test_split_when_no_val_file_is_deterministic(pairs_dir: Path) -> None:
    first = PairDataModule(str(pairs_dir), val_csv=None, split_seed=3)
    second = PairDataModule(str(pairs_dir), val_csv=None, split_seed=3)
    first.setup()
    second.setup()
    assert len(first.records["train"]) == 16 and len(first.records["val"]) == 4
    assert [r.line for r in first.records["val"]] == [r.line for r in second.records["val"]]
    other = split_records(list(range(100)), 0.2, seed=4)
    assert len(other[0]) == 80 and set(other[0]).isdisjoint(other[1]) and sorted(other[0] + other[1]) == list(range(100))


def test_augmentation_is_seeded_and_sized(pairs_dir: Path) -> None:
    def first_batch(seed: int) -> torch.Tensor:
        datamodule = PairDataModule(str(pairs_dir), image_size=[24, 32], augment_seed=seed, blur_probability=1.0)
        return datamodule.dataset("train")[0]["image_a"]

    first, again, other = first_batch(5), first_batch(5), first_batch(6)
    assert first.shape == (3, 24, 32)
    torch.testing.assert_close(first, again)
    assert not torch.equal(first, other)
    datamodule = PairDataModule(str(pairs_dir), image_size=[24, 32], augment_seed=5)
    record = datamodule.dataset("train").records[0]
    plain = torch.from_numpy(prepare_image(cv2.imread(str(record.image_a)), (24, 32)))
    assert not torch.equal(datamodule.dataset("train")[0]["image_a"], plain)  # augmented differs from plain


def test_missing_pair_file(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    datamodule = PairDataModule(str(tmp_path), validate=False)
    with pytest.raises(FormatError, match="train.csv.*pair file not found"):
        datamodule.setup()


def test_missing_dataset_folder(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="dataset folder not found"):
        PairDataModule(str(tmp_path / "nowhere")).setup()


@pytest.mark.parametrize("validate", [True, False])
def test_corrupt_image_is_named(tmp_path: Path, validate: bool) -> None:
    root = make_pairs_dataset(tmp_path / "set", places=4, pairs_per_split={"train": 6, "val": 4}, image_size=32)
    victim = sorted((root / "images").iterdir())[3]
    victim.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(FormatError) as caught:
        PairDataModule(str(root), validate=validate).setup()
    assert victim.name in str(caught.value)


def test_bad_label_names_file_and_line(tmp_path: Path) -> None:
    root = make_pairs_dataset(tmp_path / "set", places=4, pairs_per_split={"train": 6, "val": 4}, image_size=32)
    lines = (root / "train.csv").read_text().splitlines()
    lines[3] = lines[3].rsplit(",", 1)[0] + ",yes"
    (root / "train.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError) as caught:
        PairDataModule(str(root), validate=False).setup()
    assert "train.csv:4" in str(caught.value)


def test_invalid_data_refused_through_the_validator(tmp_path: Path, capsys) -> None:
    root = make_pairs_dataset(tmp_path / "set", places=4, pairs_per_split={"train": 6, "val": 4}, image_size=32)
    (root / "val.csv").write_text("image_a,image_b,label\nimages/missing.png,images/view_00000.png,1\nimages/view_00001.png,images/view_00000.png,0\n")
    with pytest.raises(FormatError) as caught:
        PairDataModule(str(root)).setup()
    assert "val.csv:2" in str(caught.value) and "failed validation" in str(caught.value)
    assert "missing.png" in capsys.readouterr().out  # the validator's report is printed
