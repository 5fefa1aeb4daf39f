#!/usr/bin/env python
"""Write the synthetic world's marker patterns as JSON for ``vloc-runtime pnp --patterns``.

Example::

    python scripts/export_marker_patterns.py --out datasets/markers_small/marker_patterns.json

With the printed data bits of each marker the runtime reads which corner is which from
the image, so one marker is enough for a pose (without them a lone square fits 4 ways).
Row 0 of each grid is the marker's top edge (from its first to its second corner, the
documented corner order); 1 = white. ``vloc-runtime pnp`` picks the file up by itself when
it sits next to markers.csv.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vloc_runtime.formats import atomic_write_text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="JSON file to write (e.g. next to markers.csv)"
    )
    args = parser.parse_args(argv)
    from vloc_train.data.synth.markers import CODEBOOK

    patterns = {str(marker_id): bits.astype(int).tolist() for marker_id, bits in enumerate(CODEBOOK)}
    document = {
        "description": "vloc synthetic world marker data bits; row 0 = top edge (corner 1 -> corner 2); 1 = white",
        "border_cells": 1,
        "patterns": patterns,
    }
    atomic_write_text(args.out, json.dumps(document, indent=1) + "\n")
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
