"""``vloc-export ckpt_path=P [export.out=F.onnx] [export.opset=17] [export.imgsz=[H,W]]``: checkpoint -> verified ONNX file.

Rebuilds the module from the checkpoint (class, hyperparameters and weights are in it),
exports ``export_model()`` with a dynamic batch axis and the vloc metadata (at
``export.imgsz``: one int or [height, width], multiples of the largest stride; default
the training size, square), then runs
onnxruntime against PyTorch on fresh random inputs and prints the max abs difference.
Fails (exit 2) when, on any output, that difference exceeds ``export.tolerance`` times
max(1, the output's largest magnitude): boxes in pixels and logits in the tens round
more coarsely in float32 than scores near 1.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig
from vloc_runtime.subcommands import CommandError

from vloc_train.export.onnx_export import export_onnx, max_stride, onnx_difference, parse_image_size
from vloc_train.lit.base import load_module_from_checkpoint, read_checkpoint
from vloc_train.run import errors, provenance, spine

log = logging.getLogger("vloc_train.export")


def default_onnx_path(ckpt_path: Path, experiment: str) -> Path:
    """<run>/<experiment>.onnx for a checkpoint inside <run>/checkpoints/, else beside the checkpoint."""
    run_dir = ckpt_path.parent.parent if ckpt_path.parent.name == "checkpoints" else ckpt_path.parent
    return run_dir / f"{experiment or ckpt_path.stem}.onnx"


def provenance_of(ckpt_path: Path, checkpoint: dict, run_config: dict) -> dict[str, str]:
    """``exported_from``: the checkpoint, and the config hash and commit of the run that trained it.

    The hash is the one the run recorded (its metrics.json carries the same), never recomputed
    here from the partial config a checkpoint keeps; a checkpoint of a run that recorded none
    says "unknown". ``export_git_sha`` is the code that exported, when it differs from the run's.
    """
    trained_with = str(run_config.get("git_sha") or provenance.UNKNOWN)
    exporter = provenance.git_sha()
    exported_from = {
        "checkpoint": str(ckpt_path), "config_hash": str(run_config.get("config_hash") or provenance.UNKNOWN),
        "git_sha": trained_with, "experiment": str(run_config.get("experiment_name") or ""),
        "epoch": str(checkpoint.get("epoch", "")), "global_step": str(checkpoint.get("global_step", "")),
    }  # fmt: skip
    if exporter != trained_with:
        exported_from["export_git_sha"] = exporter
    return exported_from


def export_checkpoint(ckpt_path: Path, out: Path | None, settings: DictConfig) -> Path:
    """Export and verify one checkpoint; returns the ONNX path."""
    checkpoint = read_checkpoint(ckpt_path)
    module = load_module_from_checkpoint(ckpt_path)
    run_config = module.vloc_config or {}
    experiment = str(run_config.get("experiment_name") or "")
    target = Path(out) if out else default_onnx_path(ckpt_path, experiment)
    exported_from = provenance_of(ckpt_path, checkpoint, run_config)
    image_size = parse_image_size(settings.get("imgsz"), max_stride(module))
    result = export_onnx(module, target, opset=int(settings.opset), exported_from=exported_from, image_size=image_size)
    max_abs_diff, scaled_diff = onnx_difference(module, result.path, batches=int(settings.verify_batches), batch_size=int(settings.verify_batch_size))
    print(f"exported {result.path} ({result.path.stat().st_size / 1e6:.2f} MB, task {module.task}, input {result.metadata['input_size']}); "
          f"onnxruntime vs PyTorch max abs diff {max_abs_diff:.3e} ({scaled_diff:.3e} of the output's magnitude)")  # fmt: skip
    if scaled_diff > float(settings.tolerance):
        raise CommandError(
            f"{result.path}: onnxruntime differs from PyTorch by {max_abs_diff:.3e}, {scaled_diff:.3e} of the output's "
            f"magnitude > export.tolerance {settings.tolerance}"
        )
    return result.path


@hydra.main(version_base="1.3", config_path=str(spine.CONFIG_DIR), config_name="export")
def hydra_main(cfg: DictConfig) -> None:
    with spine.discard_run_dir_on_failure(), errors.user_errors("vloc-export"), spine.output_to_log_file():
        out = Path(cfg.export.out) if cfg.export.out else None
        export_checkpoint(Path(cfg.ckpt_path), out, cfg.export)


def main(argv: list[str] | None = None) -> int:
    argv = spine.hydra_argv(argv)
    sys.argv = [sys.argv[0], *argv]
    return errors.run_cli("vloc-export", hydra_main, argv, spine.CONFIG_DIR, ())


if __name__ == "__main__":
    sys.exit(main())
