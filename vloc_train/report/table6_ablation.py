"""Seed 002 Table 6 (the Lightv8n ablation): rows, the paper's statements and the Markdown table; scripts/table6_ablation.py and vloc-report call it.

See the script's docstring for the commands that produce the runs.
"""

from __future__ import annotations

from vloc_train.run.tables import notes_block, seeds_text, spread_notes, stat_text

ROWS = [("yolov8n", "YOLOv8n"), ("wiou_v8n", "WIoU-v8n"), ("gdetect_v8n", "GDetect"), ("trim_v8n", "TrimYOLOv8n"), ("lightv8n", "Lightv8n")]
# What seed 002 states about each row against YOLOv8n (Table 6 text, Table 5 for the trim structure, conclusion).
PAPER = {
    "yolov8n": "baseline",
    "wiou_v8n": "P -0.1, mAP50 -0.1, mAP50-95 +0.9 points; cost unchanged",
    "gdetect_v8n": "P slightly lower; params, FLOPs, size down; FPS up (head = 3.64 of ~8.9 GFLOPs)",
    "trim_v8n": "P -0.3; params -63%, FLOPs -19%, size -62% (Table 5, 2 heads)",
    "lightv8n": "P, R, mAP50, mAP50-95 up; params -72%, FLOPs -41%, size -70% (1.9 MB); 186 FPS (V100)",
}


def percent(value: float | None, reference: float | None) -> str:
    if value is None or not reference:
        return ""
    return f"{100.0 * (value - reference) / reference:+.0f}%"


def build_table(metrics: dict[str, dict], bench: dict[str, dict], stage: str) -> tuple[str, list[dict]]:
    header = ("| model | P | R | mAP50 | mAP50-95 | seeds (n) | Params (M) | GFLOPs | FPS (ORT CPU) | Size (MB) | ours vs YOLOv8n | paper vs YOLOv8n |\n"
              "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---|---|\n")
    base = metrics.get("yolov8n", {})
    base_bench = bench.get("yolov8n", {})
    lines, records = [], []
    for name, label in ROWS:
        run = metrics.get(name, {})
        cost = bench.get(name, {})
        record = {
            "model": label, "experiment": name,
            **{key: run.get(f"{stage}/{key}") for key in ("precision", "recall", "map50", "map50_95")},
            "params": run.get("params", cost.get("params")), "gflops": cost.get("gflops", run.get("gflops")),
            "fps": (cost.get("onnxruntime") or {}).get("fps"), "size_mb": cost.get("size_mb"),
            "infer_ms": (cost.get("onnxruntime") or {}).get("latency_ms_infer"), "run": run.get("_file"),
            "runs": run.get("_files", []), "seeds": run.get("_seeds", []),
            **{f"{key}_std": getattr((run.get("_spread") or {}).get(f"{stage}/{key}"), "std", None) for key in ("precision", "recall", "map50", "map50_95")},
        }  # fmt: skip
        records.append(record)

        def cell(key: str, digits: int = 3, scale: float = 1.0, record: dict = record) -> str:
            value = record[key]
            return f"{value / scale:.{digits}f}" if isinstance(value, int | float) else "-"

        changes = []
        if name != "yolov8n":
            for key, short in (("params", "params"), ("gflops", "FLOPs"), ("size_mb", "size")):
                reference = base.get("params") if key == "params" else base_bench.get(key)
                if key == "gflops" and reference is None:
                    reference = base.get("gflops")
                change = percent(record[key], reference)
                if change:
                    changes.append(f"{short} {change}")
            if record["infer_ms"] and base_bench.get("onnxruntime"):
                changes.append(f"ORT latency x{record['infer_ms'] / base_bench['onnxruntime']['latency_ms_infer']:.2f}")
            for key, short in (("map50", "mAP50"), ("map50_95", "mAP50-95")):
                if isinstance(record[key], float) and isinstance(base.get(f"{stage}/{key}"), float):
                    changes.append(f"{short} {100 * (record[key] - base[f'{stage}/{key}']):+.1f} pts")
        lines.append(
            f"| {label} | {stat_text(run, f'{stage}/precision')} | {stat_text(run, f'{stage}/recall')} | {stat_text(run, f'{stage}/map50')} | "
            f"{stat_text(run, f'{stage}/map50_95')} | {seeds_text(run)} | {cell('params', 3, 1e6)} | "
            f"{cell('gflops', 2)} | {cell('fps', 1)} | {cell('size_mb', 2)} | {', '.join(changes) or ('baseline' if name == 'yolov8n' else '-')} | {PAPER[name]} |"
        )
    return header + "\n".join(lines) + "\n", records


def table_text(metrics: dict[str, dict], bench: dict[str, dict], stage: str) -> tuple[str, list[dict]]:
    """The whole page of the script: heading, table, the note on the columns and the spread notes; with the records."""
    table, records = build_table(metrics, bench, stage)
    note = (f"\n{stage} split. Params unfused; GFLOPs fused at the bench size (else the training size); FPS = 1000 / (pre + infer + post) "
            "with onnxruntime on CPU. Metrics: mean ± sample std over the seeds (n in 'seeds'); ours vs YOLOv8n compares the means. "
            "Paper column: seed 002's statements (V100 GPU, UAVLD).\n")
    for key in ("map50", "map50_95"):
        note += notes_block(spread_notes(metrics, ROWS, f"{stage}/{key}", scale=100, unit=" pts"), f"{stage}/{key}")
    return "# Table 6 (seed 002 ablation), reproduced\n\n" + table + note, records
