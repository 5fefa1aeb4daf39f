"""Provenance a user can follow: one config hash per run, the resolved config beside Hydra's, run folders.

One tiny training run with ``export_onnx=true`` and an after-run hook that calls the runtime
is shared by the tests here; they check that metrics.json, the checkpoints, the ONNX file and
``.hydra/resolved.yaml`` name the same hash, that train.log holds the export and runtime lines,
and that failed ``vloc-export`` / ``vloc-eval`` commands leave no run folder behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf
from spine_run import TINY, inprocess

from vloc_train.cli import eval as eval_cli
from vloc_train.cli import export as export_cli
from vloc_train.cli import train as train_cli
from vloc_train.run import provenance
from vloc_train.run.spine import CONFIG_DIR


def runtime_info(run_dir: str, metrics: dict) -> None:
    """After-run hook for the test run: the runtime's own ``info`` report on the exported file (it prints)."""
    from vloc_runtime.cli import main as runtime_main

    print("after-run hook: runtime info follows")
    assert runtime_main(["info", "--model", str(metrics["onnx"])]) == 0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    workdir = tmp_path_factory.mktemp("provenance")
    arguments = [*TINY, "experiment_name=traced", "trainer.max_epochs=1", "seed=5", "export_onnx=true",
                 "+after_run._target_=test_provenance.runtime_info"]  # fmt: skip
    code, out, err = inprocess(train_cli.main, arguments, workdir)
    assert code == 0, out[-3000:] + err[-3000:]
    (run,) = sorted((workdir / "outputs" / "siamese" / "traced").iterdir())
    return run


def test_one_config_hash_in_metrics_checkpoints_onnx_and_resolved_config(run_dir: Path) -> None:
    from vloc_runtime.model import load_onnx

    metrics = json.loads((run_dir / "metrics.json").read_text())
    recorded = metrics["config_hash"]
    assert len(recorded) == 12 and int(recorded, 16) >= 0
    # Recomputed from the resolved config the run saved: the user's way to check a hash.
    resolved = provenance.read_resolved_config(run_dir / ".hydra" / provenance.RESOLVED_CONFIG)
    assert provenance.config_hash(resolved) == recorded
    assert f"config_hash: {recorded}" in (run_dir / ".hydra" / provenance.RESOLVED_CONFIG).read_text()
    for name in ("best.ckpt", "last.ckpt"):
        checkpoint = torch.load(run_dir / "checkpoints" / name, map_location="cpu", weights_only=True)
        assert checkpoint["vloc_config"]["config_hash"] == recorded, name
        assert checkpoint["vloc_config"]["git_sha"] == metrics["git_sha"]
    exported_from = load_onnx(run_dir / "traced.onnx", "siamese").metadata["exported_from"]
    assert exported_from["config_hash"] == recorded
    assert exported_from["git_sha"] == metrics["git_sha"]
    assert metrics["onnx"] == str(run_dir / "traced.onnx")


def test_resolved_config_has_no_interpolations_and_matches_the_run(run_dir: Path) -> None:
    hydra_config = (run_dir / ".hydra" / "config.yaml").read_text()
    assert "${" in hydra_config  # Hydra keeps them: the reason the resolved file exists
    text = (run_dir / ".hydra" / provenance.RESOLVED_CONFIG).read_text()
    assert "${" not in text
    resolved = provenance.read_resolved_config(run_dir / ".hydra" / provenance.RESOLVED_CONFIG)
    assert resolved["seed"] == 5 and resolved["experiment_name"] == "traced"
    assert resolved["paths"]["output_dir"] == str(run_dir)
    # Resolving Hydra's own file with the run's paths gives the same model section.
    assert OmegaConf.to_container(OmegaConf.load(run_dir / ".hydra" / "config.yaml").model) == resolved["model"]


