"""``vloc-train experiment=NAME [k=v ...]``: train one run, test it on its best checkpoint.

Hydra composes configs/train.yaml with the experiment; this builds the datamodule, the
task's module, callbacks, loggers and trainer from it, fits, re-validates and tests the
best checkpoint, and writes metrics.json and plots/ into the run directory
(outputs/<task>/<experiment>/<time>/). ``ckpt_path=<run>/checkpoints/last.ckpt`` resumes
that run in place. ``-m`` sweeps; the return value (the task's monitored metric) is
what sweepers optimise.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from vloc_train.lit.base import check_checkpoint_task, read_checkpoint
from vloc_train.run import errors, provenance, results, spine
from vloc_train.run.run_lock import claim_run_dir

log = logging.getLogger("vloc_train.train")
CHOICE_GROUPS = ("experiment", "model", "data", "task", "trainer", "logger", "callbacks", "debug", "hparams_search", "hydra")


def train(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Fit and test as configured; returns (metrics.json content, built objects)."""
    if rank_zero_only.rank != 0:
        return _train(cfg)
    with claim_run_dir(Path(cfg.paths.output_dir)):
        return _train(cfg)


def _train(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    started, cpu_started = time.perf_counter(), provenance.cpu_seconds()
    spine.log_lightning_to_file()
    L.seed_everything(cfg.seed, workers=True)
    if cfg.get("ckpt_path"):
        check_checkpoint_task(read_checkpoint(cfg.ckpt_path), cfg.task.name, cfg.ckpt_path)
    output_dir = Path(cfg.paths.output_dir)
    # One hash of the resolved config for the whole run: metrics.json, the checkpoints and the ONNX file carry it.
    run = provenance.run_provenance(cfg)
    if rank_zero_only.rank == 0:
        provenance.write_resolved_config(spine.hydra_output_subdir(output_dir) / provenance.RESOLVED_CONFIG, run)
    log.info("config_hash %s, git_sha %s", run.config_hash, run.git_sha)
    datamodule = spine.build_datamodule(cfg)
    module = spine.build_module(cfg)
    module.vloc_config = spine.run_config(cfg, run)
    callbacks = [*spine.instantiate_group(cfg.get("callbacks")), spine.KeepRunConfig(module.vloc_config)]
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=spine.instantiate_group(cfg.get("logger")) or False)
    if cfg.get("train", True):
        log.info("fitting %s on %s", cfg.model._target_, cfg.data._target_)
        trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
    if cfg.get("test", True):
        # Validate the best checkpoint again so val metrics (and any threshold chosen on val) belong to it.
        trainer.validate(module, datamodule=datamodule, ckpt_path=best or None)
        trainer.test(module, datamodule=datamodule, ckpt_path=best or None)
    metrics: dict[str, Any] = {}
    if trainer.is_global_zero:
        metrics = results.flat_stage_metrics(module)
        metrics.update(results.network_cost(module))
        metrics.update(
            seed=int(cfg.seed), git_sha=run.git_sha, config_hash=run.config_hash, config_hash_without_seed=run.config_hash_without_seed,
            task=cfg.task.name, experiment=cfg.experiment_name, monitor=cfg.task.monitor, best_checkpoint=best,
            epochs=trainer.current_epoch, global_step=trainer.global_step, duration_s=round(time.perf_counter() - started, 1),
            tags=list(cfg.get("tags") or []), cpu_s=round(provenance.cpu_seconds() - cpu_started, 1), machine=provenance.machine(),
        )  # fmt: skip
        figures = results.save_plots(module, Path(cfg.paths.plots_dir))
        results.log_figures_to_tensorboard(trainer, figures)
        results.write_metrics_json(output_dir / "metrics.json", metrics)
        log.info("metrics %s -> %s", {k: v for k, v in metrics.items() if "/" in k}, output_dir / "metrics.json")
        # The export and the after-run hook report by printing: their lines go into train.log as well.
        with spine.output_to_log_file():
            if cfg.get("export_onnx") and best:
                from vloc_train.cli.export import export_checkpoint

                settings = OmegaConf.create({"opset": 17, "verify_batches": 2, "verify_batch_size": 2, "tolerance": 1e-4})
                metrics["onnx"] = str(export_checkpoint(Path(best), None, settings))
                results.write_metrics_json(output_dir / "metrics.json", metrics)
            if cfg.get("after_run"):
                hydra.utils.call(cfg.after_run, run_dir=str(output_dir), metrics=metrics)
    return metrics, {"module": module, "datamodule": datamodule, "trainer": trainer}


@hydra.main(version_base="1.3", config_path=str(spine.CONFIG_DIR), config_name="train")
def hydra_main(cfg: DictConfig) -> float | None:
    with errors.user_errors("vloc-train"):
        metrics, objects = train(cfg)
    monitored = metrics.get(cfg.task.monitor)
    if monitored is None:  # e.g. test=false: fall back to what the trainer last logged
        value = objects["trainer"].callback_metrics.get(cfg.task.monitor)
        monitored = float(value) if value is not None else None
    return monitored


def main(argv: list[str] | None = None) -> int:
    argv = spine.sweep_overrides(spine.resume_overrides(spine.hydra_argv(argv)))
    sys.argv = [sys.argv[0], *argv]
    return errors.run_cli("vloc-train", hydra_main, argv, spine.CONFIG_DIR, CHOICE_GROUPS)


if __name__ == "__main__":
    sys.exit(main())
