"""The Siamese family through the real entry points: vloc-train, checkpoints, metrics.json, vloc-export.

One short run of ``experiment=siamese_yolov5_cpu`` on a tiny self-made pair set (32 px,
a few steps) is shared by the tests; each checks what it left behind independently.
Marked slow: a real YOLOv5s fit, evaluation and export take a minute or more on 2 cores.
(The fast export-parity and torch-free runtime checks are in test_runtime_loop.py.)
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from siamese_data import make_pairs_dataset
from spine_run import inprocess

from vloc_train.cli import export as export_cli
from vloc_train.cli import train as train_cli
from vloc_train.lit.siamese import SiameseModule
from vloc_train.metrics.pairs import evaluate_pairs

pytestmark = pytest.mark.slow

PAIR_KEYS = ("accuracy", "recall", "specificity", "precision", "f1", "auc_roc", "auc_pr", "recall_at_100p", "threshold")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    workdir = tmp_path_factory.mktemp("siamese_run")
    data = make_pairs_dataset(workdir / "pairs", places=6, pairs_per_split={"train": 24, "val": 12, "test": 12}, image_size=40)
    arguments = [
        "experiment=siamese_yolov5_cpu", f"data.data_dir={data}", "data.image_size=32", "data.batch_size=6",
        "data.generate_if_missing=false", "model.embedding_dim=32", "model.lr=0.005", "model.bn_momentum=0.1",
        "trainer.max_epochs=2", "logger=csv", "seed=3", "experiment_name=siamese_yolov5_cpu",
    ]  # fmt: skip
    code, out, err = inprocess(train_cli.main, arguments, workdir)
    assert code == 0, out[-3000:] + err[-3000:]
    runs = sorted((workdir / "outputs" / "siamese" / "siamese_yolov5_cpu").iterdir())
    assert len(runs) == 1
    return runs[0]


def test_metrics_json_has_every_pair_key(run_dir: Path) -> None:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for stage in ("val", "test"):
        for key in PAIR_KEYS:
            assert math.isfinite(metrics[f"{stage}/{key}"]), f"{stage}/{key}"
    # The test split uses the threshold chosen on validation, unchanged.
    assert metrics["test/threshold"] == pytest.approx(metrics["val/threshold"])
    assert 4_000_000 < metrics["params"] < 5_000_000


def test_test_scores_reproduce_the_test_metrics(run_dir: Path) -> None:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    rows = list(csv.DictReader((run_dir / "plots" / "test_scores.csv").open()))
    assert len(rows) == 12 and all(Path(row["image_a"]).is_file() for row in rows)
    labels = np.array([int(row["label"]) for row in rows])
    distances = np.array([float(row["distance"]) for row in rows])
    recomputed = evaluate_pairs(labels, distances, metrics["test/threshold"]).metrics
    for key in ("accuracy", "recall", "specificity", "auc_roc"):
        assert recomputed[key] == pytest.approx(metrics[f"test/{key}"], abs=1e-4)


def test_plots_written(run_dir: Path) -> None:
    for name in ("roc", "pr", "confusion"):
        path = run_dir / "plots" / f"test_{name}.png"
        assert path.is_file() and path.read_bytes()[:4] == b"\x89PNG"


def test_checkpoint_loads_safely_with_the_threshold(run_dir: Path) -> None:
    best = run_dir / "checkpoints" / "best.ckpt"
    checkpoint = torch.load(best, map_location="cpu", weights_only=True)
    assert checkpoint["hyper_parameters"]["backbone"] == {"_target_": "vloc_train.models.siamese.yolov5_backbone"}
    module = SiameseModule.load_from_checkpoint(best, map_location="cpu", weights_only=True)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert float(module.distance_threshold) == pytest.approx(metrics["val/threshold"])


def test_export_parity_and_metadata(run_dir: Path) -> None:
    out = run_dir / "branch.onnx"
    code, stdout, stderr = inprocess(export_cli.main, [f"ckpt_path={run_dir / 'checkpoints' / 'best.ckpt'}", f"export.out={out}"], run_dir)
    assert code == 0, stdout[-2000:] + stderr[-2000:]
    difference = float(stdout.split("max abs diff")[1].split()[0])
    assert difference <= 1e-4
    from vloc_runtime.embedding import SiameseEmbedder

    embedder = SiameseEmbedder(out)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert embedder.input_size == (32, 32) and embedder.embedding_dim == 32 and embedder.distance == "euclidean"
    assert embedder.distance_threshold == pytest.approx(metrics["val/threshold"])


def test_vloc_eval_of_the_test_csv_alone_reproduces_the_test_stage(run_dir: Path, tmp_path: Path) -> None:
    """``vloc-eval pairs=test.csv`` (no datamodule) scores the run's test pairs as its test stage did."""
    from vloc_train.cli import eval as eval_cli

    metrics = json.loads((run_dir / "metrics.json").read_text())
    test_csv = run_dir.parents[3] / "pairs" / "test.csv"
    out = tmp_path / "files"
    code, stdout, stderr = inprocess(eval_cli.main, [f"ckpt_path={run_dir / 'checkpoints' / 'best.ckpt'}", f"pairs={test_csv}",
                                                     f"out={out}", "files.baselines=[raw_pixels]"], tmp_path)  # fmt: skip
    assert code == 0, stdout[-2000:] + stderr[-2000:]
    scored = json.loads((out / "metrics.json").read_text())
    assert scored["pairs/threshold"] == pytest.approx(metrics["test/threshold"])
    for key in ("accuracy", "recall", "specificity", "auc_roc", "auc_pr"):
        assert scored[f"pairs/{key}"] == pytest.approx(metrics[f"test/{key}"], abs=1e-4), key
    assert "| raw_pixels |" in stdout
