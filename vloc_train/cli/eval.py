"""``vloc-eval ckpt_path=P [data=NAME] [k=v ...]``: evaluate a checkpoint; metrics.json and plots/.

The module (class, hyperparameters, weights) comes from the checkpoint; the data too,
unless ``data=...`` names another dataset config (e.g. a real set for a synthetic-trained
model). The weights are loaded once; validation runs before test, so thresholds chosen on
validation apply to test (``stages=[test]`` alone uses the thresholds stored in the checkpoint).
Refuses a checkpoint of another task than ``task=...`` with one line and exit code 2.

Siamese checkpoints also score files directly, with no train/val/test layout:
``pairs=CSV`` (``image_a,image_b,label``) and/or ``queries=DIR references=DIR
ground_truth=FILE`` (a ``query,reference`` CSV or VPR-Bench's ``ground_truth_new.npy``).
Pair metrics (at the checkpoint's threshold, and at the best one on these pairs), retrieval
metrics and the classical baselines (raw pixels, HOG, ORB + RANSAC) go into one table
(``table.md``, printed) and ``metrics.json``; see :mod:`vloc_train.eval.files`.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from lightning.pytorch.callbacks import RichProgressBar
from omegaconf import DictConfig, OmegaConf
from vloc_runtime.subcommands import CommandError

from vloc_train.lit.base import check_checkpoint_task, load_module_from_checkpoint, read_checkpoint
from vloc_train.run import errors, provenance, results, spine

log = logging.getLogger("vloc_train.eval")
CHOICE_GROUPS = ("experiment", "model", "data", "task", "trainer", "debug", "hydra")
# Files to score directly, without a datamodule (vloc_train.eval.files).
FILE_INPUTS = ("pairs", "queries", "references", "ground_truth")


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    spine.log_lightning_to_file()
    L.seed_everything(cfg.seed, workers=True)
    ckpt_path = Path(cfg.ckpt_path)
    checkpoint = read_checkpoint(ckpt_path)
    if cfg.get("task") is not None:
        check_checkpoint_task(checkpoint, cfg.task.name, ckpt_path)
    module = load_weights(spine.build_module(cfg), checkpoint, ckpt_path) if cfg.get("model") is not None else load_module_from_checkpoint(ckpt_path)
    stored = module.vloc_config or checkpoint.get("vloc_config") or {}
    if any(cfg.get(key) for key in FILE_INPUTS):
        return evaluate_files(cfg, module, ckpt_path, stored)
    if cfg.get("data") is not None:
        datamodule = spine.build_datamodule(cfg)
    elif stored.get("data"):
        datamodule = hydra.utils.instantiate(OmegaConf.create(stored["data"]), _convert_="all")
    else:
        raise CommandError(f"{ckpt_path}: the checkpoint records no data config; pass data=NAME")
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, logger=False, callbacks=[RichProgressBar()])
    stages = spine.as_list(cfg.stages)
    unknown = [stage for stage in stages if stage not in ("val", "test")]
    if unknown:
        raise CommandError(f"stages: unknown stage {unknown[0]!r}; use val and/or test")
    # The weights are loaded once, above, and never again: reloading the checkpoint for the test
    # stage (trainer.test(ckpt_path=...)) would also restore the thresholds stored at training
    # time over the ones validation has just chosen.
    for stage in stages:
        (trainer.validate if stage == "val" else trainer.test)(module, datamodule=datamodule)
    out = Path(cfg.out) if cfg.get("out") else Path(cfg.paths.output_dir)
    metrics = results.flat_stage_metrics(module)
    metrics.update(results.network_cost(module))
    metrics.update(
        seed=int(cfg.seed), git_sha=provenance.git_sha(), task=module.task, checkpoint=str(ckpt_path),
        experiment=str(stored.get("experiment_name", "")), data=(cfg.data._target_ if cfg.get("data") is not None else "from checkpoint"),
    )  # fmt: skip
    if trainer.is_global_zero:
        results.save_plots(module, out / "plots", tuple(spine.as_list(cfg.stages)))
        results.write_metrics_json(out / "metrics.json", metrics)
        print(f"metrics: {out / 'metrics.json'}  plots: {out / 'plots'}")
    return metrics


def evaluate_files(cfg: DictConfig, module: Any, ckpt_path: Path, stored: dict[str, Any]) -> dict[str, Any]:
    """``pairs=CSV`` and/or ``queries=DIR references=DIR ground_truth=FILE``: no data splits, baselines beside."""
    from vloc_train.eval.files import FileEvalSettings
    from vloc_train.eval.files import evaluate_files as score_files
    from vloc_train.eval.inputs import read_pair_set, read_retrieval_set

    if module.task != "siamese":
        raise CommandError(f"{ckpt_path}: pairs= / queries= evaluate Siamese checkpoints; this one is task '{module.task}'")
    folders = {key: cfg.get(key) for key in ("queries", "references", "ground_truth")}
    if any(folders.values()) and not all(folders.values()):
        missing = ", ".join(f"{key}=" for key, value in folders.items() if not value)
        raise CommandError(f"retrieval over folders needs queries=, references= and ground_truth=; missing {missing}")
    pair_set = read_pair_set(cfg.pairs) if cfg.get("pairs") else None
    retrieval = read_retrieval_set(folders["queries"], folders["references"], folders["ground_truth"]) if all(folders.values()) else None
    settings = FileEvalSettings(**OmegaConf.to_container(cfg.files, resolve=True)) if cfg.get("files") else FileEvalSettings()
    out = Path(cfg.out) if cfg.get("out") else Path(cfg.paths.output_dir)
    try:
        metrics = score_files(module, pair_set, retrieval, settings, out)
    except ValueError as error:
        raise CommandError(str(error)) from None
    metrics.update(results.network_cost(module))
    metrics.update(seed=int(cfg.seed), git_sha=provenance.git_sha(), task=module.task, checkpoint=str(ckpt_path),
                   experiment=str(stored.get("experiment_name", "")))  # fmt: skip
    from vloc_runtime.formats import atomic_write_text

    atomic_write_text(out / "table.md", metrics["table"])
    results.write_metrics_json(out / "metrics.json", metrics)
    print(metrics["table"], end="")
    print(f"metrics: {out / 'metrics.json'}  table: {out / 'table.md'}  plots: {out / 'plots'}")
    return metrics


def load_weights(module: Any, checkpoint: dict[str, Any], ckpt_path: Path) -> Any:
    """The checkpoint's weights (and buffers such as thresholds) in a module built from ``model=...``."""
    try:
        module.load_state_dict(checkpoint["state_dict"])
    except (KeyError, RuntimeError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise CommandError(f"{ckpt_path}: its weights do not fit the chosen model ({first})") from None
    module.on_load_checkpoint(checkpoint)
    return module


@hydra.main(version_base="1.3", config_path=str(spine.CONFIG_DIR), config_name="eval")
def hydra_main(cfg: DictConfig) -> None:
    with spine.discard_run_dir_on_failure(), errors.user_errors("vloc-eval"):
        evaluate(cfg)


def main(argv: list[str] | None = None) -> int:
    argv = spine.hydra_argv(argv)
    sys.argv = [sys.argv[0], *argv]
    return errors.run_cli("vloc-eval", hydra_main, argv, spine.CONFIG_DIR, CHOICE_GROUPS)


if __name__ == "__main__":
    sys.exit(main())
