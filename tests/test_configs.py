"""Every file in configs/ composes, resolves and instantiates, none skipped.

Discovered from the tree, so configs other engineers add are covered without editing this
file. Each group option is composed into train.yaml (or its own primary config) and every
``_target_`` it defines is built. GPU trainer presets are instantiated with the accelerator
switched to CPU when no GPU is present (everything else in them is still checked).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import hydra
import lightning as L
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from vloc_train.lit.base import VlocModule
from vloc_train.run.spine import CONFIG_DIR, instantiate_group

PRIMARY = ("train", "eval", "export", "bench")
REPO = CONFIG_DIR.parent


def _options() -> list[tuple[str, str]]:
    found = []
    for path in sorted(CONFIG_DIR.rglob("*.yaml")):
        relative = path.relative_to(CONFIG_DIR)
        if len(relative.parts) == 1:
            assert relative.stem in PRIMARY, f"unexpected top-level config {relative}; add it to PRIMARY and a test"
            continue
        group = relative.parts[0]
        option = "/".join((*relative.parts[1:-1], relative.stem))
        # hydra/launcher/x.yaml style nesting: the group is the folder path.
        if group == "hydra" and len(relative.parts) > 2:
            group, option = "/".join(relative.parts[:-1]), relative.stem
        found.append((group, option))
    return found


OPTIONS = _options()


def _default_groups(config_name: str) -> set[str]:
    """Groups the primary config's defaults list names (an override of others needs ``+``)."""
    defaults = OmegaConf.load(CONFIG_DIR / f"{config_name}.yaml").get("defaults", [])
    return {str(next(iter(entry))).removeprefix("override ").lstrip("/") for entry in defaults if isinstance(entry, dict | DictConfig)}


def _instantiate_targets(node: object) -> int:
    """Instantiate ``node`` if it has a _target_, else each direct child that has one; returns how many."""
    if isinstance(node, DictConfig):
        if "_target_" in node:
            hydra.utils.instantiate(node, _convert_="all")
            return 1
        return sum(_instantiate_targets(child) for child in node.values() if isinstance(child, DictConfig) and "_target_" in child)
    return 0


def _compose(config_name: str, overrides: list[str], tmp_path: Path) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        cfg = compose(
            config_name,
            overrides=[*overrides, f"paths.root_dir={REPO}", f"paths.output_dir={tmp_path}"],
            return_hydra_config=True,
        )
    HydraConfig.instance().set_config(cfg)
    # Everything outside hydra.* resolves (hydra.* needs a running job and is Hydra's business).
    OmegaConf.to_container(OmegaConf.masked_copy(cfg, [key for key in cfg if key != "hydra"]), resolve=True, throw_on_missing=False)
    return cfg


def _instantiate_trainer(cfg: DictConfig) -> L.Trainer:
    trainer_cfg = cfg.trainer.copy()
    if trainer_cfg.get("accelerator") == "gpu" and not torch.cuda.is_available():
        trainer_cfg.accelerator, trainer_cfg.devices, trainer_cfg.precision = "cpu", 1, "32-true"
        if "strategy" in trainer_cfg:
            trainer_cfg.strategy = "auto"
        if "sync_batchnorm" in trainer_cfg:
            trainer_cfg.sync_batchnorm = False
    trainer = hydra.utils.instantiate(trainer_cfg, logger=False, enable_progress_bar=False, enable_model_summary=False)
    assert isinstance(trainer, L.Trainer)
    return trainer


_BUILT_MODELS: dict[str, VlocModule] = {}


def _build_model(node: DictConfig) -> VlocModule:
    """Instantiate a model config; an identical resolved config already built is reused (it proves nothing new)."""
    key = json.dumps(OmegaConf.to_container(node, resolve=True), sort_keys=True, default=str)
    if key not in _BUILT_MODELS:
        _BUILT_MODELS.clear()  # keep at most one network in memory
        _BUILT_MODELS[key] = hydra.utils.instantiate(node, _convert_="all")
    return _BUILT_MODELS[key]


