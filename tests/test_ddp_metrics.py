"""Under ``trainer=ddp_cpu`` (2 gloo processes) the val metrics of every family equal one process's.

The same fixed weights (a few single-process training steps, so the scores lie away from 0
and 1) are validated under ``trainer=cpu`` and under ``trainer=ddp_cpu`` by
tests/ddp_metrics_run.py; every rank writes the metrics it holds after the epoch (what it logs,
monitors and, on rank 0, writes to metrics.json). The splits have odd sizes (7 images, 13
pairs), so a padding DistributedSampler would score one sample twice and the numbers would
differ; the eval batch of 3 leaves a short last batch on each rank.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from detection_toy import make_toy_yolo_dataset
from siamese_data import make_pairs_dataset
from spine_run import REPO, TESTS, cli_env
from test_segmentation_datamodule import make_dataset

SCRIPT = TESTS / "ddp_metrics_run.py"
FIT_STEPS = 100


def _run(*arguments: str) -> None:
    result = subprocess.run([sys.executable, str(SCRIPT), *arguments], cwd=REPO, env=cli_env(), capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ddp_metrics")
    yaml_path = make_toy_yolo_dataset(root / "detect", {"val": 7}, size=(48, 64))
    # The detector is fitted on the val images themselves: a few steps then give a real mAP.
    yaml_path.write_text(yaml_path.read_text().replace("val: images/val\n", "train: images/val\nval: images/val\n"))
    make_dataset(root / "segment", {"train": 8, "val": 7, "test": 1})
    make_pairs_dataset(root / "pairs", places=6, pairs_per_split={"train": 4, "val": 13, "test": 2}, image_size=40)
    _run("fit", str(root), str(FIT_STEPS))
    return root


@pytest.mark.slow
def test_two_gloo_ranks_give_the_single_process_val_metrics(data_root: Path, tmp_path: Path) -> None:
    _run("cpu", str(data_root), str(tmp_path / "single"))
    _run("ddp_cpu", str(data_root), str(tmp_path / "ddp"))
    single = json.loads((tmp_path / "single" / "rank0.json").read_text())
    ranks = [json.loads((tmp_path / "ddp" / f"rank{rank}.json").read_text()) for rank in (0, 1)]
    for family in ("detect", "segment", "siamese"):
        assert single[family].pop("world_size") == 1
        for rank, metrics in enumerate(ranks):
            assert metrics[family].pop("world_size") == 2
            # Exact: both runs score the same images with the same per-image outputs, once each.
            assert metrics[family] == single[family], (family, rank)
    # The figures are informative (neither all-wrong nor perfect), so an image counted twice would show.
    assert 0.05 < single["detect"]["map50"] < 0.99 and single["detect"]["per_class"]
    assert 0.05 < single["segment"]["miou"] < 0.99 and 0.05 < single["segment"]["map50"] < 0.99
    assert 0.55 < single["siamese"]["auc_roc"] < 0.99
    assert single["siamese"]["tp"] + single["siamese"]["fp"] + single["siamese"]["tn"] + single["siamese"]["fn"] == 13


def test_an_image_repeated_by_a_padding_sampler_is_scored_once() -> None:
    """Lightning's DistributedSampler repeats the first images to even out the shards: mAP counts them once."""
    import numpy as np

    from vloc_train.lit.detect import DetectionModule
    from vloc_train.metrics.detection import ImageBoxes, evaluate_detections

    rng = np.random.default_rng(0)
    records = []
    for index in range(5):
        corner = rng.uniform(0, 30, (3, 2))
        truth = np.concatenate((corner, corner + rng.uniform(15, 30, (3, 2))), axis=1)  # x1 y1 x2 y2
        found = truth + rng.normal(0, 3, truth.shape)
        classes = rng.integers(0, 3, 3)
        records.append((index, ImageBoxes(truth, classes), ImageBoxes(found, classes, rng.uniform(0.1, 1.0, 3))))
    module = DetectionModule(num_classes=3, scale="n", imgsz=64)
    # rank 0 then rank 1 of a 2-way padded split of 5 images: 0 2 4 | 1 3 0
    module._eval_images["val"] = [records[i] for i in (0, 2, 4, 1, 3, 0)]
    module._finish("val")
    expected = evaluate_detections([gt for _, gt, _ in records], [pred for _, _, pred in records], module.class_names)
    repeated = evaluate_detections([records[i][1] for i in (0, 2, 4, 1, 3, 0)], [records[i][2] for i in (0, 2, 4, 1, 3, 0)],
                                   module.class_names)
    assert 0 < expected.map50_95 < 1 and repeated.map50_95 != expected.map50_95  # the repeat would show
    assert module.final_metrics["val"]["map50_95"] == expected.map50_95
    assert module.final_metrics["val"]["map50"] == expected.map50
