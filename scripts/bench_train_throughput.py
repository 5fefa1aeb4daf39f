#!/usr/bin/env python
"""Training throughput of a YOLOv8-family model: images/s and the share of step time spent waiting for data.

Runs real training steps (mosaic + HSV + flip augmentation, loss, backward, SGD step) of
the DetectionModule on a YOLO dataset, for each (torch threads, loader workers) setting
asked for, and writes JSON:

    python scripts/bench_train_throughput.py --data datasets/markers_small/dataset.yaml \\
        --model yolov8n --imgsz 320 --batch 8 --steps 30 --sweep --out throughput.json

``data_wait_share`` = time blocked in ``next(loader)`` / total step time. Near 0 means the
loader keeps up and the network is the bottleneck. The issue's target is >= 22 images/s
for YOLOv8n at 320, batch 8, on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch


def measure(data: Path, model_name: str, imgsz: int, batch: int, steps: int, warmup: int, threads: int, workers: int, cache: bool) -> dict:
    import yaml

    from vloc_train.data.detection_datamodule import DetectionDataModule
    from vloc_train.lit.detect import DetectionModule

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    datamodule = DetectionDataModule(str(data), imgsz=imgsz, batch_size=batch, num_workers=workers, cache=cache, validate=False)
    datamodule.setup("fit")
    config = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "model" / f"{model_name}.yaml").read_text())
    # The Table 4 model configs inherit the rest from yolov8n.yaml (Hydra defaults), so take what each file sets.
    keys = ("architecture", "scale", "head", "structure", "reg_max", "box_loss")
    architecture = {key: config[key] for key in keys if key in config}
    module = DetectionModule(num_classes=datamodule.num_classes, imgsz=imgsz, **architecture)
    module.train()
    optimizer = torch.optim.SGD(module.parameters(), lr=0.001, momentum=0.9, nesterov=True)
    loader = datamodule.train_dataloader()
    iterator = iter(loader)
    wait, compute, images = 0.0, 0.0, 0
    for step in range(warmup + steps):
        started = time.perf_counter()
        try:
            batch_data = next(iterator)
        except StopIteration:
            iterator = iter(loader)
            batch_data = next(iterator)
        loaded = time.perf_counter()
        images_tensor, targets, _ = batch_data
        loss, _ = module.criterion(module(images_tensor), targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        finished = time.perf_counter()
        if step >= warmup:
            wait += loaded - started
            compute += finished - loaded
            images += images_tensor.shape[0]
    total = wait + compute
    return {
        "threads": threads, "workers": workers, "cache": cache,
        "images_per_s": round(images / total, 2), "data_wait_share": round(wait / total, 4),
        "step_ms": round(1000 * total / steps, 1), "compute_ms": round(1000 * compute / steps, 1),
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("datasets/markers_small/dataset.yaml"), help="YOLO dataset YAML")
    parser.add_argument("--model", default="yolov8n", help="a detection model config name (configs/model/)")
    parser.add_argument("--imgsz", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=30, help="timed steps per setting")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first (worker start-up, allocator)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    parser.add_argument("--workers", type=int, default=1, help="DataLoader worker processes")
    parser.add_argument("--cache", action="store_true", help="keep resized training images in RAM")
    parser.add_argument("--sweep", action="store_true", help="try threads in {1, cores} x workers in {0, 1, 2}")
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here (default: stdout)")
    args = parser.parse_args(argv)
    if not args.data.is_file():
        print(f"error: {args.data} not found; generate it with `vloc-data generate markers --out {args.data.parent}`", file=sys.stderr)
        return 2
    cores = os.cpu_count() or 1
    settings = [(t, w) for t in sorted({1, cores}) for w in (0, 1, 2)] if args.sweep else [(args.threads, args.workers)]
    results = []
    for threads, workers in settings:
        row = measure(args.data, args.model, args.imgsz, args.batch, args.steps, args.warmup, threads, workers, args.cache)
        print(json.dumps(row), file=sys.stderr)
        results.append(row)
    best = max(results, key=lambda r: r["images_per_s"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    report = {
        "model": args.model, "imgsz": args.imgsz, "batch": args.batch, "cpu_cores": cores, "load_average_1min": load,
        "torch_version": torch.__version__, "best": best, "target_images_per_s": 22.0 if args.model == "yolov8n" else None,
        "results": results,
    }  # fmt: skip
    text = json.dumps(report, indent=2) + "\n"
    if args.out:
        args.out.write_text(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
