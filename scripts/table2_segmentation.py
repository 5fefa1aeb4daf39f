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

from vloc_train.report.table2_segmentation import CAMVID_ROW, ROWS, STANDALONE, build_table, render_table  # noqa: F401  (the table lives in the library)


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
