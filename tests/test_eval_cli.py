"""``vloc-eval`` on the Siamese family: which data it reads, which threshold the test stage uses.

The checkpoint is an untrained Siamese YOLOv5 (16-d embedding, 32 px) written in Lightning's
checkpoint layout with the vloc keys, so these tests need no training; its stored threshold is a
sentinel no validation would choose, which tells the training threshold apart from a fresh one.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from siamese_data import make_pairs_dataset
from spine_run import inprocess

from vloc_train.cli import eval as eval_cli
from vloc_train.data.pairs_datamodule import PairDataModule
from vloc_train.lit.base import CHECKPOINT_CONFIG_KEY, CHECKPOINT_TARGET_KEY, CHECKPOINT_TASK_KEY
from vloc_train.lit.siamese import SiameseModule

SENTINEL_THRESHOLD = 123.0


def write_untrained_checkpoint(path: Path, data_dir: Path | None = None) -> Path:
    torch.manual_seed(0)
    module = SiameseModule(backbone="yolov5", embedding_dim=16, input_size=[32, 32], bn_momentum=0.1)
    module.distance_threshold.fill_(SENTINEL_THRESHOLD)
    data = {"_target_": "vloc_train.data.pairs_datamodule.PairDataModule", "data_dir": str(data_dir), "image_size": 32,
            "batch_size": 6, "augment": False, "generate_if_missing": False} if data_dir else {}  # fmt: skip
    checkpoint = {
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        "pytorch-lightning_version": "2.5.0",
        "epoch": 0,
        "global_step": 0,
        CHECKPOINT_TASK_KEY: module.task,
        CHECKPOINT_TARGET_KEY: f"{SiameseModule.__module__}.{SiameseModule.__qualname__}",
        CHECKPOINT_CONFIG_KEY: {"data": data, "experiment_name": "untrained"} if data else {},
    }
    torch.save(checkpoint, path)
    return path


@pytest.fixture(scope="module")
def pairs_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval_pairs") / "pairs"
    return make_pairs_dataset(root, places=6, pairs_per_split={"train": 12, "val": 24, "test": 24}, image_size=40)


def test_missing_named_data_dir_is_an_error_not_a_generated_set(tmp_path: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt")
    missing = tmp_path / "no_such_dataset"
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", "data=pairs", f"data.data_dir={missing}",
                                               "data.image_size=32", f"out={tmp_path / 'eval'}"], tmp_path)  # fmt: skip
    assert code != 0, out[-2000:]
    assert not missing.exists(), "vloc-eval rendered the synthetic set into a folder the user named"
    errors = [line for line in err.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("vloc-eval: error:") and str(missing) in errors[0], err
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_a_named_folder_without_pairs_is_never_rendered_into(tmp_path: Path) -> None:
    folder = tmp_path / "my_images"
    folder.mkdir()
    (folder / "note.txt").write_text("mine\n")
    module = PairDataModule(data_dir=str(folder), generated_dir=str(tmp_path / "pairs_small"), generate_if_missing=True)
    with pytest.raises(Exception, match="pairs CSV|train.csv"):
        module.prepare_data()
        module.setup()
    assert sorted(p.name for p in folder.iterdir()) == ["note.txt"]


def test_the_synthetic_default_folder_is_still_generated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rendered: list[tuple[str, Path, str]] = []

    def fake_generate(preset: str, out: Path, seed: int = 0, size: str = "small") -> Path:
        rendered.append((preset, Path(out), size))
        return Path(out)

    import vloc_train.data.synth as synth

    monkeypatch.setattr(synth, "generate", fake_generate)
    default = tmp_path / "datasets" / "pairs_small"
    PairDataModule(data_dir=str(default), generated_dir=str(default), generate_if_missing=True).prepare_data()
    assert rendered == [("pairs", default, "small")]
    # The same folder spelt differently (relative to the working directory) is still the default.
    monkeypatch.chdir(tmp_path)
    PairDataModule(data_dir="datasets/pairs_small", generated_dir=str(default), generate_if_missing=True).prepare_data()
    assert len(rendered) == 2


def test_configs_generate_only_their_own_synthetic_folder() -> None:
    """pairs.yaml renders into the folder its preset and size name; an experiment's data_dir matches it."""
    from hydra import compose, initialize_config_dir

    from vloc_train.run.spine import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        for experiment in ("quickstart", "siamese_yolov5_cpu", "siamese_yolov5"):
            cfg = compose("train", overrides=[f"experiment={experiment}", "paths.root_dir=/r"], return_hydra_config=False)
            assert cfg.data.generated_dir == cfg.data.data_dir, experiment
        cfg = compose("train", overrides=["experiment=quickstart", "paths.root_dir=/r", "data.data_dir=/elsewhere"])
        assert cfg.data.generated_dir == "/r/datasets/pairs_small" != cfg.data.data_dir


def test_test_stage_uses_the_threshold_chosen_on_validation(tmp_path: Path, pairs_dir: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt", pairs_dir)
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", f"out={tmp_path / 'eval'}"], tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["val/threshold"] != pytest.approx(SENTINEL_THRESHOLD)
    assert metrics["test/threshold"] == pytest.approx(metrics["val/threshold"])


def test_test_only_uses_the_checkpoint_threshold(tmp_path: Path, pairs_dir: Path) -> None:
    checkpoint = write_untrained_checkpoint(tmp_path / "untrained.ckpt", pairs_dir)
    code, out, err = inprocess(eval_cli.main, [f"ckpt_path={checkpoint}", "stages=[test]", f"out={tmp_path / 'eval'}"], tmp_path)
    assert code == 0, out[-3000:] + err[-3000:]
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["test/threshold"] == pytest.approx(SENTINEL_THRESHOLD)
