#!/usr/bin/env python
"""Lightv8n against YOLOv8n in onnxruntime: where the time goes per layer, and the latency ratio.

Both networks are untrained (seeded), nc 13, BatchNorm fused, decoding included, and exported by
the project's exporter (``vloc_train.export.onnx_export.export_onnx``), so onnxruntime sees the
files the runtime serves. Sessions use the runtime's options (``vloc_runtime.model.load_onnx``:
``intra_op_num_threads`` = ``--threads``, one inter-op thread, onnxruntime's default full graph
optimisation, which on x86 includes the NCHWc blocked layout).

Examples (idle 2-core machine: ``layers`` about 1 minute, ``ratio`` about 3)::

    # per layer and per kind of operation: GFLOPs, ms (onnxruntime profiling, median per node), GFLOP/s
    python scripts/bench_lightv8n.py layers --sizes 320 640 --threads 2
    # the goal figures: ORT latency ratio (median over interleaved rounds), GFLOPs and params ratios
    python scripts/bench_lightv8n.py ratio --sizes 320 640 --threads 2 --rounds 40

``ratio`` runs the two models alternately, one inference each per round (the order flips every
round), so a machine shared with other jobs slows both alike; the figure to read is the ratio of
the medians (and the median of the per-round ratios next to it). Each run appends to the JSON
(default ``outputs/bench_lightv8n/<mode>.json``) with its start time and the load average before
and after, so repeats show the noise. Profiling adds a little time per node, so ``layers`` gives
shares; ``ratio`` gives latencies.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NUM_CLASSES = 13  # the marker classes of seed 002

# name -> build_yolov8 keyword arguments (scale n, nc 13)
MODELS: dict[str, dict[str, Any]] = {
    "yolov8n": {"head": "detect", "structure": "full"},
    "lightv8n": {"head": "gdetect", "structure": "trim"},
    # one GhostConv per head branch (model=lightv8n_single_ghost), the cheaper reading of GDetect
    "lightv8n_single_ghost": {"head": "gdetect_single", "structure": "trim"},
}
BASELINE = "yolov8n"


def _progress(message: str) -> None:
    print(f"[bench_lightv8n {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def build_network(name: str) -> Any:
    """The fused export network (``DecodedDetector``) of ``name``, seeded; what ``DetectionModule.export_model`` gives."""
    import torch

    from vloc_train.models.blocks import fuse_model
    from vloc_train.models.yolov8 import DecodedDetector, build_yolov8

    torch.manual_seed(0)
    return DecodedDetector(fuse_model(build_yolov8(NUM_CLASSES, "n", **MODELS[name]).eval())).eval()


def export_model(name: str, size: int, out_dir: Path) -> Path:
    """Export ``name`` at ``size`` x ``size`` through the project's exporter (random weights: speed only)."""
    import torch

    from vloc_train.export.onnx_export import export_onnx
    from vloc_train.lit.base import VlocModule

    network = build_network(name)

    class UntrainedDetector(VlocModule):
        task = "detect"

        def export_model(self) -> torch.nn.Module:
            return network

        def export_example_input(self, batch_size: int = 1) -> torch.Tensor:
            return torch.rand(batch_size, 3, size, size)

        def export_output_names(self) -> list[str]:
            return ["predictions"]

        def export_metadata(self) -> dict[str, str]:
            return {
                "class_names": json.dumps([f"marker_{i}" for i in range(NUM_CLASSES)]),
                "strides": json.dumps(list(network.model.strides)),
                "conf_threshold": "0.25",
                "iou_threshold": "0.7",
            }

    path = out_dir / f"{name}_{size}.onnx"
    export_onnx(UntrainedDetector(), path, exported_from={"untrained": name, "note": "random weights, for timing only"})
    return path


def flop_breakdown(name: str, size: int) -> tuple[float, dict[str, float], dict[str, tuple[float, str]]]:
    """(total GFLOPs, GFLOPs per layer group, {leaf conv module: (GFLOPs, kind)}) of the fused network.

    Counted as ``vloc_train.run.cost.gflops`` counts (torch's FlopCounterMode, 2 FLOPs per multiply-add).
    """
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    network = build_network(name)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        network(torch.rand(1, 3, size, size))
    counts = {module: sum(per_op.values()) / 1e9 for module, per_op in counter.get_flop_counts().items()}
    total = counter.get_total_flops() / 1e9
    strides = network.model.strides
    groups: dict[str, float] = collections.defaultdict(float)
    convs: dict[str, tuple[float, str]] = {}
    for module_name, module in network.named_modules():
        if isinstance(module, torch.nn.Conv2d):
            flops = counts.get(f"DecodedDetector.{module_name}", 0.0)
            convs[module_name] = (flops, conv_kind(module.groups, module.kernel_size[0]))
            groups[torch_group(module_name, strides)] += flops
    groups["decode"] += max(0.0, total - sum(groups.values()))
    return total, dict(groups), convs


