"""Seed 003's Table II (segmentation heads on YOLOv5s) as Markdown, the paper's figures beside ours.

Reads the ``metrics.json`` of each row's runs under ``outputs/segment/<experiment>/`` (or the
folders given): a row that ran with several seeds shows mean ± std over them and n (the newest
run of each seed counts), and the notes under the table name the rows whose mIoU difference is
within that spread. Run the rows first (CPU variants shown; drop ``_cpu`` for the paper-scale configs)::

    for row in yolov5s_psp yolov5s_deeplabv3p yolov5s_bisenetv2 yolov5s yolov5n; do
        vloc-train experiment=${row}_cpu
    done
    vloc-train experiment=yolov5s_psp_camvid_cpu        # the real-data (CamVid) figure
    python scripts/table2_segmentation.py --suffix _cpu [--out table2.md]

or as one sweep, then point the script at the sweep's folder(s)::

    vloc-train -m experiment=yolov5s_psp_cpu,yolov5s_deeplabv3p_cpu,yolov5s_bisenetv2_cpu,yolov5s_cpu,yolov5n_cpu,yolov5s_psp_camvid_cpu seed=1,2,3
    python scripts/table2_segmentation.py --suffix _cpu multirun/<date>/<time> [more folders or metrics.json files]

The paper trained on COCO and evaluated on KITTI; our rows train and test on the synthetic
aerial set (and CamVid), so only the ordering of the heads is comparable, not the values.
"""

from __future__ import annotations

import argparse
import sys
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


def build_table(outputs: Path, suffix: str, include_camvid: bool = True, runs: list[Path] | None = None) -> str:
    lines = [
        "| row | segmentation head | paper mIoU (%) | our test mIoU (%) | pixel acc (%) | mAP50 (%) | mAP50-95 (%) | seeds (n) | params (M) | GFLOPs | note | run |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = ROWS + ([CAMVID_ROW] if include_camvid else [])
    # Rows are exact experiment names: with --suffix _cpu a paper-scale run never stands in for a CPU row.
    sources = runs or [path for path in [outputs / "segment"] if path.is_dir()]
    row_names = [(experiment + suffix, head) for experiment, head, _, _ in rows]
    found = tables.seed_summaries(sources, row_names, "table2_segmentation", merge_suffix="")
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
    notes = tables.spread_notes(found, row_names, "test/miou", scale=100, unit=" pts")
    return "\n".join(lines) + "\n" + tables.notes_block(notes, "test/miou")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, nargs="*", help="sweep folders or metrics.json files (default: the newest run of each row under --outputs)")
    parser.add_argument("--outputs", type=Path, default=Path("outputs"), help="the runs' root (default: outputs)")
    parser.add_argument("--suffix", default="", help="experiment-name suffix, e.g. _cpu for the CPU-sized rows")
    parser.add_argument("--no-camvid", action="store_true", help="leave out the CamVid row")
    parser.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    args = parser.parse_args(argv)
    missing = [str(run) for run in args.runs if not run.exists()]
    if missing:
        parser.error(f"no such file or folder: {', '.join(missing)}")
    table = build_table(args.outputs, args.suffix, not args.no_camvid, args.runs)
    print(table, end="")
    if args.out is not None:
        from vloc_runtime.formats import atomic_write_text

        atomic_write_text(args.out, table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
