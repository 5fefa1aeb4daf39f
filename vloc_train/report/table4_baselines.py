"""Seed 002 Table 4 (the detector baselines): rows, the paper's figures and the Markdown table; scripts/table4_baselines.py and vloc-report call it.

See the script's docstring for the commands that produce the runs.
"""

from __future__ import annotations

from vloc_train.run import tables

ROWS = [
    ("yolov3_tiny", "YOLOv3-tiny"),
    ("yolov5n_markers", "YOLOv5n"),
    ("yolov6n", "YOLOv6n"),
    ("yolov7_tiny", "YOLOv7-tiny"),
    ("yolov8n", "YOLOv8n"),
    ("lightv8n", "Lightv8n"),
]
# Official sizes at nc = 80, 640 x 640 (REFERENCE.md; Lightv8n from the paper's -72 % / -41 % on YOLOv8n).
PAPER = {
    "yolov3_tiny": "8.85M, 13.2 GFLOPs",
    "yolov5n_markers": "1.87M, 4.5 GFLOPs",
    "yolov6n": "4.7M, 11.4 GFLOPs",
    "yolov7_tiny": "6.2M, 13.8 GFLOPs",
    "yolov8n": "3.2M, 8.7 GFLOPs",
    "lightv8n": "-72 % params, -41 % FLOPs vs YOLOv8n, 1.9 MB; best on every metric, 186 FPS (V100), "
    "+66 FPS over the fastest baseline, -53 % params vs the smallest, 2 MB under the smallest",
}
NOT_TRAINED = "not trained"


def build_table(metrics: dict[str, dict], bench: dict[str, dict], stage: str) -> tuple[str, list[dict]]:
    header = (
        "| model | P | R | mAP50 | mAP50-95 | seeds (n) | Params (M) | Params fused (M) | GFLOPs | Size fp32 (MB) | ORT infer (ms) "
        "| FPS (ORT CPU) | paper / official (nc 80) |\n|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|\n"
    )
    lines, records = [], []
    for name, label in ROWS:
        run = metrics.get(name)
        cost = bench.get(name, {})
        ort = cost.get("onnxruntime") or {}
        record = {
            "model": label,
            "experiment": name,
            **{
                key: (run or {}).get(f"{stage}/{key}") for key in ("precision", "recall", "map50", "map50_95")
            },
            "params": cost.get("params", (run or {}).get("params")),
            "params_fused": cost.get("params_fused"),
            "gflops": cost.get("gflops", (run or {}).get("gflops")),
            "size_mb": cost.get("size_mb"),
            "infer_ms": ort.get("latency_ms_infer"),
            "fps": ort.get("fps"),
            "trained": run is not None,
            "run": (run or {}).get("_file"),
            "runs": (run or {}).get("_files", []),
            "seeds": (run or {}).get("_seeds", []),
            **{
                f"{key}_std": getattr(((run or {}).get("_spread") or {}).get(f"{stage}/{key}"), "std", None)
                for key in ("precision", "recall", "map50", "map50_95")
            },
        }
        records.append(record)

        def cell(key: str, digits: int = 3, scale: float = 1.0, record: dict = record, run: dict | None = run) -> str:
            value = record[key]
            if key in ("precision", "recall", "map50", "map50_95"):
                return tables.stat_text(run, f"{stage}/{key}") if record["trained"] else NOT_TRAINED
            return f"{value / scale:.{digits}f}" if isinstance(value, int | float) else "-"

        lines.append(
            f"| {label} | {cell('precision')} | {cell('recall')} | {cell('map50')} | {cell('map50_95')} | {tables.seeds_text(run)} | "
            f"{cell('params', 2, 1e6)} | {cell('params_fused', 2, 1e6)} | {cell('gflops', 2)} | {cell('size_mb', 1)} | "
            f"{cell('infer_ms', 1)} | {cell('fps', 1)} | {PAPER[name]} |"
        )
    return header + "\n".join(lines) + "\n", records


def table_text(metrics: dict[str, dict], bench: dict[str, dict], stage: str) -> tuple[str, list[dict]]:
    """The whole page of the script: heading, table, the note on the columns and the spread notes; with the records."""
    table, records = build_table(metrics, bench, stage)
    note = (
        f"\n{stage} split, nc = 13 (markers). Params unfused (RepVGG branches and BatchNorm separate), fused as deployed; "
        "GFLOPs of the fused network at the bench size; FPS = 1000 / (pre + infer + post) with onnxruntime on CPU. "
        "Metrics: mean ± sample std over the seeds (n in 'seeds'). "
        "Paper column: official sizes at nc = 80 and seed 002's statements (V100 GPU, UAVLD).\n"
    )
    for key in ("map50", "map50_95"):
        note += tables.notes_block(tables.spread_notes(metrics, ROWS, f"{stage}/{key}", scale=100, unit=" pts"), f"{stage}/{key}")
    return "# Table 4 (seed 002 detector comparison), reproduced\n\n" + table + note, records
