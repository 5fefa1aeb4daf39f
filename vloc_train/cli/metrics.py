"""``vloc-metrics``: score prediction files from any source against ground truth; JSON on stdout.

Each kind lives beside its metric code as ``vloc_train.metrics.<kind>_cli`` with
``add_arguments(parser)`` and ``run(args) -> dict``.
"""

from __future__ import annotations

import json
import sys

from vloc_runtime.subcommands import dispatch

KINDS: dict[str, tuple[str, str]] = {
    "pairs": ("vloc_train.metrics.pairs_cli", "place-recognition pairs: CSV of image_a,image_b,label,distance"),
    "detection": ("vloc_train.metrics.detection_cli", "COCO-format detections against COCO ground truth"),
    "segmentation": ("vloc_train.metrics.segmentation_cli", "class-id PNG masks against ground-truth masks"),
    "trajectory": ("vloc_train.metrics.trajectory_cli", "estimated against true trajectory (TUM or KITTI): ATE, RPE, drift"),
}


def _print_json(result: dict) -> int:
    print(json.dumps(result, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    return dispatch("vloc-metrics", "Score prediction files from any source against ground truth.", KINDS, argv, _print_json, (ValueError,))


if __name__ == "__main__":
    sys.exit(main())
