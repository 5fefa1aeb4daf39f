"""Cost of one network at one input size: params, size, GFLOPs and pre / infer / post latency.

Pre- and post-processing are the runtime pipeline's own (``module.runtime_pipeline``), so the
figures are what a deployment pays; inference is timed for PyTorch (the fused export
network) and for onnxruntime (the exported file), on the same preprocessed tensor.
"""

from __future__ import annotations

import importlib
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from vloc_runtime.model import load_onnx
from vloc_runtime.subcommands import CommandError

from vloc_train.export.onnx_export import _export_network, export_onnx
from vloc_train.lit.base import VlocModule
from vloc_train.run import cost

# A typical camera frame; preprocessing resizes it to the network input like a live image.
FRAME_SHAPE = (480, 640, 3)


def _significant(value: float, digits: int = 6) -> float:
    return float(f"{value:.{digits}g}")


def median_ms(function: Callable[[], Any], warmup: int, repeats: int) -> float:
    for _ in range(warmup):
        function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(times)


def pipeline_class(module: VlocModule) -> type:
    if not module.runtime_pipeline:
        raise CommandError(f"{type(module).__name__} names no runtime_pipeline; vloc-bench cannot time pre/post-processing")
    module_name, _, class_name = module.runtime_pipeline.partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def _postprocess_step(pipeline: Any, outputs: list[np.ndarray], context: Any) -> Callable[[], Any]:
    """Post-processing as deployed. For embedding pipelines that includes the comparison with a
    keyframe (the loop query's distance), which is what follows every embedding at run time."""
    if hasattr(pipeline, "distance_between"):
        keyframe = pipeline.postprocess(outputs, context)
        return lambda: pipeline.distance_between(pipeline.postprocess(outputs, context), keyframe)
    return lambda: pipeline.postprocess(outputs, context)


@torch.no_grad()
def bench_module(module: VlocModule, name: str, image_size: tuple[int, int] | None, warmup: int, repeats: int,
                 threads: int, opset: int, batch_size: int = 1) -> dict[str, Any]:  # fmt: skip
    torch.set_num_threads(threads)
    network, example = _export_network(module, image_size)
    height, width = int(example.shape[-2]), int(example.shape[-1])
    row: dict[str, Any] = {
        "model": name, "task": module.task, "imgsz": [height, width], "batch_size": batch_size,
        "params": int(module.parameter_count()), "params_fused": cost.parameter_count(network),
        "size_mb": _significant(cost.fp32_size_mb(network)), "gflops": _significant(cost.gflops(network, example)),
    }  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="vloc-bench-") as scratch:
        onnx_path = export_onnx(module, Path(scratch) / f"{name}.onnx", opset=opset, image_size=(height, width)).path
        row["onnx_mb"] = _significant(onnx_path.stat().st_size / 1e6)
        onnx_model = load_onnx(onnx_path, module.task, threads=threads)
        pipeline = pipeline_class(module)(onnx_model)
        frame = np.random.default_rng(0).integers(0, 256, FRAME_SHAPE, dtype=np.uint8)
        tensor, context = pipeline.preprocess(frame)
        if batch_size > 1:
            tensor = np.repeat(tensor, batch_size, axis=0)
        torch_input = torch.from_numpy(np.ascontiguousarray(tensor))
        pre_ms = median_ms(lambda: pipeline.preprocess(frame), warmup, repeats)
        outputs = pipeline.infer(tensor)
        post_ms = median_ms(_postprocess_step(pipeline, outputs, context), warmup, repeats)
        backends = {
            "torch": median_ms(lambda: network(torch_input), warmup, repeats),
            "onnxruntime": median_ms(lambda: pipeline.infer(tensor), warmup, repeats),
        }
    for backend, infer_ms in backends.items():
        total = pre_ms + infer_ms + post_ms
        row[backend] = {
            "latency_ms_pre": _significant(pre_ms, 4), "latency_ms_infer": _significant(infer_ms, 4),
            "latency_ms_post": _significant(post_ms, 4), "fps": _significant(1000.0 / total, 4) if total > 0 else None,
        }  # fmt: skip
    return row


def markdown_table(rows: list[dict[str, Any]], threads: int) -> str:
    header = (
        "| model | imgsz | params (M) | size fp32 (MB) | GFLOPs | backend | pre (ms) | infer (ms) | post (ms) | FPS | infer vs first |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    reference = {backend: rows[0][backend]["latency_ms_infer"] for backend in ("torch", "onnxruntime")} if rows else {}
    for row in rows:
        for backend in ("torch", "onnxruntime"):
            timing = row[backend]
            ratio = reference[backend] / timing["latency_ms_infer"] if timing["latency_ms_infer"] else float("nan")
            lines.append(
                f"| {row['model']} | {row['imgsz'][0]}x{row['imgsz'][1]} | {row['params'] / 1e6:.2f} | {row['size_mb']:.1f} | "
                f"{row['gflops']:.2f} | {backend} | {timing['latency_ms_pre']:.2f} | {timing['latency_ms_infer']:.2f} | "
                f"{timing['latency_ms_post']:.3f} | {timing['fps']:.1f} | {ratio:.2f}x |"
            )
    note = (
        f"\nCPU, {threads} thread(s), batch {rows[0]['batch_size'] if rows else 1}; medians. Pre-processing starts from a "
        f"{FRAME_SHAPE[1]}x{FRAME_SHAPE[0]} BGR frame. 'infer vs first' = first model's inference time / this one's "
        "(>1: faster). Untrained weights (cost does not depend on them).\n"
    )
    return header + "\n".join(lines) + "\n" + note
