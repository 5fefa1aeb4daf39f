"""The contract between a task's LightningModule and the shared entry points.

``vloc-train``, ``vloc-eval``, ``vloc-export`` and ``vloc-bench`` know nothing about a
task beyond this class: what to monitor, which metrics to write to ``metrics.json``,
and what to hand to the ONNX exporter.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from torch import nn


class VlocModule(L.LightningModule):
    """Base of every task module (siamese, detect, segment).

    Subclasses set ``task`` and ``monitor``/``monitor_mode``, fill ``final_metrics[stage]``
    (stage = "val" or "test") with the DESIGN.md metric keys at the end of each
    validation/test epoch, and implement the export hooks.
    """

    task: str = ""
    monitor: str = ""  # e.g. "val/auc_roc": the metric checkpointing and sweepers optimise
    monitor_mode: str = "max"

    def __init__(self) -> None:
        super().__init__()
        self.final_metrics: dict[str, dict[str, float]] = {}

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

    def save_plots(self, stage: str, directory: Path) -> list[Path]:
        """Write the stage's plots (ROC, PR, confusion matrix...) as PNG; returns the paths."""
        return []
