"""Bad input gives one clear line and exit code 2, never a traceback from deep inside."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from spine_fixtures import TinyDetectModule
from spine_run import TINY, inprocess

from vloc_train.cli import eval as eval_cli
from vloc_train.cli import export as export_cli
from vloc_train.cli import train as train_cli


def error_line(code: int, stderr: str) -> str:
    """The single error line; fails the test if the exit code or the shape of stderr is wrong."""
    assert code == 2, f"exit code {code}, stderr:\n{stderr[-2000:]}"
    assert "Traceback" not in stderr, stderr[-3000:]
    errors = [line for line in stderr.splitlines() if ": error: " in line]
    assert len(errors) == 1, stderr[-2000:]
    return errors[0]


def detect_checkpoint(path: Path) -> Path:
    """What TinyDetectModule's on_save_checkpoint writes, without a training run."""
    module = TinyDetectModule()
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams), "epoch": 0, "global_step": 0}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)
    return path


def test_unknown_experiment(tmp_path: Path) -> None:
    line = error_line(*inprocess(train_cli.main, ["experiment=no_such_paper_row"], tmp_path)[::2])
    assert "unknown experiment 'no_such_paper_row'" in line and "quickstart" in line


def test_unknown_trainer_preset(tmp_path: Path) -> None:
    line = error_line(*inprocess(train_cli.main, [*TINY, "trainer=tpu"], tmp_path)[::2])
    assert "unknown trainer 'tpu'" in line and "ddp_cpu" in line


def test_missing_data_file(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "train.csv"
    line = error_line(*inprocess(train_cli.main, [*TINY, f"+data.missing_file={missing}", "trainer.max_epochs=1"], tmp_path)[::2])
    assert str(missing) in line


def test_missing_pairs_folder_with_the_real_datamodule(tmp_path: Path) -> None:
    missing = tmp_path / "no_pairs_here"
    arguments = ["experiment=quickstart", f"data.data_dir={missing}", "data.generate_if_missing=false", "trainer.max_epochs=1"]
    line = error_line(*inprocess(train_cli.main, arguments, tmp_path)[::2])
    assert str(missing) in line


def test_corrupt_image_in_a_pairs_set(tmp_path: Path) -> None:
    data = tmp_path / "pairs"
    (data / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for index in range(8):
        cv2.imwrite(str(data / "images" / f"{index}.png"), rng.integers(0, 255, (32, 32, 3), dtype=np.uint8))
    (data / "images" / "3.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    rows = "image_a,image_b,label\n" + "".join(f"images/{a}.png,images/{b}.png,{int(a % 2 == 0)}\n" for a, b in ((0, 1), (2, 3), (4, 5), (6, 7)))
    for name in ("train.csv", "val.csv", "test.csv"):
        (data / name).write_text(rows)
    arguments = ["experiment=quickstart", f"data.data_dir={data}", "data.generate_if_missing=false", "trainer.max_epochs=1"]
    line = error_line(*inprocess(train_cli.main, arguments, tmp_path)[::2])
    assert "3.png" in line


def test_checkpoint_of_another_task(tmp_path: Path) -> None:
    checkpoint = detect_checkpoint(tmp_path / "detect.ckpt")
    line = error_line(*inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", "task=siamese"], tmp_path)[::2])
    assert "checkpoint of task 'detect'" in line and "'siamese'" in line
    # Resuming a siamese run from it is refused before any training starts.
    line = error_line(*inprocess(train_cli.main, [*TINY, f"ckpt_path={checkpoint}"], tmp_path)[::2])
    assert "checkpoint of task 'detect'" in line


def test_corrupt_and_foreign_checkpoints(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"\x00" * 100)
    line = error_line(*inprocess(export_cli.main, [f"ckpt_path={garbage}"], tmp_path)[::2])
    assert "cannot read checkpoint" in line
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "epoch": 3}, foreign)
    line = error_line(*inprocess(export_cli.main, [f"ckpt_path={foreign}"], tmp_path)[::2])
    assert "not a vloc checkpoint" in line
    line = error_line(*inprocess(eval_cli.main, [f"ckpt_path={tmp_path / 'missing.ckpt'}"], tmp_path)[::2])
    assert "checkpoint not found" in line


def test_eval_without_checkpoint(tmp_path: Path) -> None:
    line = error_line(*inprocess(eval_cli.main, [], tmp_path)[::2])
    assert "ckpt_path" in line


def test_onnx_without_vloc_metadata(tmp_path: Path) -> None:
    from vloc_runtime.cli import main as runtime_main

    plain = tmp_path / "plain.onnx"
    torch.onnx.export(torch.nn.Linear(4, 2), (torch.rand(1, 4),), str(plain), dynamo=False)
    code, _, stderr = inprocess(runtime_main, ["info", "--model", str(plain)], tmp_path)
    line = error_line(code, stderr)
    assert "no vloc metadata" in line and str(plain) in line


@pytest.mark.parametrize("command", [train_cli.main, eval_cli.main, export_cli.main])
def test_help_teaches(command, tmp_path: Path) -> None:
    code, out, _ = inprocess(command, ["--help"], tmp_path)
    assert code == 0 and "Powered by Hydra" in out and "== Config ==" in out
