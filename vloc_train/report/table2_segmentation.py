"""Seed 003 Table II (segmentation heads on YOLOv5s): rows, the paper's figures and the Markdown table; scripts/table2_segmentation.py and vloc-report call it.

See the script's docstring for the commands that produce the runs.
"""

from __future__ import annotations

from pathlib import Path

from vloc_train.run import tables

# (experiment, head, paper mIoU %, paper note)
ROWS = [
    ("yolov5s_deeplabv3p", "DeepLabV3+", 68.3, ""),
    ("yolov5s_bisenetv2", "BiSeNetV2", 69.4, ""),
    ("yolov5s_psp", "PSPNet", 73.5, "best in the paper"),
    ("yolov5s", "- (detection only)", None, "Table I: 55.4 mAP50, 140 FPS, 28.99 MB"),
    ("yolov5n", "- (detection only)", None, "seed 002 Table 4 baseline (1.87M params, 4.5 GFLOPs)"),
]
CAMVID_ROW = ("yolov5s_psp_camvid", "PSPNet (CamVid, seg only)", None, "real data: 101 CamVid val images, split 50 train / 20 val / 31 test")
STANDALONE = "Standalone ResNet-101 rows of the paper: DeepLabV3+ 59.7, PSPNet 68.6, BiSeNetV2 68.4 mIoU."


def _pct(metrics: dict, key: str) -> str:
    return tables.stat_text(metrics, key, digits=1, scale=100)


def row_names(suffix: str, include_camvid: bool = True) -> list[tuple[str, str]]:
    """(experiment name, head) of each row: exact names, so with suffix ``_cpu`` a paper-scale run never stands in for a CPU row."""
    rows = ROWS + ([CAMVID_ROW] if include_camvid else [])
    return [(experiment + suffix, head) for experiment, head, _, _ in rows]


def build_table(outputs: Path, suffix: str, include_camvid: bool = True, runs: list[Path] | None = None) -> str:
    """The table from the runs under ``runs`` (default: ``outputs/segment``)."""
    sources = runs or [path for path in [outputs / "segment"] if path.is_dir()]
    found = tables.seed_summaries(sources, row_names(suffix, include_camvid), "table2_segmentation", merge_suffix="", paper_tag="seed003")
    return render_table(found, outputs, suffix, include_camvid)


def render_table(found: dict[str, dict], outputs: Path, suffix: str, include_camvid: bool = True) -> str:
    """The table from rows already pooled (``tables.seed_summaries`` over ``row_names``); run folders shown relative to ``outputs.parent``."""
    lines = [
        "| row | segmentation head | paper mIoU (%) | our test mIoU (%) | pixel acc (%) | mAP50 (%) | mAP50-95 (%) | seeds (n) | params (M) | GFLOPs | note | run |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = ROWS + ([CAMVID_ROW] if include_camvid else [])
    for experiment, head, paper, note in rows:
        name = experiment + suffix
        metrics = found.get(name)
        if metrics is None:
            lines.append(f"| {name} | {head} | {paper if paper is not None else '-'} | not run | | | | 0 | | | {note} | |")
            continue
        params, gflops = metrics.get("params"), metrics.get("gflops")
        params_text = f"{params / 1e6:.2f}" if params is not None else "-"
        gflops_text = f"{gflops:.2f}" if gflops is not None else "-"
        folders = [Path(file).parent for file in metrics.get("_files", [metrics["_file"]])]
        where = ", ".join(str(run.relative_to(outputs.parent) if run.is_relative_to(outputs.parent) else run) for run in folders)
        lines.append(
            f"| {name} | {head} | {paper if paper is not None else '-'} | {_pct(metrics, 'test/miou')} | "
            f"{_pct(metrics, 'test/pixel_acc')} | {_pct(metrics, 'test/map50')} | {_pct(metrics, 'test/map50_95')} | "
            f"{tables.seeds_text(metrics)} | {params_text} | {gflops_text} | {note} | {where} |"
        )
    lines.append("")
    lines.append(STANDALONE + " Paper: trained on COCO, tested on KITTI; ours: synthetic aerial set (and CamVid). "
                 "Ours: mean ± sample std over the seeds (n in 'seeds').")
    notes = tables.spread_notes(found, row_names(suffix, include_camvid), "test/miou", scale=100, unit=" pts")
    return "\n".join(lines) + "\n" + tables.notes_block(notes, "test/miou")
