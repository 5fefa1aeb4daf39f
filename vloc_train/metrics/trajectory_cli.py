"""``vloc-metrics trajectory``: an estimated trajectory against a reference, as JSON.

Example::

    vloc-metrics trajectory --est outputs/pnp/trajectory.tum --ref datasets/markers/poses/test.txt --align none

Both files are TUM (``timestamp tx ty tz qx qy qz qw``) or KITTI (12 numbers a line; the
line index is the timestamp). Poses are matched by timestamp. Reports ``ate_rmse_m``
(after Umeyama SE(3) or Sim(3) alignment, or none), ``rpe_trans_m`` / ``rpe_rot_deg`` over
``--delta`` frames, ``avg_drift_m``, the per-axis mean absolute errors ``err_x_cm``,
``err_y_cm``, ``err_z_cm``, ``err_3d_cm`` (unaligned) and the share of reference frames
the estimate covers. Definitions: ``vloc_runtime.trajectory_metrics``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vloc_runtime.formats import read_trajectory
from vloc_runtime.trajectory_metrics import ALIGNMENTS, json_safe, trajectory_metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__.split("\n\n", 1)[1]
    parser.add_argument("--est", type=Path, required=True, help="estimated trajectory (TUM or KITTI)")
    parser.add_argument("--ref", type=Path, required=True, help="reference (true) trajectory (TUM or KITTI)")
    parser.add_argument(
        "--align", choices=ALIGNMENTS, default="se3", help="alignment before ATE (default se3)"
    )
    parser.add_argument("--delta", type=int, default=1, help="RPE step in frames (default 1)")
    parser.add_argument(
        "--max-time-diff",
        type=float,
        default=0.01,
        help="timestamp matching tolerance in seconds (default 0.01)",
    )


def run(args: argparse.Namespace) -> dict:
    if args.delta < 1:
        raise ValueError(f"--delta {args.delta}: expected a positive number of frames")
    estimate = read_trajectory(args.est)
    reference = read_trajectory(args.ref)
    result = trajectory_metrics(estimate, reference, args.align, args.delta, args.max_time_diff)
    # Undefined values (RPE of a single pose, ATE of < 3 poses) are JSON null, not NaN.
    return json_safe({"est": str(args.est), "ref": str(args.ref), **result})
