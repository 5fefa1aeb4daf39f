#!/usr/bin/env python
"""Training speed side by side: ``vloc-train`` against a reference trainer of the same model on the same images.

Each round trains YOLOv8n twice, one run after the other (the order alternates between rounds):

- **vloc**: the real training command, ``python -m vloc_train.cli.train experiment=yolov8n_cpu`` (its
  loader, augmentation, module, EMA, Trainer flags), with :class:`vloc_train.lit.step_timing.StepTimer`
  added to read the time of each epoch;
- **reference**: ultralytics' ``DetectionTrainer`` on ``yolov8n.yaml`` (built from the YAML, nothing
  downloaded), run by ``--reference-python``: an interpreter *you* installed ultralytics into. vloc
  never imports it and does not depend on it; without that interpreter (or with one that cannot import
  ultralytics) the reference is skipped, said so on stderr and in the JSON, and only vloc is timed.

Same settings on both sides: the same PNG files (the reference reads symlinks to them, with the
labels cut to ``cls cx cy w h``), ``--imgsz``, ``--batch``, ``--threads`` torch threads, ``--workers``
loader processes (ultralytics sets 0 on a CPU; it is set back), ``--epochs`` epochs with mosaic on in
all of them, float32 (no AMP), no validation during training, no plots. A run's images/s is the
median over its epochs after the first (warm-up) of (images / seconds from the epoch's start to its
last step); the result is the ratio of the medians over the rounds:

    nice -n 5 python scripts/bench_train_vs_reference.py --reference-python /work/ultra_venv/bin/python \\
        --rounds 3 --out docs/bench/train_vs_reference.json

Install a reference (a separate environment; nothing here needs it):
``python3 -m venv /work/ultra_venv && /work/ultra_venv/bin/pip install torch torchvision ultralytics``.
The machine's load average is recorded before every run: compare ratios, not absolute figures, on a
shared machine.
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
sys.path.insert(0, str(REPO))

from vloc_train.run.provenance import cpu_model  # noqa: E402

GOAL_RATIO = 1.2  # issue 15: vloc-train images/s >= 1.2x the reference

# Runs inside the reference interpreter (argv[1]: JSON settings); prints one JSON line with each epoch's timing.
REFERENCE_DRIVER = r"""
import json, os, sys, time
settings = json.loads(sys.argv[1])
os.environ["YOLO_CONFIG_DIR"] = settings["workdir"]
os.environ["YOLO_OFFLINE"] = "1"
os.environ["YOLO_AUTOINSTALL"] = "false"
import torch
import ultralytics
import ultralytics.data.utils as data_utils
import ultralytics.utils.torch_utils as torch_utils
from ultralytics.models.yolo.detect import DetectionTrainer
from ultralytics.utils import SETTINGS

# No logging integrations (MLflow, ClearML, ... when importable), no analytics: a bare trainer, like vloc's run with a CSV logger.
SETTINGS.update({key: False for key in ("sync", "clearml", "comet", "dvc", "mlflow", "raytune", "tensorboard", "wandb") if key in SETTINGS})

data_utils.check_font = lambda *args, **kwargs: None  # it would download Arial.ttf
torch_utils.NUM_THREADS = settings["threads"]  # select_device sets this many torch threads on a CPU (default cores - 1)
overrides = dict(
    model="yolov8n.yaml", data=settings["data"], imgsz=settings["imgsz"], batch=settings["batch"], epochs=settings["epochs"],
    workers=settings["workers"], device="cpu", amp=False, plots=False, val=False, pretrained=False, close_mosaic=0,
    seed=0, deterministic=True, fraction=settings["fraction"], project=settings["workdir"], name="run", exist_ok=True,
    save=False, verbose=False,
)
trainer = DetectionTrainer(overrides=overrides)
trainer.args.workers = settings["workers"]  # the trainer sets 0 on a CPU; the comparison uses the same loader on both sides
epochs = []
def epoch_start(trainer):
    epochs.append({"epoch": trainer.epoch, "started": time.perf_counter(), "last_end": None, "steps": 0})
