"""Building blocks of the Hydra entry points: objects from config, resume, module checks."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from omegaconf import DictConfig, ListConfig, OmegaConf
from vloc_runtime.subcommands import CommandError

from vloc_train.lit.base import VlocModule

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _chosen_option(group: str, default: str) -> str:
    """``${vloc_choice:experiment,default}``: the option chosen for a config group (Hydra's runtime.choices)."""
    from hydra.core.hydra_config import HydraConfig

    chosen = HydraConfig.get().runtime.choices.get(group) if HydraConfig.initialized() else None
    return str(chosen) if chosen not in (None, "None", "null") else default


if not OmegaConf.has_resolver("vloc_choice"):
    OmegaConf.register_new_resolver("vloc_choice", _chosen_option)


def log_lightning_to_file() -> None:
    """Lightning's own logger does not propagate to the root logger: give it Hydra's train.log handler too."""
    lightning_logger = logging.getLogger("lightning.pytorch")
    root_handlers = logging.getLogger().handlers
    for handler in list(lightning_logger.handlers):
        if isinstance(handler, logging.FileHandler) and handler not in root_handlers:
            lightning_logger.removeHandler(handler)  # left over from an earlier run in this process
    for handler in root_handlers:
        if isinstance(handler, logging.FileHandler) and handler not in lightning_logger.handlers:
            lightning_logger.addHandler(handler)


def instantiate_group(group: DictConfig | None) -> list[Any]:
    """Every ``_target_`` entry of a dict-of-configs group (callbacks, logger), in file order."""
    if not group:
        return []
    if not isinstance(group, DictConfig):
        raise CommandError(f"expected a mapping of configs with _target_, got {type(group).__name__}")
    return [hydra.utils.instantiate(entry, _convert_="all") for entry in group.values() if isinstance(entry, DictConfig) and "_target_" in entry]


def build_module(cfg: DictConfig) -> VlocModule:
    """The task's LightningModule from ``cfg.model``; refuses a module of another task."""
    if cfg.get("model") is None:
        raise CommandError("no model chosen; pass experiment=NAME (see configs/experiment/) or model=NAME data=NAME")
    module = hydra.utils.instantiate(cfg.model, _convert_="all")
    if not isinstance(module, VlocModule):
        raise CommandError(f"model target {cfg.model._target_} is not a vloc_train.lit.base.VlocModule")
    task = cfg.get("task")
    if task is not None and module.task != task.name:
        raise CommandError(f"model {cfg.model._target_} is task '{module.task}', but task={task.name} was chosen")
    if task is not None and module.monitor and module.monitor != task.monitor:
        # best.ckpt is chosen on task.monitor: it must be the metric the module itself optimises.
        raise CommandError(f"model {cfg.model._target_} monitors {module.monitor}, but task.monitor is {task.monitor}; set task.monitor={module.monitor}")
    return module


def build_datamodule(cfg: DictConfig) -> L.LightningDataModule:
    if cfg.get("data") is None:
        raise CommandError("no data chosen; pass experiment=NAME (see configs/experiment/) or data=NAME")
    return hydra.utils.instantiate(cfg.data, _convert_="all")


def run_config(cfg: DictConfig) -> dict[str, Any]:
    """What a checkpoint needs to rebuild its run: model, data and task configs as plain containers."""
    # Resolve each node in place (it keeps its parent), so ${paths.*} and ${seed} interpolations resolve.
    keep = {}
    for key in ("model", "data", "task", "experiment_name", "seed"):
        value = cfg.get(key)
        keep[key] = OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value
    return keep  # type: ignore[return-value]


def resume_overrides(argv: list[str]) -> list[str]:
    """``ckpt_path=<run>/checkpoints/last.ckpt``: continue in <run>, with the run's own overrides first.

    Later (user) overrides still win, so ``trainer.max_epochs=20`` extends a finished run.
    """
    ckpt = next((arg.split("=", 1)[1] for arg in argv if arg.startswith("ckpt_path=")), None)
    if ckpt is None or "-m" in argv or "--multirun" in argv or ckpt in ("", "null"):
        return argv
    checkpoint = Path(ckpt).expanduser().resolve()
    run_dir = checkpoint.parent.parent
    saved = run_dir / ".hydra" / "overrides.yaml"
    if checkpoint.parent.name != "checkpoints" or not saved.is_file():
        return argv
    previous = [str(item) for item in OmegaConf.load(saved) if not str(item).startswith(("ckpt_path=", "hydra."))]
    user = [arg for arg in argv if not arg.startswith("ckpt_path=")]
    return [*previous, *user, f"ckpt_path={checkpoint}", f"hydra.run.dir={run_dir}"]


def hydra_argv(argv: list[str] | None) -> list[str]:
    return list(sys.argv[1:] if argv is None else argv)


def as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, ListConfig | list | tuple):
        return list(value)
    return [value]
