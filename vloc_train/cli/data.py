"""``vloc-data``: make the synthetic world's datasets; check, convert, summarise and preview any dataset."""

from __future__ import annotations

import sys

from vloc_runtime.subcommands import dispatch

COMMANDS: dict[str, tuple[str, str]] = {
    "generate": ("vloc_train.data.synth.generate_cli", "render a synthetic dataset preset (pairs, markers, segmentation, flight, objects)"),
    "validate": ("vloc_train.data.validate_cli", "check a dataset (YOLO, VOC, COCO, pairs CSV, masks); reports every problem"),
    "convert": ("vloc_train.data.convert_cli", "convert between YOLO, VOC and COCO, and import the real sets"),
    "stats": ("vloc_train.data.stats_cli", "class counts, box sizes and pair balance of a dataset"),
    "show": ("vloc_train.data.show_cli", "contact-sheet PNG of samples with their labels drawn"),
}


def main(argv: list[str] | None = None) -> int:
    return dispatch("vloc-data", __doc__.split(": ", 1)[1].strip(), COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
