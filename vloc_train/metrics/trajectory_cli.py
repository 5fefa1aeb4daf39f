"""``vloc-metrics trajectory``: an estimated trajectory against a reference, as JSON.

Example::

    vloc-metrics trajectory --est outputs/pnp/trajectory.tum --ref datasets/markers/poses/test.txt --align none

Both files are TUM (``timestamp tx ty tz qx qy qz qw``) or KITTI (12 numbers a line; the
line index is the timestamp), both of the same format. Poses are matched by timestamp.
Reports ``ate_rmse_m`` (after Umeyama SE(3) or Sim(3) alignment, or none), ``rpe_trans_m`` /
``rpe_rot_deg`` over ``--delta`` frames, the paper's drift (the estimate moved so its first
matched pose is the reference's, nothing else fitted): ``avg_drift_m`` / ``avg_drift_cm``
(mean camera-centre error over the matched frames), ``final_drift_cm`` (at the last one),
``path_length_m`` (reference arc length), ``drift_per_100m`` (final drift / path length x 100)
and ``avg_drift_per_100m``, the per-axis mean absolute errors ``err_x_cm``, ``err_y_cm``,
``err_z_cm``, ``err_3d_cm`` (unaligned) and the share of reference frames the estimate covers.
Definitions: ``vloc_runtime.trajectory_metrics``.

Refused (exit 2, one line naming both files): a TUM file against a KITTI file, and an
estimate of which fewer than ``--min-matched`` of its poses (default 0.5), or fewer than 3,
find a reference timestamp within ``--max-time-diff``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vloc_runtime.errors import InputError
from vloc_runtime.formats import read_trajectory, trajectory_format
from vloc_runtime.trajectory_metrics import ALIGNMENTS, DEFAULT_MIN_MATCHED, json_safe, trajectory_metrics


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
    parser.add_argument(
        "--min-matched",
        type=float,
        default=DEFAULT_MIN_MATCHED,
        help=f"refuse unless this share of the estimate's poses (and at least 3) match a reference time (default {DEFAULT_MIN_MATCHED})",
    )


def run(args: argparse.Namespace) -> dict:
    if args.delta < 1:
        raise ValueError(f"--delta {args.delta}: expected a positive number of frames")
    if not 0.0 <= args.min_matched <= 1.0:
        raise InputError(f"--min-matched {args.min_matched}: expected a share of the estimate's poses in [0, 1]")
    est_format, ref_format = trajectory_format(args.est), trajectory_format(args.ref)
    if est_format != ref_format:
        # KITTI has no timestamps (line indices stand in): matching it against TUM times is meaningless.
        raise InputError(
            f"--est {args.est} is {est_format.upper()} but --ref {args.ref} is {ref_format.upper()}; "
            "convert one so both are TUM or both KITTI"
        )
    estimate = read_trajectory(args.est)
    reference = read_trajectory(args.ref)
    result = trajectory_metrics(
        estimate,
        reference,
        args.align,
        args.delta,
        args.max_time_diff,
        args.min_matched,
        names=(f"--est {args.est}", f"--ref {args.ref}"),
    )
    # Undefined values (RPE of a single pose, ATE of < 3 poses) are JSON null, not NaN.
    return json_safe({"est": str(args.est), "ref": str(args.ref), **result})
