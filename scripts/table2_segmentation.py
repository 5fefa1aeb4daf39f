"""Seed 003's Table II (segmentation heads on YOLOv5s) as Markdown, the paper's figures beside ours.

Reads the newest ``metrics.json`` of each row's run under ``outputs/segment/<experiment>/``.
Run the rows first (CPU variants shown; drop ``_cpu`` for the paper-scale configs)::

    for row in yolov5s_psp yolov5s_deeplabv3p yolov5s_bisenetv2 yolov5s yolov5n; do
        vloc-train experiment=${row}_cpu
    done
    vloc-train experiment=yolov5s_psp_camvid_cpu        # the real-data (CamVid) figure
    python scripts/table2_segmentation.py --suffix _cpu [--out table2.md]

or as one sweep, then point the script at the sweep's folder(s)::

    vloc-train -m experiment=yolov5s_psp_cpu,yolov5s_deeplabv3p_cpu,yolov5s_bisenetv2_cpu,yolov5s_cpu,yolov5n_cpu,yolov5s_psp_camvid_cpu
    python scripts/table2_segmentation.py --suffix _cpu multirun/<date>/<time> [more folders or metrics.json files]

The paper trained on COCO and evaluated on KITTI; our rows train and test on the synthetic
aerial set (and CamVid), so only the ordering of the heads is comparable, not the values.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vloc_train.run.tables import newest_metrics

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


def _pct(value) -> str:
    return f"{100 * float(value):.1f}" if value is not None else "-"


def build_table(outputs: Path, suffix: str, include_camvid: bool = True, runs: list[Path] | None = None) -> str:
    lines = [
        "| row | segmentation head | paper mIoU (%) | our test mIoU (%) | pixel acc (%) | mAP50 (%) | mAP50-95 (%) | params (M) | GFLOPs | note | run |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = ROWS + ([CAMVID_ROW] if include_camvid else [])
    # Rows are exact experiment names: with --suffix _cpu a paper-scale run never stands in for a CPU row.
    sources = runs or [path for path in [outputs / "segment"] if path.is_dir()]
    found = newest_metrics(sources, [(experiment + suffix, head) for experiment, head, _, _ in rows], "table2_segmentation", merge_suffix="")
    for experiment, head, paper, note in rows:
        name = experiment + suffix
        metrics = found.get(name)
        if metrics is None:
            lines.append(f"| {name} | {head} | {paper if paper is not None else '-'} | not run | | | | | | {note} | |")
            continue
        params, gflops = metrics.get("params"), metrics.get("gflops")
        params_text = f"{params / 1e6:.2f}" if params is not None else "-"
        gflops_text = f"{gflops:.2f}" if gflops is not None else "-"
        run = Path(metrics["_file"]).parent
        where = run.relative_to(outputs.parent) if run.is_relative_to(outputs.parent) else run
        lines.append(
            f"| {name} | {head} | {paper if paper is not None else '-'} | {_pct(metrics.get('test/miou'))} | "
            f"{_pct(metrics.get('test/pixel_acc'))} | {_pct(metrics.get('test/map50'))} | {_pct(metrics.get('test/map50_95'))} | "
            f"{params_text} | {gflops_text} | {note} | {where} |"
        )
    lines.append("")
    lines.append(STANDALONE + " Paper: trained on COCO, tested on KITTI; ours: synthetic aerial set (and CamVid).")
    return "\n".join(lines) + "\n"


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