def conv_kind(groups: int, kernel: int) -> str:
    return f"conv depthwise {kernel}x{kernel}" if groups > 1 else f"conv {kernel}x{kernel}"


def torch_group(module_name: str, strides: tuple[int, ...]) -> str:
    """``model.layer4.blocks.0.reduce.conv`` -> ``layer4``; head branches -> ``head box s8`` etc."""
    head = re.search(r"head\.(box|class)_branches\.(\d+)", module_name)
    if head:
        return f"head {head.group(1)} s{strides[int(head.group(2))]}"
    layer = re.search(r"\blayer(\d+)\b", module_name)
    if layer:
        return f"layer{layer.group(1)}"
    return "decode"


def node_group(node_name: str, strides: tuple[int, ...]) -> str | None:
    """The group of an onnxruntime node from its name (the exporter's module path); None when the name has none."""
    # DetectHead.predict calls the branches from a method, so their scope has no "/head/" prefix
    head = re.search(r"/(box|class)_branches\.(\d+)/", node_name)
    if head:
        return f"head {head.group(1)} s{strides[int(head.group(2))]}"
    layer = re.search(r"/layer(\d+)/", node_name)
    if layer:
        return f"layer{layer.group(1)}"
    if re.search(r"/(concat|upsample)(_\d+)?/", node_name):
        return "neck concat/upsample"
    if node_name.startswith(("Reorder", "reorder")):
        return None
    return "decode"


def node_kind(node_name: str, op_type: str, attributes: dict[str, Any]) -> str:
    if op_type in ("Conv", "FusedConv"):
        kernel = attributes.get("kernel_shape", [1])[0]
        return conv_kind(int(attributes.get("group", 1)), int(kernel))
    if op_type in ("QuickGelu", "Silu") or (op_type in ("Sigmoid", "Mul") and "/act/" in node_name):
        return "activation (SiLU)"
    if op_type in ("Concat", "Split", "Slice"):
        return "concat/split/slice"
    if op_type in ("ReorderInput", "ReorderOutput"):
        return "layout reorder (NCHWc)"
    if op_type in ("MaxPool", "Upsample", "Resize"):
        return "pool/upsample"
    if op_type == "Add":
        return "residual add"
    return "decode & shape ops"


