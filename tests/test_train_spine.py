"""vloc-train end to end on a tiny module: run directory, metrics.json, checkpoints, eval and export.

One real training run (two epochs of the tiny fixture, a few seconds) is shared by the
tests of this module; each checks what the run left behind against an independent
computation (checkpoint contents, a hand-counted FLOP figure, a re-evaluation).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from spine_fixtures import TinyNet
from spine_run import TINY, inprocess

from vloc_train.cli import eval as eval_cli
from vloc_train.cli import export as export_cli
from vloc_train.cli import train as train_cli
from vloc_train.run.cost import gflops, parameter_count


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    workdir = tmp_path_factory.mktemp("train")
    code, out, err = inprocess(train_cli.main, [*TINY, "experiment_name=tiny", "trainer.max_epochs=2", "seed=7"], workdir)
    assert code == 0, out[-3000:] + err[-3000:]
    runs = sorted((workdir / "outputs" / "siamese" / "tiny").iterdir())
    assert len(runs) == 1
    return runs[0]


def test_run_directory_layout(run_dir: Path) -> None:
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}_\d{2}-\d{2}-\d{2}", run_dir.name)
    for relative in (".hydra/config.yaml", ".hydra/overrides.yaml", "checkpoints/last.ckpt", "checkpoints/best.ckpt",
                     "metrics.json", "train.log", "csv/metrics.csv", "plots/val_score.png", "plots/test_score.png"):  # fmt: skip
        assert (run_dir / relative).is_file(), relative
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    assert "fitting spine_fixtures.TinyModule" in (run_dir / "train.log").read_text()
    # No temporary files of the atomic checkpoint writer are left behind.
    assert not list((run_dir / "checkpoints").glob(".*.tmp"))


def test_checkpoints_are_safe_to_load_and_carry_the_task(run_dir: Path) -> None:
    for name in ("best.ckpt", "last.ckpt"):
        checkpoint = torch.load(run_dir / "checkpoints" / name, map_location="cpu", weights_only=True)
        assert checkpoint["vloc_task"] == "siamese"
        assert checkpoint["vloc_target"] == "spine_fixtures.TinyModule"
        assert checkpoint["vloc_config"]["data"]["_target_"] == "spine_fixtures.RandomImages"
    last = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert last["epoch"] == 1 and last["global_step"] == 2 * 12  # 96 samples / batch 8 per epoch


def test_metrics_json_matches_the_best_checkpoint(run_dir: Path) -> None:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for key in ("val/auc_roc", "val/accuracy", "test/auc_roc", "test/accuracy", "params", "gflops", "seed", "git_sha"):
        assert key in metrics, key
    assert metrics["seed"] == 7 and metrics["task"] == "siamese" and metrics["experiment"] == "tiny"
    assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", metrics["git_sha"])
    # The val metrics are those of best.ckpt: ModelCheckpoint recorded the same score when it saved it.
    last = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    checkpoint_state = next(state for key, state in last["callbacks"].items() if key.startswith("ModelCheckpoint"))
    assert metrics["val/auc_roc"] == pytest.approx(float(checkpoint_state["best_model_score"]), abs=1e-6)
    assert Path(metrics["best_checkpoint"]) == run_dir / "checkpoints" / "best.ckpt"


def test_params_and_gflops_against_hand_counts(run_dir: Path) -> None:
    metrics = json.loads((run_dir / "metrics.json").read_text())
    net = TinyNet(8)
    assert metrics["params"] == parameter_count(net) + 0  # the module holds only the network
    # conv 3->8 3x3/2 on 16x16 -> 8x8, conv 8->8 3x3/2 -> 4x4, linear 8->1: multiply-adds x 2.
    macs = 8 * 8 * 8 * 3 * 9 + 4 * 4 * 8 * 8 * 9 + 8
    assert metrics["gflops"] == pytest.approx(2 * macs / 1e9, rel=1e-3)
    assert gflops(net, torch.rand(1, 3, 16, 16)) == pytest.approx(2 * macs / 1e9, rel=1e-3)


def test_eval_reproduces_the_test_metrics(run_dir: Path, tmp_path: Path) -> None:
    code, _, err = inprocess(eval_cli.main, [f"ckpt_path={run_dir / 'checkpoints' / 'best.ckpt'}", f"out={tmp_path}"], tmp_path)
    assert code == 0, err[-3000:]
    evaluated = json.loads((tmp_path / "metrics.json").read_text())
    trained = json.loads((run_dir / "metrics.json").read_text())
    for key in ("val/auc_roc", "val/accuracy", "test/auc_roc", "test/accuracy"):
        assert evaluated[key] == pytest.approx(trained[key], abs=1e-9), key
    assert (tmp_path / "plots" / "test_score.png").is_file()


def test_export_verifies_against_pytorch_and_the_runtime_reads_it(run_dir: Path, tmp_path: Path) -> None:
    from vloc_runtime.model import load_onnx

    code, out, err = inprocess(export_cli.main, [f"ckpt_path={run_dir / 'checkpoints' / 'best.ckpt'}"], tmp_path)
    assert code == 0, err[-3000:]
    onnx_path = run_dir / "tiny.onnx"  # default: next to the run, named after the experiment
    assert onnx_path.is_file()
    reported = float(re.search(r"max abs diff ([0-9.e+-]+)", out).group(1))
    assert reported <= 1e-4
    model = load_onnx(onnx_path, "siamese")
    assert model.input_size == (16, 16)
    assert model.metadata["class_names"] == ["green", "red"]
    assert model.metadata["exported_from"]["experiment"] == "tiny"
    assert model.session.get_inputs()[0].shape[0] == "batch"
    # Independent parity check on a batch size never seen at export time.
    checkpoint = torch.load(run_dir / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    net = TinyNet(8)
    net.load_state_dict({key.removeprefix("net."): value for key, value in checkpoint["state_dict"].items() if key.startswith("net.")})
    images = torch.rand(5, 3, 16, 16, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        expected = net.eval()(images).numpy()
    assert np.max(np.abs(model.run(images.numpy())[0] - expected)) <= 1e-5


@pytest.mark.slow
def test_ddp_cpu_runs_two_processes(tmp_path: Path) -> None:
    from spine_run import cli

    run = tmp_path / "ddp"
    result = cli("vloc-train", *TINY, "experiment_name=ddp", "trainer=ddp_cpu", "trainer.max_epochs=2", f"hydra.run.dir={run}", cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    # Each of the 2 processes sees half of the 96 samples: 6 batches of 8 per epoch.
    assert metrics["global_step"] == 2 * 6
    assert (run / "train_ddp_process_1.log").exists()  # the second rank was launched
    assert (run / "checkpoints" / "best.ckpt").is_file() and "test/auc_roc" in metrics


@pytest.mark.slow
def test_multirun_writes_one_directory_per_job(tmp_path: Path) -> None:
    from spine_run import cli

    result = cli("vloc-train", "-m", *TINY, "trainer.max_epochs=1", "seed=1,2", cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    jobs = sorted(tmp_path.glob("multirun/*/*/[0-9]*"))
    assert [job.name for job in jobs] == ["0", "1"]
    assert re.fullmatch(r"\d{4}-\d{2}-\d{2}/\d{2}-\d{2}-\d{2}", f"{jobs[0].parent.parent.name}/{jobs[0].parent.name}")
    seeds = [json.loads((job / "metrics.json").read_text())["seed"] for job in jobs]
    assert seeds == [1, 2]


def test_mlflow_logger_writes_a_local_sqlite_store(tmp_path: Path) -> None:
    """logger=mlflow: a debug run logs into <run>/mlflow.db, read back with MLflow's own client (no server)."""
    mlflow = pytest.importorskip("mlflow")
    code, out, err = inprocess(train_cli.main, [*TINY, "debug=limit", "logger=mlflow", "seed=3"], tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    (run_dir,) = sorted((tmp_path / "outputs" / "siamese" / "default_debug_limit").iterdir())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    client = mlflow.tracking.MlflowClient(tracking_uri=f"sqlite:///{run_dir / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("default_debug_limit")
    (logged,) = client.search_runs([experiment.experiment_id])
    assert logged.data.tags["seed"] == "3"
    # The last validation is the re-validation of best.ckpt, whose figures metrics.json records.
    history = client.get_metric_history(logged.info.run_id, "val/auc_roc")
    assert len(history) >= 2  # every epoch's validation, then the best checkpoint's
    assert history[-1].value == pytest.approx(metrics["val/auc_roc"], abs=1e-6)
    assert client.get_metric_history(logged.info.run_id, "train/loss")