def _instantiate_run(cfg: DictConfig) -> None:
    if cfg.get("model") is not None:
        module = _build_model(cfg.model)
        assert isinstance(module, VlocModule), f"{cfg.model._target_} is not a VlocModule"
        if cfg.get("task") is not None:
            assert module.task == cfg.task.name, f"model task {module.task!r} != task {cfg.task.name!r}"
            assert module.monitor == cfg.task.monitor, f"module monitors {module.monitor}, task config {cfg.task.monitor}"
    if cfg.get("data") is not None:
        assert isinstance(hydra.utils.instantiate(cfg.data, _convert_="all"), L.LightningDataModule)
    for callback in instantiate_group(cfg.get("callbacks")):
        assert isinstance(callback, L.Callback)
    for logger in instantiate_group(cfg.get("logger")):
        assert hasattr(logger, "log_metrics")
    if cfg.get("trainer") is not None:
        _instantiate_trainer(cfg)


def test_every_config_file_is_covered() -> None:
    groups = {group for group, _ in OPTIONS}
    for required in ("task", "trainer", "logger", "callbacks", "paths", "hydra", "debug", "experiment"):
        assert required in groups, f"configs/{required}/ is missing"
    assert {"cpu", "gpu", "ddp", "ddp_cpu"} <= {option for group, option in OPTIONS if group == "trainer"}
    assert {"fdr", "overfit", "limit"} <= {option for group, option in OPTIONS if group == "debug"}


@pytest.mark.parametrize("config_name", PRIMARY)
def test_primary_config_composes(config_name: str, tmp_path: Path) -> None:
    overrides = ["ckpt_path=unused.ckpt"] if config_name in ("eval", "export") else []
    cfg = _compose(config_name, overrides, tmp_path)
    assert cfg.hydra.run.dir
    _instantiate_run(cfg)


@pytest.mark.parametrize(("group", "option"), OPTIONS, ids=[f"{g}/{o}" for g, o in OPTIONS])
def test_group_option_instantiates(group: str, option: str, tmp_path: Path) -> None:
    primary = "train"
    extra_group = group not in _default_groups(primary) and not group.startswith("hydra")
    overrides = [f"+{group}={option}" if extra_group else f"{group}={option}"]
    if group == "hydra":
        overrides = [f"hydra={option}"]
    elif group.startswith("hydra/"):
        overrides = [f"{group}={option}"]
    cfg = _compose(primary, overrides, tmp_path)
    if group == "model":
        # A model alone: build it against its own task (the experiment usually sets that).
        # A model alone (experiments check that its task and monitor agree with the task config).
        module = _build_model(cfg.model)
        assert isinstance(module, VlocModule) and module.task in ("siamese", "detect", "segment")
        assert module.monitor.startswith("val/") and module.monitor_mode in ("min", "max")
        return
    if group == "hparams_search":
        sweeper = cfg.hydra.sweeper
        assert "optuna" in sweeper._target_.lower() or "sweeper" in sweeper._target_.lower()
        assert sweeper.get("params"), f"hparams_search/{option} defines no search space"
        hydra.utils.instantiate(sweeper.sampler)
        # The search space must exist in at least one experiment it can be combined with.
        # Checked against the experiment its usage line names ("-m experiment=NAME ..."), else against all.
        named = re.findall(r"experiment=(\w+)", (CONFIG_DIR / group / f"{option}.yaml").read_text())
        experiments = named[:1] or [o for g, o in OPTIONS if g == "experiment"]
        fitting = [
            name for name in experiments
            if all(OmegaConf.select(_compose(primary, [f"experiment={name}", *overrides], tmp_path), key) is not None for key in sweeper.params)
        ]  # fmt: skip
        assert fitting, f"hparams_search/{option} searches {list(sweeper.params)}, which no experiment defines"
        return
    if group.startswith("hydra"):
        assert cfg.hydra.launcher._target_
        hydra.utils.get_class(cfg.hydra.launcher._target_)
        return
    if extra_group:
        # A group of its own (e.g. augment/): build what it defines.
        if group in cfg:
            _instantiate_targets(cfg[group])
        return
    _instantiate_run(cfg)


def test_run_directory_is_named_after_task_and_experiment(tmp_path: Path) -> None:
    unnamed = [o for g, o in OPTIONS if g == "experiment" and "experiment_name" not in (CONFIG_DIR / g / f"{o}.yaml").read_text()]
    assert unnamed, "every experiment sets experiment_name; nothing to check the default against"
    cfg = _compose("train", [f"experiment={unnamed[0]}"], tmp_path)
    assert cfg.experiment_name == unnamed[0]
    assert cfg.hydra.run.dir.startswith(f"{REPO}/outputs/{cfg.task.name}/{unnamed[0]}/")
    assert _compose("train", [], tmp_path).experiment_name == "default"