def batch_end(trainer):
    epochs[-1]["last_end"] = time.perf_counter()
    epochs[-1]["steps"] += 1
trainer.add_callback("on_train_epoch_start", epoch_start)
trainer.add_callback("on_train_batch_end", batch_end)
trainer.train()
images = len(trainer.train_loader.dataset)
result = [{"epoch": e["epoch"], "steps": e["steps"], "images": images, "train_seconds": round(e["last_end"] - e["started"], 3),
           "images_per_s": round(images / (e["last_end"] - e["started"]), 3)} for e in epochs if e["last_end"]]
print("REFERENCE_RESULT " + json.dumps({"epochs": result, "ultralytics": ultralytics.__version__, "torch": torch.__version__,
                                        "torch_threads": torch.get_num_threads(), "workers": trainer.train_loader.num_workers}))
"""


def ensure_dataset(dataset_yaml: Path) -> None:
    """The synthetic marker set, rendered on first use like vloc-train does (only its own default folder)."""
    if dataset_yaml.is_file():
        return
    if dataset_yaml.parent.name != "markers_small":
        raise SystemExit(f"error: {dataset_yaml} not found (only datasets/markers_small is rendered on first use)")
    subprocess.run([sys.executable, "-m", "vloc_train.cli.data", "generate", "markers", "--out", str(dataset_yaml.parent), "--size", "small"],
                   cwd=REPO, check=True)  # fmt: skip


def reference_dataset(dataset_yaml: Path, folder: Path) -> tuple[Path, int]:
    """The same PNG files as symlinks, labels cut to ``cls cx cy w h`` (ultralytics' detect rows): (YAML, train images)."""
    from vloc_train.data.formats.yolo import read_yolo_dataset

    dataset = read_yolo_dataset(dataset_yaml)
    lines = [f"path: {folder}"]
    train_count = 0
    for split in ("train", "val"):
        images = dataset.images(split)
        (folder / "images" / split).mkdir(parents=True)
        (folder / "labels" / split).mkdir(parents=True)
        for index, image in enumerate(images):
            name = f"{index:05d}{image.suffix}"  # sorted like vloc's list, so a fraction takes the same first images
            (folder / "images" / split / name).symlink_to(image.resolve())
            rows = dataset.labels(image)[:, :5]
            text = "".join(f"{int(row[0])} {row[1]:.6f} {row[2]:.6f} {row[3]:.6f} {row[4]:.6f}\n" for row in rows)
            (folder / "labels" / split / f"{index:05d}.txt").write_text(text)
        lines.append(f"{split}: images/{split}")
        train_count = len(images) if split == "train" else train_count
    lines.append(f"names: {json.dumps(dict(enumerate(dataset.names)))}")
    yaml_path = folder / "dataset.yaml"
    yaml_path.write_text("\n".join(lines) + "\n")
    return yaml_path, train_count


def reference_available(python: str | None) -> tuple[bool, str]:
    if not python:
        return False, "no --reference-python given"
    if not Path(python).exists():
        return False, f"--reference-python {python} does not exist"
    probe = subprocess.run([python, "-c", "import ultralytics, torch; print(ultralytics.__version__)"], capture_output=True, text=True,
                           env={**os.environ, "YOLO_OFFLINE": "1"})  # fmt: skip
    if probe.returncode != 0:
        return False, f"{python} cannot import ultralytics: {probe.stderr.strip().splitlines()[-1] if probe.stderr.strip() else 'exit ' + str(probe.returncode)}"
    # The version is the last line: on its first import ultralytics prints a settings banner before it.
    return True, f"ultralytics {(probe.stdout.strip().splitlines() or ['(no version printed)'])[-1]}"


def thread_env(threads: int) -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def measured(epochs: list[dict]) -> float:
    """Median images/s over the epochs after the first."""
    timed = [epoch["images_per_s"] for epoch in epochs[1:]] or [epoch["images_per_s"] for epoch in epochs]
    return float(statistics.median(timed))


def run_vloc(args: argparse.Namespace, images: int | None, workdir: Path, extra: list[str] = ()) -> dict:
    timing = workdir / "step_times.json"
    command = [
        sys.executable, "-m", "vloc_train.cli.train", f"experiment={args.experiment}", f"data.dataset_yaml={args.data.resolve()}",
        f"data.imgsz={args.imgsz}", f"model.imgsz={args.imgsz}", f"data.batch_size={args.batch}", f"data.num_workers={args.workers}",
        f"trainer.max_epochs={args.epochs}", "data.close_mosaic=0", "test=false", "++trainer.limit_val_batches=0", "logger=csv",
        f"hydra.run.dir={workdir / 'run'}", "+callbacks.step_timer._target_=vloc_train.lit.step_timing.StepTimer",
        f"+callbacks.step_timer.out={timing}", *([f"data.max_images={images}"] if images else []), *args.vloc_overrides, *extra,
    ]  # fmt: skip
    started = time.perf_counter()
    finished = subprocess.run(command, cwd=REPO, env=thread_env(args.threads), capture_output=True, text=True)
    if finished.returncode != 0 or not timing.is_file():
        raise SystemExit(f"vloc-train failed (exit {finished.returncode}):\n{finished.stdout[-2000:]}\n{finished.stderr[-3000:]}")
    report = json.loads(timing.read_text())
    return {"images_per_s": measured(report["epochs"]), "epochs": report["epochs"], "wall_s": round(time.perf_counter() - started, 1),
            "torch_threads": report.get("torch_threads"), "phases_median_ms": {k: v["median_ms"] for k, v in report["phases"].items()},
            "command": " ".join(command[1:])}  # fmt: skip


def run_reference(args: argparse.Namespace, data_yaml: Path, fraction: float, workdir: Path) -> dict:
    settings = {"data": str(data_yaml), "imgsz": args.imgsz, "batch": args.batch, "epochs": args.epochs, "workers": args.workers,
                "threads": args.threads, "fraction": fraction, "workdir": str(workdir)}  # fmt: skip
    started = time.perf_counter()
    finished = subprocess.run([args.reference_python, "-c", REFERENCE_DRIVER, json.dumps(settings)], cwd=workdir, env=thread_env(args.threads),
                              capture_output=True, text=True)  # fmt: skip
    lines = [line for line in finished.stdout.splitlines() if line.startswith("REFERENCE_RESULT ")]
    if finished.returncode != 0 or not lines:
        raise SystemExit(f"reference run failed (exit {finished.returncode}):\n{finished.stdout[-2000:]}\n{finished.stderr[-3000:]}")
    result = json.loads(lines[-1].removeprefix("REFERENCE_RESULT "))
    return {"images_per_s": measured(result["epochs"]), "wall_s": round(time.perf_counter() - started, 1), **result}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference-python", default=os.environ.get("VLOC_REFERENCE_PYTHON"),
                        help="an interpreter with ultralytics installed (default: $VLOC_REFERENCE_PYTHON); absent: the reference is skipped")
    parser.add_argument("--data", type=Path, default=REPO / "datasets" / "markers_small" / "dataset.yaml", help="YOLO dataset YAML (markers_small is rendered on first use)")
    parser.add_argument("--experiment", default="yolov8n_cpu", help="the vloc experiment (a YOLOv8n one for a like-for-like comparison)")
    parser.add_argument("--imgsz", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2, help="torch threads on both sides")
    parser.add_argument("--workers", type=int, default=1, help="loader worker processes on both sides")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per run; the first is warm-up and not timed")
    parser.add_argument("--images", type=int, default=None, help="train on the first N training images only (both sides; default all)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (vloc and reference once each)")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here (default: stdout)")
    parser.add_argument("--variant", default=None,
                        help="a second vloc side with these extra overrides (space-separated k=v), timed in every round beside "
                             "the first, e.g. --variant 'data.worker_nice=10': an A/B on the same machine state")
    parser.add_argument("vloc_overrides", nargs="*", help="extra vloc-train overrides (k=v), e.g. data.cache=false")
    args = parser.parse_args(argv)
    ensure_dataset(args.data)
    available, reference_note = reference_available(args.reference_python)
    if not available:
        print(f"reference skipped: {reference_note} (install ultralytics into a separate environment and pass --reference-python)", file=sys.stderr)
    variant = args.variant.split() if args.variant else []
    rounds = []
    with tempfile.TemporaryDirectory(prefix="vloc_vs_reference_") as scratch:
        scratch_dir = Path(scratch)
        fraction = 1.0
        data_yaml = None
        if available:
            data_yaml, train_count = reference_dataset(args.data, scratch_dir / "reference_data")
            fraction = min(1.0, args.images / train_count) if args.images else 1.0
        for index in range(args.rounds):
            order = ["vloc", *(["variant"] if variant else []), "reference"]
            order = order if index % 2 == 0 else order[::-1]
            row: dict = {"round": index, "order": [side for side in order if available or side != "reference"]}
            for side in row["order"]:
                workdir = scratch_dir / f"{side}_{index}"
                workdir.mkdir()
                load = os.getloadavg()[0]
                if side == "reference":
                    result = run_reference(args, data_yaml, fraction, workdir)
                else:
                    result = run_vloc(args, args.images, workdir, variant if side == "variant" else [])
                row[side] = {"load_average_1min_before": round(load, 2), **result}
                print(f"round {index} {side}: {result['images_per_s']:.2f} images/s (load {load:.1f})", file=sys.stderr)
            rounds.append(row)
    vloc_median = statistics.median(row["vloc"]["images_per_s"] for row in rounds)
    report: dict = {
        "settings": {"experiment": args.experiment, "data": str(args.data), "images": args.images, "imgsz": args.imgsz, "batch": args.batch,
                     "threads": args.threads, "workers": args.workers, "epochs": args.epochs, "timed_epochs": max(args.epochs - 1, 1),
                     "rounds": args.rounds, "amp": False, "mosaic_all_epochs": True, "vloc_overrides": args.vloc_overrides,
                     "variant_overrides": variant},
        "machine": {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
                    "python": platform.python_version()},
        "vloc_images_per_s_median": round(vloc_median, 3),
        "reference": {"skipped": not available, "note": reference_note, "python": args.reference_python},
        "rounds": rounds,
    }  # fmt: skip
    if variant:
        variant_median = statistics.median(row["variant"]["images_per_s"] for row in rounds)
        report.update(variant_images_per_s_median=round(variant_median, 3), variant_over_vloc=round(variant_median / vloc_median, 3),
                      variant_over_vloc_per_round=[round(row["variant"]["images_per_s"] / row["vloc"]["images_per_s"], 3) for row in rounds])  # fmt: skip
        print(f"variant {' '.join(variant)}: {variant_median:.2f} images/s, {variant_median / vloc_median:.3f}x vloc", file=sys.stderr)
    if available:
        reference_median = statistics.median(row["reference"]["images_per_s"] for row in rounds)
        ratio = vloc_median / reference_median
        report.update(reference_images_per_s_median=round(reference_median, 3), ratio_of_medians=round(ratio, 3), goal_ratio=GOAL_RATIO,
                      goal_met=ratio >= GOAL_RATIO,
                      ratio_per_round=[round(row["vloc"]["images_per_s"] / row["reference"]["images_per_s"], 3) for row in rounds])  # fmt: skip
        if variant:
            report.update(variant_ratio_of_medians=round(variant_median / reference_median, 3),
                          variant_goal_met=variant_median / reference_median >= GOAL_RATIO)
        print(f"vloc {vloc_median:.2f} images/s, reference {reference_median:.2f}: ratio {ratio:.3f} (goal {GOAL_RATIO})", file=sys.stderr)
    else:
        report.update(ratio_of_medians=None, goal_ratio=GOAL_RATIO, goal_met=None)
    text = json.dumps(report, indent=1) + "\n"
    if args.out:
        from vloc_runtime.formats import atomic_write_text

        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
