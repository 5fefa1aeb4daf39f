"""``vloc-runtime calibrate``: intrinsics and distortion from chessboard or ChArUco images.

Examples::

    vloc-runtime calibrate --pattern chessboard --board 9x6 --square-size 0.025 \\
        --images ../shared/data/calib_chessboard_opencv_stereo_9x6/images --glob 'left*' --out camera.yaml
    vloc-runtime calibrate --pattern charuco --board 5x7 --square-size 0.04 --marker-size 0.02 \\
        --dictionary DICT_6X6_250 --images calib/ --out camera.yaml --show previews/

The camera file is OpenCV FileStorage YAML (camera_matrix, distortion_coefficients,
image_width, image_height, rms), readable by ``cv2.FileStorage`` and by
``vloc_runtime.formats.read_camera_yaml``. A JSON summary (RMS, intrinsics, per-view
error, images where the board was not found) is printed on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2

from vloc_runtime.calibration import (
    PATTERNS,
    BoardSpec,
    CalibrationError,
    ViewDetection,
    calibrate,
    calibration_flags,
    parse_board_size,
    undistort_preview,
)
from vloc_runtime.formats import atomic_write_bytes, write_camera_yaml
from vloc_runtime.images import list_images
from vloc_runtime.subcommands import CommandError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__.split("\n\n", 1)[1]
    parser.add_argument("--pattern", choices=PATTERNS, required=True, help="calibration target type")
    parser.add_argument(
        "--board",
        required=True,
        metavar="COLSxROWS",
        help="chessboard: INNER corners (9x6 for the classic 10x7-square board); charuco: squares (5x7)",
    )
    parser.add_argument("--square-size", type=float, required=True, metavar="M", help="square edge in metres")
    parser.add_argument("--marker-size", type=float, metavar="M", help="charuco: ArUco marker edge in metres")
    parser.add_argument(
        "--dictionary", metavar="NAME", help="charuco: OpenCV ArUco dictionary, e.g. DICT_6X6_250"
    )
    parser.add_argument(
        "--images", type=Path, required=True, metavar="DIR", help="folder of calibration images"
    )
    parser.add_argument("--glob", default="*", help="file-name pattern inside --images (default: all images)")
    parser.add_argument("--out", type=Path, required=True, metavar="camera.yaml", help="camera file to write")
    parser.add_argument(
        "--show", type=Path, metavar="DIR", help="write side-by-side original | undistorted previews here"
    )
    parser.add_argument("--fix-aspect-ratio", action="store_true", help="estimate one focal length (fx = fy)")
    parser.add_argument(
        "--zero-tangent", action="store_true", help="assume no tangential distortion (p1 = p2 = 0)"
    )
    parser.add_argument(
        "--rational", action="store_true", help="8-coefficient rational distortion model (wide lenses)"
    )
    parser.add_argument(
        "--min-views", type=int, default=3, help="refuse to calibrate from fewer views (default 3)"
    )


def run(args: argparse.Namespace) -> dict:
    try:
        columns, rows = parse_board_size(args.board)
        spec = BoardSpec(args.pattern, columns, rows, args.square_size, args.marker_size, args.dictionary)
        images = list_images(args.images, args.glob, error=CalibrationError)
        flags = calibration_flags(args.fix_aspect_ratio, args.zero_tangent, args.rational)

        def report(detection: ViewDetection) -> None:
            if not detection.found:
                print(f"board not found: {detection.path} ({detection.reason})", file=sys.stderr)

        result = calibrate(images, spec, flags=flags, min_views=args.min_views, on_image=report)
    except CalibrationError as error:
        raise CommandError(str(error)) from None

    write_camera_yaml(
        args.out, result.camera, rms=result.rms, views_used=len(result.used), pattern=args.pattern
    )
    for path, error in result.per_view_error.items():
        print(f"view {Path(path).name}: reprojection RMS {error:.3f} px", file=sys.stderr)
    print(
        f"calibrated from {len(result.used)}/{len(images)} images: RMS {result.rms:.3f} px, "
        f"fx {result.camera.fx:.2f} fy {result.camera.fy:.2f} cx {result.camera.cx:.2f} cy {result.camera.cy:.2f} -> {args.out}",
        file=sys.stderr,
    )
    if args.show is not None:
        for path in result.used:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            ok, encoded = cv2.imencode(".png", undistort_preview(image, result.camera))
            if ok:
                atomic_write_bytes(Path(args.show) / f"{path.stem}_undistorted.png", encoded.tobytes())
    summary = result.summary()
    summary["camera_file"] = str(args.out)
    print(json.dumps(summary, indent=2))
    return 0
