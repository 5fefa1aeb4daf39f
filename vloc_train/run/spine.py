"""Building blocks of the Hydra entry points: objects from config, resume, module checks, run folders."""

from __future__ import annotations

import logging
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TextIO

import hydra
import lightning as L
from omegaconf import DictConfig, ListConfig, OmegaConf
from vloc_runtime.subcommands import CommandError

from vloc_train.lit.base import VlocModule
from vloc_train.run.provenance import RunProvenance

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _chosen_option(group: str, default: str, *, _root_: DictConfig | None = None) -> str:
    """``${vloc_choice:experiment,default}``: the option chosen for a config group (Hydra's runtime.choices).

    Read from the config's own ``hydra`` node while it has one (the sweeper and launcher configs
    resolve before any job, when HydraConfig is not set yet), else from the running job's HydraConfig.
    """
    from hydra.core.hydra_config import HydraConfig

    choices = None
    if isinstance(_root_, DictConfig) and "hydra" in _root_:
        choices = OmegaConf.select(_root_, "hydra.runtime.choices", default=None)
    if choices is None and HydraConfig.initialized():
        choices = HydraConfig.get().runtime.choices
    chosen = choices.get(group) if choices is not None else None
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


def run_config(cfg: DictConfig, provenance: RunProvenance | None = None) -> dict[str, Any]:
    """What a checkpoint needs to rebuild its run: model, data and task configs as plain containers.

    With ``provenance`` it also carries the run's ``config_hash`` and ``git_sha``, so an export
    of the checkpoint names the same hash as the run's metrics.json.
    """
    # Resolve each node in place (it keeps its parent), so ${paths.*} and ${seed} interpolations resolve.
    keep = {}
    for key in ("model", "data", "task", "experiment_name", "seed"):
        value = cfg.get(key)
        keep[key] = OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value
    if provenance is not None:
        keep["config_hash"], keep["git_sha"] = provenance.config_hash, provenance.git_sha
    return keep  # type: ignore[return-value]


class KeepRunConfig(L.Callback):
    """Gives the module this run's ``vloc_config`` again after a resumed checkpoint restored the old run's.

    A resumed run with new overrides (``trainer.max_epochs=40``) has a new config hash; the
    checkpoints it writes must carry that hash, not the one of the run it continued.
    """

    def __init__(self, run_config: dict[str, Any]):
        self.run_config = run_config

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if isinstance(pl_module, VlocModule):
            pl_module.vloc_config = self.run_config


def hydra_output_subdir(output_dir: Path) -> Path:
    """``<run>/.hydra`` (Hydra's ``output_subdir``), where the resolved config goes beside Hydra's."""
    from hydra.core.hydra_config import HydraConfig

    subdir = HydraConfig.get().output_subdir if HydraConfig.initialized() else ".hydra"
    return output_dir / (subdir or ".hydra")


# What Hydra itself puts into a run folder before the command does anything.
_HYDRA_BOOKKEEPING = (".hydra",)


def _holds_only_hydra_bookkeeping(folder: Path) -> bool:
    return all(entry.name in _HYDRA_BOOKKEEPING or (entry.is_file() and entry.suffix == ".log") for entry in folder.iterdir())


def _close_log_files_in(folder: Path) -> None:
    """Detach and close the log handlers writing into ``folder``, so no later log line reopens a file there."""
    folder = folder.resolve()
    for logger in [logging.getLogger(), *(item for item in logging.Logger.manager.loggerDict.values()
                                          if isinstance(item, logging.Logger))]:
        for handler in list(logger.handlers):
            if isinstance(handler, logging.FileHandler) and folder in Path(handler.baseFilename).resolve().parents:
                logger.removeHandler(handler)
                handler.close()