def test_another_seed_changes_the_hash_but_not_the_seedless_hash(tmp_path: Path) -> None:
    hashes = []
    for seed in (1, 2):
        GlobalHydra.instance().clear()
        with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
            cfg = compose("train", overrides=[*TINY, f"seed={seed}", "+data.seed=${seed}", f"paths.root_dir={tmp_path}", f"paths.output_dir={tmp_path}"])
        run = provenance.run_provenance(cfg)
        hashes.append((run.config_hash, run.config_hash_without_seed))
    GlobalHydra.instance().clear()
    assert hashes[0][0] != hashes[1][0]
    assert hashes[0][1] == hashes[1][1]  # data.seed follows ${seed}: held at 0 as well


def test_train_log_holds_the_export_and_after_run_lines(run_dir: Path) -> None:
    log = (run_dir / "train.log").read_text()
    assert "fitting spine_fixtures.TinyModule" in log
    assert "config_hash " + json.loads((run_dir / "metrics.json").read_text())["config_hash"] in log
    assert f"exported {run_dir / 'traced.onnx'}" in log and "max abs diff" in log
    assert "after-run hook: runtime info follows" in log
    assert "vloc_task" in log  # a line vloc-runtime info printed about the file


def test_debug_runs_keep_the_experiment_name_in_their_path(tmp_path: Path) -> None:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        for debug in ("fdr", "limit", "overfit"):
            cfg = compose("train", overrides=["experiment=quickstart", f"debug={debug}", f"paths.root_dir={tmp_path}"], return_hydra_config=True)
            from hydra.core.hydra_config import HydraConfig

            HydraConfig.instance().set_config(cfg)
            assert cfg.experiment_name == f"quickstart_debug_{debug}"
            assert f"/outputs/siamese/quickstart_debug_{debug}/" in cfg.hydra.run.dir
    GlobalHydra.instance().clear()


@pytest.mark.parametrize(("command", "main"), [("export", export_cli.main), ("eval", eval_cli.main)])
def test_a_failed_command_leaves_no_output_folder(command: str, main, tmp_path: Path) -> None:
    code, _, err = inprocess(main, [f"ckpt_path={tmp_path / 'missing.ckpt'}"], tmp_path)
    assert code == 2 and "missing.ckpt" in err
    assert not (tmp_path / "outputs").exists(), sorted((tmp_path / "outputs").rglob("*"))


def test_a_successful_export_keeps_its_log(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "again.onnx"
    code, stdout, err = inprocess(export_cli.main, [f"ckpt_path={run_dir / 'checkpoints' / 'best.ckpt'}", f"export.out={out}"], tmp_path)
    assert code == 0, err[-3000:]
    (log_file,) = (tmp_path / "outputs" / "export").glob("*/export.log")
    assert f"exported {out}" in log_file.read_text() and f"exported {out}" in stdout


def _provenance_of(overrides: list[str]) -> provenance.RunProvenance:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        cfg = compose("train", overrides=[*TINY, *overrides])
    GlobalHydra.instance().clear()
    return provenance.run_provenance(cfg)


def test_the_hash_names_the_config_not_the_folder_it_ran_in(tmp_path: Path) -> None:
    here = _provenance_of([f"paths.root_dir={tmp_path / 'a'}", f"paths.output_dir={tmp_path / 'a' / 'run1'}"])
    there = _provenance_of([f"paths.root_dir={tmp_path / 'b'}", f"paths.output_dir={tmp_path / 'b' / 'multirun' / '0'}"])
    # The run folder reaches the config through trainer.default_root_dir, checkpoint and logger dirs.
    assert here.resolved["trainer"]["default_root_dir"] != there.resolved["trainer"]["default_root_dir"]
    assert here.config_hash == there.config_hash
    other = _provenance_of([f"paths.root_dir={tmp_path / 'a'}", f"paths.output_dir={tmp_path / 'a' / 'run1'}", "+model.lr=0.01"])
    assert other.config_hash != here.config_hash
