"""The detection and segmentation datamodules render the synthetic set only into its own folder.

``data/markers.yaml``, ``data/objects.yaml`` and ``data/segmentation.yaml`` name that folder
``generated_dir`` (``datasets/<preset>_<generate_size>``); a dataset path the user names is never
rendered into, and a missing one is a one-line error (as for the pairs datamodule,
tests/test_eval_cli.py). ``synth.generate`` is replaced by a recorder, so nothing is rendered here.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from spine_run import inprocess

from vloc_train.cli import train as train_cli
from vloc_train.run.spine import CONFIG_DIR


@pytest.fixture
def rendered(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, Path, str]]:
    calls: list[tuple[str, Path, str]] = []

    def record(preset: str, out: Path, seed: int = 0, size: str = "small") -> Path:
        calls.append((preset, Path(out), size))
        return Path(out)

    import vloc_train.data.synth as synth

    monkeypatch.setattr(synth, "generate", record)
    return calls


def _datamodule(data: str, root: Path, *overrides: str):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[f"data={data}", f"paths.root_dir={root}", *overrides])
    return instantiate(cfg.data, _convert_="all")


@pytest.mark.parametrize(("data", "key", "named"), [
    ("markers", "dataset_yaml", "mine/dataset.yaml"),
    ("objects", "dataset_yaml", "mine/dataset.yaml"),
    ("segmentation", "data_dir", "mine"),
])  # fmt: skip
def test_a_named_missing_dataset_is_an_error_not_a_generated_set(tmp_path: Path, rendered: list, data: str, key: str,
                                                                   named: str) -> None:
    datamodule = _datamodule(data, tmp_path, f"data.{key}={tmp_path / named}")
    datamodule.prepare_data()
    with pytest.raises(Exception, match="never generated") as raised:
        datamodule.setup("fit")
    assert rendered == [], "the synthetic set was rendered into a path the user named"
    assert not (tmp_path / "mine").exists()
    message = str(raised.value)
    assert "\n" not in message and str(tmp_path / "mine") in message


@pytest.mark.parametrize(("data", "preset"), [("markers", "markers"), ("objects", "objects"), ("segmentation", "segmentation")])
def test_the_synthetic_default_folder_is_still_generated(tmp_path: Path, rendered: list, monkeypatch: pytest.MonkeyPatch,
                                                         data: str, preset: str) -> None:
    default = tmp_path / "datasets" / f"{preset}_small"
    datamodule = _datamodule(data, tmp_path)
    datamodule.prepare_data()
    assert rendered == [(preset, default, "small")]
    # The same folder spelt relative to the working directory is still the synthetic default.
    monkeypatch.chdir(tmp_path)
    key, value = ("dataset_yaml", f"datasets/{preset}_small/dataset.yaml") if data != "segmentation" else ("data_dir", f"datasets/{preset}_small")
    _datamodule(data, tmp_path, f"data.{key}={value}").prepare_data()
    assert len(rendered) == 2 and rendered[1][1].resolve() == default.resolve()


def test_every_experiment_generates_only_its_own_synthetic_folder() -> None:
    """Each experiment on a synthetic set keeps rendering it on first use: its path is generated_dir's."""
    checked = 0
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        for path in sorted((CONFIG_DIR / "experiment").glob("*.yaml")):
            cfg = compose("train", overrides=[f"experiment={path.stem}", "paths.root_dir=/r"])
            target = str(cfg.data.get("_target_", ""))
            if not target.endswith(("DetectionDataModule", "SegmentationDataModule")) or not cfg.data.generate_if_missing:
                continue
            folder = Path(cfg.data.dataset_yaml).parent if "dataset_yaml" in cfg.data else Path(cfg.data.data_dir)
            assert str(folder) == cfg.data.generated_dir, path.stem
            assert folder.name == f"{cfg.data.preset}_{cfg.data.generate_size}", path.stem
            checked += 1
        cfg = compose("train", overrides=["experiment=yolov8n_cpu", "paths.root_dir=/r", "data.dataset_yaml=/elsewhere/d.yaml"])
        assert cfg.data.generated_dir == "/r/datasets/markers_small"
    assert checked >= 20  # the detection and segmentation rows (small and paper sizes)


@pytest.mark.parametrize(("experiment", "override"), [
    ("yolov8n_cpu", "data.dataset_yaml={missing}/dataset.yaml"),
    ("yolov5s_psp_cpu", "data.data_dir={missing}"),
])  # fmt: skip
def test_vloc_train_on_a_missing_named_dataset_fails_in_one_line(tmp_path: Path, rendered: list, experiment: str,
                                                                  override: str) -> None:
    missing = tmp_path / "no_such_dataset"
    code, out, err = inprocess(train_cli.main, [f"experiment={experiment}", override.format(missing=missing),
                                                f"hydra.run.dir={tmp_path / 'run'}"], tmp_path)  # fmt: skip
    assert code == 2, out[-2000:] + err[-2000:]
    assert rendered == [] and not missing.exists()
    errors = [line for line in err.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("vloc-train: error:") and str(missing) in errors[0], err