@contextmanager
def discard_run_dir_on_failure() -> Iterator[None]:
    """A failed command leaves no run folder that holds only Hydra's .hydra/ and the job's log.

    Hydra creates ``hydra.run.dir`` before the command starts; a ``vloc-export`` or
    ``vloc-eval`` that stops on a missing checkpoint would leave an empty-looking folder per try.
    A folder that holds anything else (metrics, plots, a model) is kept.
    """
    try:
        yield
    except BaseException:
        from hydra.core.hydra_config import HydraConfig

        if HydraConfig.initialized():
            folder = Path(HydraConfig.get().runtime.output_dir)
            if folder.is_dir() and _holds_only_hydra_bookkeeping(folder):
                _close_log_files_in(folder)
                shutil.rmtree(folder, ignore_errors=True)
                # Parents this run created (outputs/export/) go too while empty, up to the launch directory.
                launch_dir = Path(HydraConfig.get().runtime.cwd).resolve()
                for parent in folder.resolve().parents:
                    if parent == launch_dir or launch_dir not in parent.parents or any(parent.iterdir()):
                        break
                    parent.rmdir()
        raise


class _LinesToLog:
    """A text stream that writes through to ``stream`` and hands each complete line to ``handlers``.

    A carriage-return progress line keeps only its last state (what a terminal shows).
    """

    def __init__(self, stream: TextIO, handlers: list[logging.Handler], logger_name: str):
        self.stream, self.handlers, self.logger_name = stream, handlers, logger_name
        self.pending = ""

    def write(self, text: str) -> int:
        written = self.stream.write(text)
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        for line in lines:
            self._log(line)
        return written

    def _log(self, line: str) -> None:
        line = line.rsplit("\r", 1)[-1].rstrip()
        if line:
            record = logging.LogRecord(self.logger_name, logging.INFO, __file__, 0, line, None, None)
            for handler in self.handlers:
                handler.handle(record)

    def close_pending(self) -> None:
        """Log a last line that ended without a newline."""
        self._log(self.pending)
        self.pending = ""

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return self.stream.isatty()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.stream, name)


@contextmanager
def output_to_log_file(logger_name: str = "vloc_train.output") -> Iterator[None]:
    """While the body runs, what it prints (stdout and stderr) also goes into the run's log file.

    For the steps after training that report by printing (the ONNX export, the quickstart's
    ``vloc-runtime loop``): train.log then tells the whole run. The terminal sees the same as before.
    """
    handlers = [handler for handler in logging.getLogger().handlers if isinstance(handler, logging.FileHandler)]
    if not handlers:
        yield
        return
    stdout, stderr = sys.stdout, sys.stderr
    sys.stdout = _LinesToLog(stdout, handlers, logger_name)  # type: ignore[assignment]
    sys.stderr = _LinesToLog(stderr, handlers, logger_name)  # type: ignore[assignment]
    try:
        yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            if isinstance(stream, _LinesToLog):
                stream.close_pending()
        sys.stdout, sys.stderr = stdout, stderr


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


def _groups_without_default(config_name: str) -> set[str]:
    """Config groups the primary config leaves null (``model: null``): an experiment chooses them."""
    defaults = OmegaConf.load(CONFIG_DIR / f"{config_name}.yaml").get("defaults") or []
    return {key for entry in defaults if isinstance(entry, DictConfig) for key, value in entry.items() if value is None}


def sweep_overrides(argv: list[str], config_name: str = "train") -> list[str]:
    """In a ``-m`` sweep over ``experiment=A,B``, ``data.num_workers=0`` becomes ``++data.num_workers=0``.

    Hydra checks a sweep's overrides once against the primary config before any job composes it,
    and there the groups an experiment chooses (data, model) are still null, so a plain override
    of one of their keys fails ("Key 'data' is not in struct") although every job has the key.
    ``++`` (set, adding if absent) passes that check and means the same in each job; a misspelt key
    still fails there, when the group's ``_target_`` is instantiated with it.
    """
    if "-m" not in argv and "--multirun" not in argv:
        return argv
    swept_experiment = any(arg.startswith("experiment=") and "," in arg for arg in argv)
    if not swept_experiment:
        return argv
    groups = _groups_without_default(config_name)
    rewritten = []
    for arg in argv:
        key, sep, _ = arg.partition("=")
        if sep and not key.startswith(("+", "~")) and "." in key and key.split(".", 1)[0] in groups:
            print(f"note: {arg} is passed to each job as ++{arg} (the swept experiment chooses {key.split('.', 1)[0]})",
                  file=sys.stderr)
            arg = f"++{arg}"
        rewritten.append(arg)
    return rewritten


def hydra_argv(argv: list[str] | None) -> list[str]:
    return list(sys.argv[1:] if argv is None else argv)


def as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, ListConfig | list | tuple):
        return list(value)
    return [value]
