"""metrics.json, plots and TensorBoard figures at the end of a run (train or eval)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
from lightning.pytorch.loggers import TensorBoardLogger
from vloc_runtime.formats import atomic_write_text

from vloc_train.lit.base import VlocModule
from vloc_train.run import cost

log = logging.getLogger(__name__)


def flat_stage_metrics(module: VlocModule) -> dict[str, Any]:
    """``final_metrics`` as DESIGN.md's flat keys: ``val/auc_roc``, ``test/map50``, ..."""
    flat: dict[str, Any] = {}
    for stage in ("val", "test"):
        for key, value in (module.final_metrics.get(stage) or {}).items():
            flat[f"{stage}/{key}"] = _plain(value)
    return flat


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    if hasattr(value, "item"):
        return value.item()
    return value


def network_cost(module: VlocModule) -> dict[str, float]:
    """``params`` (module, unfused) and ``gflops`` (fused export network, batch 1, export size)."""
    figures: dict[str, float] = {"params": int(module.parameter_count())}
    try:
        from vloc_train.export.onnx_export import _export_network

        network, example = _export_network(module)
        figures["gflops"] = float(f"{cost.gflops(network, example):.6g}")
    except NotImplementedError:
        log.warning("%s has no export network; gflops not reported", type(module).__name__)
    return figures


def write_metrics_json(path: Path, metrics: dict[str, Any]) -> Path:
    atomic_write_text(path, json.dumps(metrics, indent=2, sort_keys=True, default=str) + "\n")
    return path


def save_plots(module: VlocModule, directory: Path, stages: tuple[str, ...] = ("val", "test")) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for stage in stages:
        if module.final_metrics.get(stage):
            written.extend(Path(path) for path in module.save_plots(stage, directory))
    return written


def log_figures_to_tensorboard(trainer: L.Trainer, figures: list[Path]) -> None:
    """The run's PNG plots (ROC, PR, confusion matrix...) as TensorBoard images under figures/."""
    loggers = [logger for logger in trainer.loggers if isinstance(logger, TensorBoardLogger)]
    if not loggers or not figures:
        return
    import cv2

    for figure in figures:
        image = cv2.imread(str(figure), cv2.IMREAD_COLOR)
        if image is None:
            continue
        rgb = np.ascontiguousarray(image[:, :, ::-1])
        for logger in loggers:
            logger.experiment.add_image(f"figures/{figure.stem}", rgb, global_step=trainer.global_step, dataformats="HWC")
    for logger in loggers:
        logger.experiment.flush()
