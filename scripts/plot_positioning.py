#!/usr/bin/env python
"""Estimated against true camera X, Y and Z along a flight (like seed 002, Fig. 7), as PNG.

Example::

    python scripts/plot_positioning.py --ref datasets/markers/poses/test.txt \\
        --est YOLOv8nPnP=outputs/pnp/yolov8n/trajectory.tum --est Lightv8nPnP=outputs/pnp/lightv8n/trajectory.tum \\
        --out outputs/pnp/positions.png

Trajectories are TUM or KITTI; estimates are matched to the reference by timestamp (frame
index for the vloc datasets), so frames that were not localised leave gaps. The true
positions are the black line, as in the paper.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from vloc_runtime.formats import Trajectory, read_trajectory
from vloc_runtime.trajectory_metrics import associate

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple")


def plot_positions(
    reference: Trajectory, estimates: dict[str, Trajectory], out: Path, title: str = ""
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    frames = np.arange(len(reference))
    for axis_index, (axis, name) in enumerate(zip(axes, "XYZ")):
        axis.plot(frames, reference.positions[:, axis_index], color="black", linewidth=1.6, label="true")
        for (label, estimate), colour in zip(estimates.items(), COLOURS):
            est_index, ref_index = associate(estimate, reference, 0.01)
            series = np.full(len(reference), np.nan)
            series[ref_index] = estimate.positions[est_index, axis_index]
            axis.plot(frames, series, color=colour, linewidth=1.0, marker=".", markersize=3, label=label)
        axis.set_ylabel(f"{name} (m)")
        axis.grid(alpha=0.3)
    axes[0].legend(loc="upper right", ncol=len(estimates) + 1, fontsize=8)
    axes[-1].set_xlabel("frame")
    figure.suptitle(title or "camera position: estimated vs true")
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    temporary = out.with_name(f".{out.stem}.tmp.png")
    figure.savefig(temporary, dpi=120)
    plt.close(figure)
    temporary.replace(out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--ref", type=Path, required=True, help="true trajectory (TUM or KITTI)")
    parser.add_argument(
        "--est", action="append", required=True, metavar="NAME=PATH", help="estimated trajectory, repeatable"
    )
    parser.add_argument("--out", type=Path, required=True, help="PNG to write")
    parser.add_argument("--title", default="")
    args = parser.parse_args(argv)
    estimates = {}
    for item in args.est:
        name, separator, path = item.partition("=")
        if not separator:
            name, path = Path(item).parent.name or "estimate", item
        estimates[name] = read_trajectory(path)
    out = plot_positions(read_trajectory(args.ref), estimates, args.out, args.title)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