def session_options(threads: int, profile_prefix: str | None = None, optimized_path: Path | None = None) -> Any:
    """The runtime's session options (``vloc_runtime.model._open_session``), plus profiling / the optimised graph."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    if profile_prefix is not None:
        options.enable_profiling = True
        options.profile_file_prefix = profile_prefix
    if optimized_path is not None:
        options.optimized_model_filepath = str(optimized_path)
    return options


def optimized_nodes(path: Path, threads: int, scratch: Path) -> dict[str, dict[str, Any]]:
    """Node name -> {op_type, attributes, inputs, outputs} of the graph onnxruntime actually runs."""
    import onnx
    import onnxruntime as ort

    optimized = scratch / f"{path.stem}.optimized.onnx"
    ort.InferenceSession(str(path), session_options(threads, optimized_path=optimized), providers=["CPUExecutionProvider"])
    nodes = {}
    for node in onnx.load(str(optimized)).graph.node:
        attributes = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        nodes[node.name] = {"op_type": node.op_type, "attributes": attributes, "inputs": list(node.input), "outputs": list(node.output)}
    return nodes


def assign_groups(nodes: dict[str, dict[str, Any]], strides: tuple[int, ...]) -> dict[str, str]:
    """Group of every node; a layout reorder goes to the group of the node that produced its input."""
    producer = {output: name for name, node in nodes.items() for output in node["outputs"]}
    groups: dict[str, str] = {}

    def group_of(name: str, depth: int = 0) -> str:
        if name in groups:
            return groups[name]
        found = node_group(name, strides)
        if found is None and depth < 8:
            sources = [producer[i] for i in nodes[name]["inputs"] if i in producer]
            found = group_of(sources[0], depth + 1) if sources else "input"
        groups[name] = found or "input"
        return groups[name]

    for name in nodes:
        group_of(name)
    return groups


def parse_profile(profile_path: Path, warmup: int) -> tuple[dict[str, list[float]], list[float]]:
    """Per node the kernel times in ms (first ``warmup`` runs dropped), and the whole-run times in ms."""
    events = json.loads(profile_path.read_text())
    per_node: dict[str, list[float]] = collections.defaultdict(list)
    runs: list[float] = []
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            per_node[event["name"][: -len("_kernel_time")]].append(event["dur"] / 1000.0)
        elif event.get("name") == "model_run":
            runs.append(event["dur"] / 1000.0)
    return {name: times[warmup:] for name, times in per_node.items()}, runs[warmup:]


def load_average() -> list[float]:
    return [round(value, 2) for value in os.getloadavg()]


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def machine() -> dict[str, Any]:
    import onnxruntime as ort
    import torch

    from vloc_train.run.provenance import cpu_model

    return {"platform": platform.platform(), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            "onnxruntime": ort.__version__, "torch": torch.__version__}  # fmt: skip


def layers(args: argparse.Namespace, scratch: Path) -> dict[str, Any]:
    import onnxruntime as ort

    results: list[dict[str, Any]] = []
    for size in args.sizes:
        paths = {name: export_model(name, size, scratch) for name in args.models}
        sessions, prefixes = {}, {}
        for name, path in paths.items():
            prefixes[name] = str(scratch / f"profile_{name}_{size}")
            sessions[name] = ort.InferenceSession(
                str(path), session_options(args.threads, profile_prefix=prefixes[name]), providers=["CPUExecutionProvider"]
            )
        image = np.random.default_rng(0).random((1, 3, size, size), dtype=np.float32)
        _progress(f"{size}: profiling {', '.join(args.models)} ({args.warmup} warm-up + {args.runs} runs each, interleaved)")
        for run in range(args.warmup + args.runs):
            for name in args.models if run % 2 == 0 else reversed(args.models):
                sessions[name].run(None, {"images": image})
        for name in args.models:
            network = build_network(name)
            strides = tuple(network.model.strides)
            total_gflops, group_gflops, convs = flop_breakdown(name, size)
            profile = Path(sessions[name].end_profiling())
            per_node, runs = parse_profile(profile, args.warmup)
            nodes = optimized_nodes(paths[name], args.threads, scratch)
            groups = assign_groups(nodes, strides)
            # median: the typical cost; min: the cost without other processes' interference
            node_ms = {node: statistics.median(times) for node, times in per_node.items() if times}
            node_min = {node: min(times) for node, times in per_node.items() if times}
            group_ms: dict[str, float] = collections.defaultdict(float)
            kind_ms: dict[str, float] = collections.defaultdict(float)
            group_min: dict[str, float] = collections.defaultdict(float)
            kind_min: dict[str, float] = collections.defaultdict(float)
            for node, ms in node_ms.items():
                info = nodes.get(node, {"op_type": "unknown", "attributes": {}})
                group = groups.get(node, node_group(node, strides) or "input")
                kind = node_kind(node, info["op_type"], info["attributes"])
                group_ms[group] += ms
                kind_ms[kind] += ms
                group_min[group] += node_min[node]
                kind_min[kind] += node_min[node]
            kind_gflops: dict[str, float] = collections.defaultdict(float)
            for flops, kind in convs.values():
                kind_gflops[kind] += flops
            summed, summed_min = sum(node_ms.values()), sum(node_min.values())
            names = sorted(set(group_ms) | set(group_gflops), key=lambda g: -group_ms.get(g, 0.0))
            results.append({
                "model": name, "imgsz": size, "gflops": round(total_gflops, 4),
                "run_ms_median_profiled": round(statistics.median(runs), 3), "node_ms_sum": round(summed, 3),
                "node_ms_min_sum": round(summed_min, 3),
                "groups": [_share_row(g, group_gflops.get(g, 0.0), group_ms.get(g, 0.0), summed, group_min.get(g, 0.0))
                           for g in names],
                "kinds": [_share_row(k, kind_gflops.get(k, 0.0), kind_ms.get(k, 0.0), summed, kind_min[k])
                          for k in sorted(kind_ms, key=lambda k: -kind_ms[k])],
                "top_nodes": [{"node": n, "op": nodes.get(n, {}).get("op_type", "?"), "ms": round(ms, 3)}
                              for n, ms in sorted(node_ms.items(), key=lambda kv: -kv[1])[:20]],
            })  # fmt: skip
            _progress(f"{size} {name}: {total_gflops:.2f} GFLOPs, run {statistics.median(runs):.1f} ms (profiled)")
    return {"results": results}


def _share_row(name: str, gflops: float, ms: float, total_ms: float, ms_min: float) -> dict[str, Any]:
    """One group / kind: GFLOPs, ms (sum of its nodes' medians) and share of the sum, ms_min, GFLOP/s at ms_min."""
    return {
        "name": name, "gflops": round(gflops, 4), "ms": round(ms, 3), "share": round(ms / total_ms, 4) if total_ms else 0.0,
        "ms_min": round(ms_min, 3), "gflop_per_s": round(gflops / (ms_min / 1000.0), 2) if ms_min > 0 and gflops > 0 else None,
    }


def ratio(args: argparse.Namespace, scratch: Path) -> dict[str, Any]:
    import torch
    from vloc_runtime.model import load_onnx

    from vloc_train.run import cost

    if BASELINE not in args.models:
        raise SystemExit(f"--models must include the baseline {BASELINE}")
    results: list[dict[str, Any]] = []
    for size in args.sizes:
        sessions = {name: load_onnx(export_model(name, size, scratch), "detect", threads=args.threads).session
                    for name in args.models}  # fmt: skip
        image = np.random.default_rng(0).random((1, 3, size, size), dtype=np.float32)
        for name in args.models:
            for _ in range(args.warmup):
                sessions[name].run(None, {"images": image})
        times: dict[str, list[float]] = {name: [] for name in args.models}
        cpu_times: dict[str, list[float]] = {name: [] for name in args.models}
        _progress(f"{size}: {args.rounds} interleaved rounds of {', '.join(args.models)}")
        for round_index in range(args.rounds):
            for name in args.models if round_index % 2 == 0 else list(reversed(args.models)):
                start, start_cpu = time.perf_counter(), time.process_time()
                sessions[name].run(None, {"images": image})
                times[name].append((time.perf_counter() - start) * 1000.0)
                cpu_times[name].append((time.process_time() - start_cpu) * 1000.0)
        base, base_p10 = statistics.median(times[BASELINE]), _percentile(times[BASELINE], 10)
        base_cpu = statistics.median(cpu_times[BASELINE])
        for name in args.models:
            network = build_network(name)
            example = torch.rand(1, 3, size, size)
            median, p10, cpu = statistics.median(times[name]), _percentile(times[name], 10), statistics.median(cpu_times[name])
            paired = [t / b for t, b in zip(times[name], times[BASELINE])]
            results.append({
                "model": name, "imgsz": size, "params_fused": cost.parameter_count(network),
                "gflops": round(cost.gflops(network, example), 4), "ort_ms_median": round(median, 3),
                "ort_ms_p10_p25_p75": [round(p10, 3), round(_percentile(times[name], 25), 3), round(_percentile(times[name], 75), 3)],
                "ratio_of_medians": round(median / base, 4), "median_of_paired_ratios": round(statistics.median(paired), 4),
                # less sensitive to other processes on a shared machine: the fast tail, and CPU time
                # (with more than one thread CPU time also counts onnxruntime's spin-waiting)
                "ratio_of_p10": round(p10 / base_p10, 4), "cpu_ms_median": round(cpu, 3), "ratio_of_cpu_medians": round(cpu / base_cpu, 4),
            })  # fmt: skip
        baseline_row = next(r for r in results if r["model"] == BASELINE and r["imgsz"] == size)
        for row in results:
            if row["imgsz"] == size:
                row["gflops_ratio"] = round(row["gflops"] / baseline_row["gflops"], 4)
                row["params_ratio"] = round(row["params_fused"] / baseline_row["params_fused"], 4)
                _progress(f"{size} {row['model']}: {row['ort_ms_median']:.1f} ms, latency x{row['ratio_of_medians']:.3f} "
                          f"(p10 x{row['ratio_of_p10']:.3f}, cpu x{row['ratio_of_cpu_medians']:.3f}), "
                          f"GFLOPs {row['gflops']:.3f} (x{row['gflops_ratio']:.3f}), params x{row['params_ratio']:.3f}")  # fmt: skip
    return {"results": results}


def _percentile(values: list[float], percent: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), percent))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=("layers", "ratio"))
    parser.add_argument("--sizes", type=int, nargs="+", default=[320, 640], help="square input sizes (multiples of 32)")
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--runs", type=int, default=30, help="layers: profiled runs per model")
    parser.add_argument("--rounds", type=int, default=40, help="ratio: interleaved rounds (one inference per model each)")
    parser.add_argument("--out", type=Path, default=None, help="JSON to append to (default outputs/bench_lightv8n/<mode>.json)")
    args = parser.parse_args(argv)
    bad = [size for size in args.sizes if size <= 0 or size % 32]
    if bad:
        parser.error(f"--sizes: {bad[0]} is not a positive multiple of 32")
    out = args.out or ROOT / "outputs" / "bench_lightv8n" / f"{args.mode}.json"

    from vloc_runtime.formats import atomic_write_text

    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    before, uptime_before = load_average(), uptime()
    with tempfile.TemporaryDirectory(prefix="bench-lightv8n-") as scratch:
        result = (layers if args.mode == "layers" else ratio)(args, Path(scratch))
    result = {
        "mode": args.mode, "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "started_utc": started, "threads": args.threads, "sizes": args.sizes, "models": args.models,
        "load_average_1_5_15min_before": before, "load_average_1_5_15min_after": load_average(),
        "uptime_before": uptime_before, "uptime_after": uptime(), "machine": machine(), **result,
    }  # fmt: skip
    report = json.loads(out.read_text()) if out.is_file() else {"runs": []}
    report["runs"].append(result)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(report, indent=1) + "\n")
    _progress(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
