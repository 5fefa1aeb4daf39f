"""scripts/table_loop_closure.py: Siamese runs found in a sweep folder, scored on named pair sets, pooled over seeds.

The runs are untrained checkpoints of two seeds in run folders with the metrics.json ``vloc-train``
writes; each figure of the table is checked against torchmetrics' AUROC of the same checkpoint's
distances, and the floors against ``vloc-eval pairs=CSV`` on the same file.
"""

from __future__ import annotations

import importlib.util
import json
import statistics
from pathlib import Path

import pytest
import torch
from siamese_data import make_pairs_dataset, write_untrained_checkpoint
from spine_run import inprocess
from torchmetrics.functional.classification import binary_auroc

from vloc_train.cli import eval as eval_cli

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "table_loop_closure.py"
_spec = importlib.util.spec_from_file_location("table_loop_closure", SCRIPT)
table_loop_closure = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(table_loop_closure)


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("table_pairs") / "pairs"
    return make_pairs_dataset(root, places=6, pairs_per_split={"train": 12, "val": 12, "test": 24}, image_size=40)


def _sweep(root: Path, seeds: tuple[int, ...] = (1, 2), experiment: str = "untrained_recipe", cpu_s: float = 10.0) -> Path:
    for index, seed in enumerate(seeds):
        run = root / str(index)
        (run / "checkpoints").mkdir(parents=True)
        checkpoint = write_untrained_checkpoint(run / "checkpoints" / "best.ckpt", seed=seed, calibrated=True)
        metrics = {"task": "siamese", "experiment": experiment, "seed": seed, "best_checkpoint": str(checkpoint),
                   "config_hash_without_seed": "abc", "tags": ["metric_learning"], "cpu_s": cpu_s + seed}  # fmt: skip
        (run / "metrics.json").write_text(json.dumps(metrics))
    return root


def _network_auroc(checkpoint: Path, pairs_csv: Path) -> float:
    """The checkpoint's ROC AUC on the CSV, computed here: embeddings, distances, torchmetrics."""
    import csv

    import cv2
    import numpy as np
    from vloc_runtime.embedding import prepare_image

    from vloc_train.lit.base import load_module_from_checkpoint
    from vloc_train.models.siamese import pair_distance

    module = load_module_from_checkpoint(checkpoint).eval()
    rows = list(csv.DictReader(pairs_csv.open()))

    def embed(path: str) -> torch.Tensor:
        # Image paths in a pairs CSV are relative to its folder.
        image = prepare_image(cv2.imread(str(pairs_csv.parent / path), cv2.IMREAD_COLOR), module.input_size)
        with torch.no_grad():
            return module.network.embed(torch.from_numpy(np.ascontiguousarray(image[None])))

    a = torch.cat([embed(r["image_a"]) for r in rows])
    b = torch.cat([embed(r["image_b"]) for r in rows])
    distances = pair_distance(a, b, str(module.hparams.distance))
    labels = torch.tensor([int(r["label"]) for r in rows])
    # Small distance = same place, so the score is the negated distance.
    return float(binary_auroc(-distances.double(), labels))


def test_each_row_pools_its_seeds_and_sits_beside_the_floors(tmp_path: Path, pairs_dir: Path) -> None:
    sweep = _sweep(tmp_path / "multirun")
    test_csv = pairs_dir / "test.csv"
    out = tmp_path / "report" / "loop.md"
    code = table_loop_closure.main([str(sweep), "--pairs", f"toy={test_csv}", "--baselines", "raw_pixels", "hog", "--out", str(out)])
    assert code == 0
    records = json.loads(out.with_suffix(".json").read_text())
    trained = [r for r in records if r["row"] == "untrained_recipe"]
    assert sorted(r["seed"] for r in trained) == [1, 2]
    for record in trained:
        assert record["pairs_best/auc_roc"] == pytest.approx(_network_auroc(Path(record["checkpoint"]), test_csv), abs=1e-5)
    values = [r["pairs_best/auc_roc"] for r in trained]
    table = out.read_text()
    row = next(line for line in table.splitlines() if line.startswith("| untrained_recipe |"))
    assert f"{statistics.fmean(values):.3f} ± {statistics.stdev(values):.3f}" in row
    assert "| 2 (1, 2) |" in row and row.rstrip(" |").endswith("12")  # training CPU s: mean of 11 and 12 rounds to 12
    # The floors: the same figures vloc-eval gives on this file, one row each, no seed.
    checkpoint = Path(trained[0]["checkpoint"])
    code, stdout, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"pairs={test_csv}", f"out={tmp_path / 'eval'}",
                                                  "files.baselines=[raw_pixels,hog]"], tmp_path)  # fmt: skip
    assert code == 0, stdout[-2000:] + err[-2000:]
    evaluated = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for floor in ("raw_pixels", "hog"):
        record = next(r for r in records if r["row"] == floor)
        assert record["seed"] is None
        assert record["pairs_best/auc_roc"] == pytest.approx(evaluated["baselines"][floor]["pairs_best/auc_roc"], abs=1e-12)
        assert f"| {floor} | floor |" in table
    assert "against the best floor" in table
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


def test_a_run_whose_checkpoint_is_gone_is_an_error_naming_it(tmp_path: Path, pairs_dir: Path, capsys: pytest.CaptureFixture) -> None:
    sweep = _sweep(tmp_path / "multirun", seeds=(1,))
    (sweep / "0" / "checkpoints" / "best.ckpt").unlink()
    assert table_loop_closure.main([str(sweep), "--pairs", f"toy={pairs_dir / 'test.csv'}", "--baselines"]) == 2
    assert "best.ckpt does not exist" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--pairs", "no_equals_sign"], "expected NAME=CSV"),
        (["--pairs", "toy=missing.csv"], "missing.csv"),
        ([], "no pair set"),
    ],
)
def test_bad_pair_set_arguments_are_refused(tmp_path: Path, args: list[str], message: str, capsys: pytest.CaptureFixture) -> None:
    sweep = _sweep(tmp_path / "multirun", seeds=(1,))
    assert table_loop_closure.main([str(sweep), *args]) == 2
    assert message in capsys.readouterr().err


def test_a_folder_without_siamese_runs_is_refused(tmp_path: Path, pairs_dir: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert table_loop_closure.main([str(tmp_path / "empty"), "--pairs", f"toy={pairs_dir / 'test.csv'}"]) == 2
    assert "no Siamese training run" in capsys.readouterr().err
