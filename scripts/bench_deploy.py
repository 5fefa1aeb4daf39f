#!/usr/bin/env python
"""Deploying the detector on a small CPU: INT8 (onnxruntime static QDQ) and rectangular input, measured side by side.

Examples (each run well under 2 minutes on 2 cores; results merge into one JSON)::

    # speed: untrained (random-weight) exports, fp32 and int8, square and rect, 1 and 2 threads, interleaved
    python scripts/bench_deploy.py timing --variant lightv8n --sizes 320 256x320
    python scripts/bench_deploy.py timing --variant yolov8n --sizes 640 480x640 --iterations 8
    # accuracy: a trained checkpoint's fp32 export against its int8 (decode tail float / quantized) and rect exports
    python scripts/bench_deploy.py accuracy --ckpt outputs/detect/lightv8n_cpu/<run>/checkpoints/best.ckpt

INT8 recipe (``quantize_int8``): ``quant_pre_process`` (ONNX shape inference + graph
optimisation), then ``quantize_static`` in QDQ format, per-channel int8 weights, uint8
activations (U8S8, the fast path of onnxruntime's x86 kernels), MinMax calibration on
frames pre-processed exactly as the runtime does (``Detector.preprocess``: letterbox to the
file's input size, RGB, 0-1). Every node downstream of the head's prediction convolutions
(the DFL softmax and its 1x1 conv, the anchor arithmetic, the class sigmoid and the final
concat of boxes with scores) stays float: box coordinates span 0-640 px, and one uint8 scale
across them would cost pixels; the final concat would share one scale between pixels and
probabilities. The file keeps the fp32 file's metadata plus ``quantization: int8`` and the
calibration set, so ``vloc_runtime`` loads it unchanged.

Timing interleaves the sessions (fp32 square, fp32 rect, int8 square, int8 rect) round by
round, so a machine shared with other jobs slows them alike: read the ratios.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_positioning import export_untrained, parse_size  # noqa: E402
from vloc_runtime.detection import Detector, box_iou, match_by_score  # noqa: E402
from vloc_runtime.formats import atomic_write_text  # noqa: E402
from vloc_runtime.images import IMAGE_SUFFIXES, list_images  # noqa: E402
from vloc_runtime.model import load_onnx  # noqa: E402
from vloc_runtime.subcommands import CommandError  # noqa: E402


def calibration_tensors(model_path: Path, image_dir: Path, count: int) -> tuple[list[np.ndarray], list[str]]:
    """The first ``count`` images of ``image_dir`` (sorted), pre-processed by the runtime's own Detector."""
    if not image_dir.is_dir():
        raise CommandError(f"{image_dir}: calibration image folder not found")
    paths = list_images(image_dir, required=False)[:count]
    if not paths:
        raise CommandError(f"{image_dir}: no calibration images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    detector = Detector(load_onnx(model_path, "detect"))
    return [detector.preprocess(cv2.imread(str(p), cv2.IMREAD_COLOR))[0] for p in paths], [p.name for p in paths]


def decode_tail(model) -> list[str]:
    """Names of the nodes downstream of the prediction convolutions (Conv nodes whose output no Sigmoid of a SiLU reads)."""
    consumers: dict[str, list] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    starts = [n for n in model.graph.node if n.op_type == "Conv" and not any(c.op_type == "Sigmoid" for c in consumers.get(n.output[0], []))]
    tail: set[str] = set()
    stack = [output for node in starts for output in node.output]
    while stack:
        for consumer in consumers.get(stack.pop(), []):
            if consumer.name not in tail:
                tail.add(consumer.name)
                stack.extend(consumer.output)
    return sorted(tail)


def quantize_int8(fp32_path: Path, out: Path, image_dir: Path, count: int = 64, float_tail: bool = True) -> Path:
    """Static QDQ INT8 copy of ``fp32_path`` (see the module docstring), metadata carried over."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    tensors, names = calibration_tensors(fp32_path, image_dir, count)
    source = onnx.load(str(fp32_path))
    input_name = source.graph.input[0].name

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.remaining = iter(tensors)

        def get_next(self):
            tensor = next(self.remaining, None)
            return None if tensor is None else {input_name: tensor}

    with tempfile.TemporaryDirectory() as scratch:
        prepared = Path(scratch) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        excluded = decode_tail(onnx.load(str(prepared))) if float_tail else []
        quantize_static(
            str(prepared), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, nodes_to_exclude=excluded,
        )  # fmt: skip
    quantized = onnx.load(str(out))
    metadata = {entry.key: entry.value for entry in source.metadata_props}
    metadata["quantization"] = "int8"
    metadata["calibration"] = json.dumps({"images": str(image_dir), "count": len(names), "first": names[0], "last": names[-1],
                                          "method": "minmax", "format": "QDQ U8S8 per-channel", "float_decode_tail": float_tail})  # fmt: skip
    del quantized.metadata_props[:]
    for key, value in metadata.items():
        entry = quantized.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(quantized, str(out))
    return out


def time_interleaved(paths: dict[str, Path], frames: list[np.ndarray], threads: int, warmup: int, iterations: int) -> dict[str, dict]:
    """Median / mean onnxruntime latency of each file, the files' runs interleaved round by round."""
    detectors = {name: Detector(load_onnx(path, "detect", threads=threads)) for name, path in paths.items()}
    tensors = {name: [d.preprocess(f)[0] for f in frames] for name, d in detectors.items()}
    times: dict[str, list[float]] = {name: [] for name in paths}
    for step in range(warmup + iterations):
        for name, detector in detectors.items():
            tensor = tensors[name][step % len(frames)]
            start = time.perf_counter()
            detector.infer(tensor)
            if step >= warmup:
                times[name].append(1000.0 * (time.perf_counter() - start))
    return {name: {"median_ms": statistics.median(v), "mean_ms": statistics.fmean(v), "min_ms": min(v), "runs": len(v)} for name, v in times.items()}


def timing(args) -> dict:
    frames = [cv2.imread(str(p)) for p in sorted((args.data / "images" / "test").glob("*.png"))[:8]]
    rows = []
    with tempfile.TemporaryDirectory() as temporary:
        scratch = args.keep or temporary
        Path(scratch).mkdir(parents=True, exist_ok=True)
        paths: dict[str, Path] = {}
        sizes: dict[str, list[int]] = {}
        for size in args.sizes:
            tag = f"{size[0]}x{size[1]}"
            fp32 = export_untrained(args.variant, size, Path(scratch))
            paths[f"fp32 {tag}"] = fp32
            paths[f"int8 {tag}"] = quantize_int8(fp32, Path(scratch) / f"{fp32.stem}.int8.onnx", args.data / "images" / "train", args.calibration_count)
            sizes[f"fp32 {tag}"] = sizes[f"int8 {tag}"] = list(size)
        for threads in args.threads:
            measured = time_interleaved(paths, frames, threads, args.warmup, args.iterations)
            for name, figures in measured.items():
                precision, tag = name.split()
                rows.append({"model": args.variant, "weights": "untrained (random), timing only", "imgsz": sizes[name], "precision": precision,
                             "threads": threads, "size_mb": paths[name].stat().st_size / 1e6, **figures})  # fmt: skip
            square = f"{args.sizes[0][0]}x{args.sizes[0][1]}"
            for row in rows[-len(measured):]:
                tag = f"{row['imgsz'][0]}x{row['imgsz'][1]}"
                row["ratio_to_fp32_same_size"] = row["median_ms"] / measured[f"fp32 {tag}"]["median_ms"]
                row["ratio_to_fp32_" + square] = row["median_ms"] / measured[f"fp32 {square}"]["median_ms"]
    for row in rows:
        print(f"{row['model']} {row['imgsz'][0]}x{row['imgsz'][1]} {row['precision']} {row['threads']} thread(s): median "
              f"{row['median_ms']:.2f} ms, x{row['ratio_to_fp32_same_size']:.2f} of fp32 at this size", file=sys.stderr)  # fmt: skip
    return {"kind": "timing", "variant": args.variant, "sizes": [list(s) for s in args.sizes], "rows": rows}


def match(reference, candidate, iou_min: float = 0.5) -> tuple[int, list[float], list[float]]:
    """Greedy one-to-one matching by score: (matched count, IoUs of the matches, |score differences|)."""
    if not len(reference) or not len(candidate):
        return 0, [], []
    ious = box_iou(reference.boxes_xyxy, candidate.boxes_xyxy)
    pairs = [(row, column, iou) for row, column, iou in
             match_by_score(ious, reference.scores, reference.class_ids, candidate.class_ids, iou_min) if column >= 0]  # fmt: skip
    score_diffs = [abs(float(reference.scores[row]) - float(candidate.scores[column])) for row, column, _ in pairs]
    return len(pairs), [iou for _, _, iou in pairs], score_diffs


def accuracy(args) -> dict:
    import torch
    from vloc_runtime.positioning import read_marker_labels

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.base import load_module_from_checkpoint
    from vloc_train.metrics.detection import ImageBoxes, evaluate_detections

    torch.set_num_threads(1)
    module = load_module_from_checkpoint(args.ckpt)
    imgsz = int(module.hparams.imgsz)
    test_paths = sorted((args.data / "images" / "test").glob("*.png"))[: args.images]
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        files = {f"fp32 {imgsz}x{imgsz}": export_onnx(module, scratch / "fp32.onnx").path}
        for size in args.rect:
            files[f"fp32 {size[0]}x{size[1]}"] = export_onnx(module, scratch / f"fp32_{size[0]}x{size[1]}.onnx", image_size=size).path
        calibration = args.data / "images" / "train"
        files[f"int8 {imgsz}x{imgsz}"] = quantize_int8(files[f"fp32 {imgsz}x{imgsz}"], scratch / "int8.onnx", calibration, args.calibration_count)
        files[f"int8 {imgsz}x{imgsz} (decode tail quantized too)"] = quantize_int8(
            files[f"fp32 {imgsz}x{imgsz}"], scratch / "int8_all.onnx", calibration, args.calibration_count, float_tail=False)  # fmt: skip
        frames = [cv2.imread(str(p)) for p in test_paths]
        truth = []
        for path, frame in zip(test_paths, frames):
            labels = read_marker_labels(args.data / "labels" / "test" / f"{path.stem}.txt", frame.shape[1], frame.shape[0])
            truth.append(ImageBoxes(np.array([o.box_xyxy for o in labels]).reshape(-1, 4), np.array([o.marker_id for o in labels], dtype=np.int64)))
        reference_name = f"fp32 {imgsz}x{imgsz}"
        found = {}
        results = {}
        for name, path in files.items():
            model = load_onnx(path, "detect", threads=1)
            at_threshold = Detector(model)
            low = Detector(model, conf_threshold=0.001)
            found[name] = [at_threshold(f) for f in frames]
            scored = [low(f) for f in frames]
            metrics = evaluate_detections(truth, [ImageBoxes(d.boxes_xyxy, d.class_ids, d.scores) for d in scored], module.class_names)
            results[name] = {"file": path.name, "precision": str(model.metadata.get("quantization", "fp32")), "imgsz": list(model.input_size),
                             "size_mb": path.stat().st_size / 1e6, "test_map50": metrics.map50, "test_map50_95": metrics.map50_95,
                             "detections_at_conf": int(sum(len(d) for d in found[name])), "conf_threshold": at_threshold.conf_threshold}  # fmt: skip
        for name in files:
            matched, ious, diffs = 0, [], []
            for reference, candidate in zip(found[reference_name], found[name]):
                m, i, d = match(reference, candidate)
                matched, ious, diffs = matched + m, ious + i, diffs + d
            total = results[reference_name]["detections_at_conf"]
            results[name]["agreement_with_" + reference_name.replace(" ", "_")] = {
                "matched_of_reference": f"{matched}/{total}", "recall_of_reference": matched / total if total else None,
                "precision_vs_reference": matched / results[name]["detections_at_conf"] if results[name]["detections_at_conf"] else None,
                "mean_iou_matched": statistics.fmean(ious) if ious else None, "mean_abs_score_diff": statistics.fmean(diffs) if diffs else None,
            }  # fmt: skip
    for name, row in results.items():
        print(f"{name}: mAP50 {row['test_map50']:.4f} mAP50-95 {row['test_map50_95']:.4f}, {row['detections_at_conf']} detections, "
              f"agreement {row['agreement_with_' + reference_name.replace(' ', '_')]}", file=sys.stderr)  # fmt: skip
    return {"kind": "accuracy", "checkpoint": str(args.ckpt), "test_images": len(test_paths), "rows": results}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    timing_parser = sub.add_parser("timing", help="fp32 vs int8, square vs rect latency (untrained exports)")
    timing_parser.add_argument("--variant", choices=("lightv8n", "yolov8n"), required=True)
    timing_parser.add_argument("--sizes", type=parse_size, nargs="+", default=[(320, 320), (256, 320)], help="first = the square reference")
    timing_parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    timing_parser.add_argument("--warmup", type=int, default=2)
    timing_parser.add_argument("--iterations", type=int, default=15)
    timing_parser.add_argument("--keep", type=Path, help="keep the exported fp32 and .int8.onnx files in this folder")
    accuracy_parser = sub.add_parser("accuracy", help="a trained checkpoint: int8 and rect detections against fp32")
    accuracy_parser.add_argument("--ckpt", type=Path, required=True)
    accuracy_parser.add_argument("--rect", type=parse_size, nargs="*", default=[(256, 320)])
    accuracy_parser.add_argument("--images", type=int, default=60)
    for each in (timing_parser, accuracy_parser):
        each.add_argument("--data", type=Path, default=Path("datasets/markers_small"))
        each.add_argument("--calibration-count", type=int, default=64)
        each.add_argument("--out", type=Path, default=Path("outputs/bench_deploy.json"))
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    load_before = list(os.getloadavg())
    try:
        result = timing(args) if args.command == "timing" else accuracy(args)
    except CommandError as error:
        print(f"bench_deploy: error: {error}", file=sys.stderr)
        return 2
    result.update({"started_utc": started, "load_average_1_5_15min_before": load_before, "load_average_1_5_15min_after": list(os.getloadavg()),
                   "machine": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count()})  # fmt: skip
    report = json.loads(args.out.read_text()) if args.out.is_file() else {"runs": []}
    report["runs"].append(result)  # every run is kept, with its start time and load: repeats show the noise
    atomic_write_text(args.out, json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
