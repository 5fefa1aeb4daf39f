#!/usr/bin/env python
"""Write the synthetic world's marker patterns as JSON for ``vloc-runtime pnp --patterns``.

Example::

    python scripts/export_marker_patterns.py --out datasets/markers_small/marker_patterns.json

With the printed data bits of each marker the runtime reads which corner is which from
the image, so one marker is enough for a pose (without them a lone square fits 4 ways).
Row 0 of each grid is the marker's top edge (from its first to its second corner, the
documented corner order); 1 = white. ``vloc-runtime pnp`` picks the file up by itself when
it sits next to markers.csv. ``vloc-data generate markers`` and ``scripts/render_marker_flight.py``
already write it there; this script is for datasets made otherwise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--out", type=Path, required=True, help="JSON file to write (e.g. next to markers.csv)"
    )
    args = parser.parse_args(argv)
    from vloc_train.data.synth.markers import write_marker_patterns

    print(write_marker_patterns(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
