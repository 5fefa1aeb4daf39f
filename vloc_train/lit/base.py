"""The contract between a task's LightningModule and the shared entry points.

``vloc-train``, ``vloc-eval``, ``vloc-export`` and ``vloc-bench`` know nothing about a
task beyond this class: what to monitor, which metrics to write to ``metrics.json``,
and what to hand to the ONNX exporter.

Checkpoints carry ``vloc_task``, ``vloc_target`` (the module's import path) and
``vloc_config`` (the run's resolved model/data/task config as plain containers), so
``vloc-eval`` and ``vloc-export`` can rebuild a run from its checkpoint alone and refuse
a checkpoint of another task.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import nn
from vloc_runtime.subcommands import CommandError

CHECKPOINT_TASK_KEY = "vloc_task"
CHECKPOINT_TARGET_KEY = "vloc_target"
CHECKPOINT_CONFIG_KEY = "vloc_config"


class VlocModule(L.LightningModule):
    """Base of every task module (siamese, detect, segment).

    Subclasses set ``task`` and ``monitor``/``monitor_mode``, fill ``final_metrics[stage]``
    (stage = "val" or "test") with the DESIGN.md metric keys at the end of each
    validation/test epoch, and implement the export hooks. ``runtime_pipeline`` names the
    ``vloc_runtime`` class (``module.path:ClassName``) that serves the exported file; it
    is built as ``Class(load_onnx(path, task))`` and gives ``vloc-bench`` its pre- and
    post-processing.
    """

    task: str = ""
    monitor: str = ""  # e.g. "val/auc_roc": the metric checkpointing and sweepers optimise
    monitor_mode: str = "max"
    runtime_pipeline: str = ""

    def __init__(self) -> None:
        super().__init__()
        self.final_metrics: dict[str, dict[str, float]] = {}
        # Set by the spine before fitting; stored in every checkpoint (plain containers only).
        self.vloc_config: dict[str, Any] = {}

    # ----------------------------------------------------------------- export hooks
    def export_model(self) -> nn.Module:
        """An eval-mode network, BatchNorm fused, taking one image tensor (N, 3, H, W)."""
        raise NotImplementedError(f"{type(self).__name__} does not support export")

    def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
        raise NotImplementedError(f"{type(self).__name__} does not support export")

    def export_output_names(self) -> list[str]:
        return ["output"]

    def export_metadata(self) -> dict[str, str]:
        """Task-specific ONNX metadata_props (DESIGN.md); the exporter adds task, version and provenance."""
        return {}

    def prepare_untrained_export(self) -> None:
        """Make an untrained module exportable (vloc-bench), e.g. a placeholder for a threshold
        that validation normally chooses. Trained checkpoints never go through this."""

    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        """Write the stage's plots (ROC, PR, confusion matrix...) as PNG; returns the paths."""
        return []

    def tensorboard_samples(self, batch: Any) -> dict[str, torch.Tensor]:
        """Images (C, H, W, float 0-1) worth showing in TensorBoard for a validation batch.

        The default shows the first few input images when the batch's first element is an
        image tensor; tasks with richer batches override this (e.g. boxes drawn).
        """
        images = batch[0] if isinstance(batch, list | tuple) and batch else batch
        if isinstance(images, torch.Tensor) and images.ndim == 4 and images.shape[1] in (1, 3):
            shown = images[:4].detach().float().cpu()
            low, high = shown.amin(), shown.amax()
            shown = (shown - low) / (high - low) if float(high - low) > 0 else shown
            return {f"samples/{index}": image for index, image in enumerate(shown)}
        return {}

    # ----------------------------------------------------------------- distributed evaluation
    def gather_across_ranks(self, value: Any) -> list[Any]:
        """Every rank's ``value`` (any picklable object), in rank order; ``[value]`` without DDP.

        A collective: under DDP every rank must call it, also a rank that evaluated nothing.
        Metrics are computed once from the gathered records, so every rank (checkpointing,
        logging) and metrics.json see the numbers of the whole evaluation set, not one shard.
        """
        if not distributed():
            return [value]
        gathered: list[Any] = [None] * torch.distributed.get_world_size()
        torch.distributed.all_gather_object(gathered, value)
        return gathered

    def sum_across_ranks(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over the ranks (exact for integer counts such as confusion matrices)."""
        if not distributed():
            return values
        # NCCL reduces device tensors only; gloo takes CPU ones, and the module's device is the right one for both.
        summed = values.detach().to(self.device).clone()
        torch.distributed.all_reduce(summed, op=torch.distributed.ReduceOp.SUM)
        return summed.to(values.device)

    def parameter_count(self) -> int:
        """Parameters reported as ``params`` (the trainable network, unfused)."""
        return sum(parameter.numel() for parameter in self.parameters())

    # ----------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[CHECKPOINT_TASK_KEY] = self.task
        checkpoint[CHECKPOINT_TARGET_KEY] = f"{type(self).__module__}.{type(self).__qualname__}"
        checkpoint[CHECKPOINT_CONFIG_KEY] = self.vloc_config

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        check_checkpoint_task(checkpoint, self.task, "<checkpoint>")
        self.vloc_config = checkpoint.get(CHECKPOINT_CONFIG_KEY) or self.vloc_config


def distributed() -> bool:
    """Whether this process is one of several in an initialised process group (DDP)."""
    return torch.distributed.is_available() and torch.distributed.is_initialized() and torch.distributed.get_world_size() > 1


def check_checkpoint_task(checkpoint: dict[str, Any], expected_task: str, path: str | Path) -> None:
    """Refuse a checkpoint written by another task's module (or by something else entirely)."""
    found = checkpoint.get(CHECKPOINT_TASK_KEY)
    if found is None:
        raise CommandError(f"{path}: not a vloc checkpoint (no '{CHECKPOINT_TASK_KEY}' entry)")
    if expected_task and found != expected_task:
        raise CommandError(f"{path}: checkpoint of task '{found}', but this run is task '{expected_task}'")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a checkpoint safely (``weights_only``) or raise a one-line CommandError."""
    path = Path(path)
    if not path.is_file():
        raise CommandError(f"{path}: checkpoint not found")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file: say so in one line
        raise CommandError(f"{path}: cannot read checkpoint ({type(error).__name__}: {str(error).splitlines()[0]})") from error
    if not isinstance(checkpoint, dict):
        raise CommandError(f"{path}: not a Lightning checkpoint")
    return checkpoint


def module_class_from_checkpoint(checkpoint: dict[str, Any], path: str | Path) -> type[VlocModule]:
    """The VlocModule subclass that wrote ``checkpoint``."""
    check_checkpoint_task(checkpoint, "", path)
    target = checkpoint.get(CHECKPOINT_TARGET_KEY, "")
    module_name, _, class_name = str(target).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError, ValueError) as error:
        raise CommandError(f"{path}: checkpoint names module class {target!r}, which cannot be imported") from error
    if not (isinstance(cls, type) and issubclass(cls, VlocModule)):
        raise CommandError(f"{path}: {target!r} is not a VlocModule")
    return cls


def load_module_from_checkpoint(path: str | Path, expected_task: str = "") -> VlocModule:
    """Rebuild the module of a vloc checkpoint (class and hyperparameters from the file)."""
    checkpoint = read_checkpoint(path)
    check_checkpoint_task(checkpoint, expected_task, path)
    cls = module_class_from_checkpoint(checkpoint, path)
    module = cls(**checkpoint.get("hyper_parameters", {}))
    module.load_state_dict(checkpoint["state_dict"])
    module.on_load_checkpoint(checkpoint)
    return module
