#!/usr/bin/env python
"""Where a detection training step's time goes: ``vloc-train`` itself, timed per phase, to JSON.

Runs the real training command (``python -m vloc_train.cli.train experiment=...``, the experiment's
data, augmentation, loader, module, EMA and Trainer flags) for a few epochs with the
:class:`vloc_train.lit.step_timing.StepTimer` callback added, validation and test off, then times
the loader's pieces in this process (one training sample, the collate of a batch, the PNG decode
alone) and writes one JSON:

    OMP_NUM_THREADS=2 nice -n 5 python scripts/profile_train_step.py --experiment yolov8n_cpu \\
        --out docs/bench/train_breakdown_after.json

Phases per step (medians, ms): data, forward, loss, assigner (inside loss), backward, clip,
optimiser, ema, other, step; ``profiler``: the same steps under ``torch.profiler`` (aten calls per
step, ``aten::fill_`` calls, the top operators). The loader runs in ``data.num_workers`` worker
processes beside the two training threads, so ``loader`` figures are single-process costs, not
waits. Mosaic stays on in every epoch (``data.close_mosaic=0``), as in most of a real run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's vloc_train, as the training subprocess (cwd REPO) imports it

from vloc_train.run.provenance import cpu_model  # noqa: E402


def run_training(experiment: str, epochs: int, threads: int, profile_steps: int, warmup_steps: int, overrides: list[str], workdir: Path) -> dict:
    """One ``vloc-train`` run with the StepTimer added; returns its JSON."""
    timing = workdir / "step_times.json"
    command = [
        sys.executable, "-m", "vloc_train.cli.train", f"experiment={experiment}", f"trainer.max_epochs={epochs}",
        "data.close_mosaic=0", "test=false", "++trainer.limit_val_batches=0", "logger=csv", f"hydra.run.dir={workdir / 'run'}",
        "+callbacks.step_timer._target_=vloc_train.lit.step_timing.StepTimer", f"+callbacks.step_timer.out={timing}",
        f"+callbacks.step_timer.warmup_steps={warmup_steps}", f"+callbacks.step_timer.profile_start={warmup_steps}",
        f"+callbacks.step_timer.profile_steps={profile_steps}", *overrides,
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    started = time.perf_counter()
    finished = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    if finished.returncode != 0 or not timing.is_file():
        raise SystemExit(f"vloc-train failed (exit {finished.returncode}):\n{finished.stdout[-3000:]}\n{finished.stderr[-3000:]}")
    report = json.loads(timing.read_text())
    report["command"] = " ".join(command[1:])
    report["run_wall_s"] = round(time.perf_counter() - started, 1)
    report["resolved_config"] = str(workdir / "run" / ".hydra" / "resolved.yaml")
    return report


def time_loader(resolved_config: Path, samples: int, threads: int) -> dict:
    """Single-process cost of the training loader's pieces, with the run's own data config."""
    import hydra
    import torch
    import yaml

    from vloc_train.data.detection_datamodule import collate_detection, read_bgr

    torch.set_num_threads(threads)
    data_config = yaml.safe_load(resolved_config.read_text())["data"]
    datamodule = hydra.utils.instantiate({**data_config, "num_workers": 0, "validate": False}, _convert_="all")
    started = time.perf_counter()
    datamodule.setup("fit")
    setup_s = time.perf_counter() - started
    dataset = datamodule.datasets["train"]
    count = min(samples, len(dataset))
    dataset.set_epoch(0, True)
    per_sample, batch = [], []
    for index in range(count):
        started = time.perf_counter()
        sample = dataset[index]
        per_sample.append(time.perf_counter() - started)
        batch.append(sample)
    size = datamodule.hparams.batch_size
    collate = []
    for start in range(0, count - size + 1, size):
        started = time.perf_counter()
        images = collate_detection(batch[start : start + size])[0]
        collate.append(time.perf_counter() - started)
    decode = []
    for path in dataset.images[:count]:
        started = time.perf_counter()
        read_bgr(path)
        decode.append(time.perf_counter() - started)
    return {
        "samples": count, "batch_dtype": str(images.dtype), "setup_s": round(setup_s, 3),
        "sample_ms_median": round(1000 * statistics.median(per_sample), 3), "collate_ms_median": round(1000 * statistics.median(collate), 3),
        "png_decode_ms_median": round(1000 * statistics.median(decode), 3),
        "cache_images": sum(image is not None for image in getattr(dataset, "cache", [])),
        "cache_bytes": int(sum(image.nbytes for image in getattr(dataset, "cache", []) if image is not None)),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiment", default="yolov8n_cpu", help="a detection experiment (configs/experiment/)")
    parser.add_argument("--epochs", type=int, default=2, help="training epochs to run (27 steps each on markers_small)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the training process (OMP_NUM_THREADS)")
    parser.add_argument("--warmup-steps", type=int, default=5, help="first steps left out of the statistics")
    parser.add_argument("--profile-steps", type=int, default=5, help="steps run under torch.profiler (after the warmup; left out of the wall figures)")
    parser.add_argument("--loader-samples", type=int, default=48, help="training samples timed in this process")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here (default: stdout)")
    parser.add_argument("overrides", nargs="*", help="more vloc-train overrides (k=v), e.g. data.cache=false")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="vloc_profile_") as workdir:
        training = run_training(args.experiment, args.epochs, args.threads, args.profile_steps, args.warmup_steps, args.overrides, Path(workdir))
        loader = time_loader(Path(training.pop("resolved_config")), args.loader_samples, 1)
    steps = training.pop("steps")
    report = {
        "experiment": args.experiment, "overrides": args.overrides, "epochs": args.epochs, "threads": args.threads,
        "load_average": list(os.getloadavg()), "cpu_count": os.cpu_count(), "machine": cpu_model(),
        "python": platform.python_version(), "git_sha": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip(),
        **training, "loader": loader, "steps": steps,
    }  # fmt: skip
    text = json.dumps(report, indent=1) + "\n"
    if args.out:
        from vloc_runtime.formats import atomic_write_text

        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, text)
    phases = report["phases"]
    print(f"images/s {report['images_per_s']}  " + "  ".join(f"{name} {value['median_ms']:.1f}" for name, value in phases.items()), file=sys.stderr)
    if "profiler" in report:
        print(f"aten calls/step {report['profiler']['aten_calls_per_step']}, fill_ calls/step {report['profiler']['fill_calls_per_step']}", file=sys.stderr)
    print(f"loader: {json.dumps(loader)}", file=sys.stderr)
    if not args.out:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
