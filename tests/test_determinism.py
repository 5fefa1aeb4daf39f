"""The same config and seed give the same metrics on the CPU: two `vloc-train` runs of the real modules, compared.

Each family is trained twice from its `_cpu` experiment, shrunk to a toy dataset and a few steps but with what
makes a run hard to repeat left on: shuffled batches from a loader worker process, mosaic and colour
augmentation, EMA, warmup. The metrics must be equal to the last bit, not close.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from detection_toy import make_toy_yolo_dataset
from spine_run import inprocess

from vloc_train.cli import train as train_cli

sys.path.insert(0, str(Path(__file__).parent))
from test_segmentation_datamodule import make_dataset  # noqa: E402


def train(arguments: list[str], run_dir: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """One run: its metrics.json and the weights it ended with (last.ckpt)."""
    code, out, err = inprocess(train_cli.main, [*arguments, f"hydra.run.dir={run_dir}", "logger=csv"], run_dir.parent)
    assert code == 0, out[-3000:] + err[-3000:]
    weights = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    return json.loads((run_dir / "metrics.json").read_text()), weights


def stage_metrics(metrics: dict) -> dict:
    return {key: value for key, value in metrics.items() if key.startswith(("val/", "test/"))}


def same_weights(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor]) -> bool:
    return first.keys() == second.keys() and all(torch.equal(first[key], second[key]) for key in first)


def assert_repeats(arguments: list[str], task: str, experiment: str, workdir: Path) -> dict:
    """Two runs with the same arguments end with the same weights and metrics; another seed ends elsewhere."""
    first_metrics, first_weights = train([*arguments, "seed=5"], workdir / "first")
    second_metrics, second_weights = train([*arguments, "seed=5"], workdir / "second")
    assert first_metrics["task"] == task and first_metrics["experiment"] == experiment
    assert stage_metrics(first_metrics) == stage_metrics(second_metrics)
    assert same_weights(first_weights, second_weights)
    # Equal because the seed fixes everything, not because training did nothing.
    _, other_weights = train([*arguments, "seed=6"], workdir / "other_seed")
    assert not same_weights(first_weights, other_weights)
    return first_metrics


@pytest.mark.slow
def test_detection_run_repeats_exactly(tmp_path: Path) -> None:
    yaml = make_toy_yolo_dataset(tmp_path / "toy", {"train": 12, "val": 4, "test": 4})
    arguments = ["experiment=lightv8n_cpu", f"data.dataset_yaml={yaml}", "data.imgsz=96", "data.batch_size=4",
                 "data.num_workers=1", "data.close_mosaic=1", "model.num_classes=3", "trainer.max_epochs=3", "callbacks.ema.warmup_steps=2"]  # fmt: skip
    metrics = assert_repeats(arguments, "detect", "lightv8n_cpu", tmp_path)
    assert {"test/map50", "test/map50_95", "test/precision", "test/recall"} <= set(metrics)


@pytest.mark.slow
def test_segmentation_run_repeats_exactly(tmp_path: Path) -> None:
    dataset = make_dataset(tmp_path / "toy", {"train": 8, "val": 2, "test": 2})
    arguments = ["experiment=yolov5s_psp_cpu", f"data.data_dir={dataset}", "data.image_size=[64,96]", "data.batch_size=4",
                 "data.num_workers=1", "model.seg_classes=3", "model.det_classes=2", "trainer.max_epochs=2"]  # fmt: skip
    metrics = assert_repeats(arguments, "segment", "yolov5s_psp_cpu", tmp_path)
    assert {"test/miou", "test/pixel_acc", "test/map50"} <= set(metrics)
