"""Camera calibration on OpenCV's real chessboard and ChArUco sets, against OpenCV's reference intrinsics."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime import cli
from vloc_runtime.calibration import (
    BoardDetector,
    BoardSpec,
    CalibrationError,
    calibrate,
    calibrate_from_detections,
    chessboard_object_points,
    parse_board_size,
    reprojection_errors,
)
from vloc_runtime.formats import read_camera_yaml
from vloc_runtime.images import list_images


def shared_data() -> Path:
    root = os.environ.get("VLOC_SHARED_DATA")
    return Path(root) if root else Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


CHESSBOARD = shared_data() / "calib_chessboard_opencv_stereo_9x6"
CHARUCO = shared_data() / "aruco_charuco_opencv"
needs_chessboard = pytest.mark.skipif(
    not (CHESSBOARD / "images").is_dir(), reason="shared chessboard set absent"
)
needs_charuco = pytest.mark.skipif(not CHARUCO.is_dir(), reason="shared ChArUco set absent")


def _within(value: float, reference: float, tolerance: float) -> bool:
    return abs(value - reference) <= tolerance * abs(reference)


@needs_chessboard
def test_chessboard_left_set_matches_opencv_reference(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    reference = read_camera_yaml(CHESSBOARD / "left_intrinsics_reference_opencv.yml")
    out = tmp_path / "camera.yaml"
    code = cli.main(
        [
            "calibrate", "--pattern", "chessboard", "--board", "9x6", "--square-size", "0.025",
            "--images", str(CHESSBOARD / "images"), "--glob", "left*", "--out", str(out), "--show", str(tmp_path / "show"),
        ]
    )  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    camera = read_camera_yaml(out)
    assert summary["rms_px"] < 0.5
    assert summary["views_used"] == 14 and summary["board_not_found"] == {}
    assert len(summary["per_view_error_px"]) == 14
    for name in ("fx", "fy", "cx", "cy"):
        assert _within(getattr(camera, name), getattr(reference, name), 0.01), (name, getattr(camera, name))
    storage = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert abs(storage.getNode("rms").real() - summary["rms_px"]) < 1e-9
    storage.release()
    previews = sorted((tmp_path / "show").glob("*.png"))
    assert len(previews) == 14 and cv2.imread(str(previews[0])).shape == (480, 1280, 3)


@needs_chessboard
def test_per_view_errors_agree_with_projectpoints() -> None:
    spec = BoardSpec("chessboard", 9, 6, 0.025)
    detector = BoardDetector(spec)
    detections = [detector.detect(p) for p in list_images(CHESSBOARD / "images", "left0[1-6]*")]
    result = calibrate_from_detections(detections)
    recomputed = reprojection_errors(result, detections)
    assert np.allclose(recomputed, list(result.per_view_error.values()), atol=1e-3)
    # The overall RMS pools every corner of every view.
    pooled = np.sqrt(np.mean(np.square(recomputed)))  # equal corner counts per view
    assert abs(pooled - result.rms) < 1e-3


@needs_chessboard
def test_images_without_the_board_are_listed_not_skipped(tmp_path: Path) -> None:
    images = list_images(CHESSBOARD / "images", "left0[1-4]*")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    result = calibrate([*images, blank, broken], BoardSpec("chessboard", 9, 6, 0.025))
    reasons = {path.name: reason for path, reason in result.not_found}
    assert set(reasons) == {"blank.png", "broken.jpg"}
    assert "not found" in reasons["blank.png"] and "readable" in reasons["broken.jpg"]
    assert len(result.used) == 4


def test_too_few_views_names_every_failed_image(tmp_path: Path) -> None:
    for index in range(3):
        cv2.imwrite(str(tmp_path / f"empty{index}.png"), np.zeros((60, 80), np.uint8))
    with pytest.raises(CalibrationError, match=r"found in 0 of 3 images.*empty0\.png.*empty2\.png"):
        calibrate(list_images(tmp_path), BoardSpec("chessboard", 9, 6, 0.025))


def test_bad_board_descriptions_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(CalibrationError, match="COLSxROWS"):
        parse_board_size("9by6")
    with pytest.raises(CalibrationError, match="marker size"):
        BoardSpec("charuco", 5, 7, 0.04, 0.05, "DICT_6X6_250")
    with pytest.raises(CalibrationError, match="not an OpenCV ArUco dictionary"):
        BoardSpec("charuco", 5, 7, 0.04, 0.02, "DICT_NOPE")
    code = cli.main(["calibrate", "--pattern", "chessboard", "--board", "9x6", "--square-size", "0.025",
                     "--images", str(tmp_path), "--out", str(tmp_path / "c.yaml")])  # fmt: skip
    assert code == 2 and "no images" in capsys.readouterr().err


SYNTHETIC_BOARD = (7, 5, 0.03)  # inner corners (columns, rows), square edge in metres
SYNTHETIC_CAMERA = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def synthetic_board_views(directory: Path) -> list[Path]:
    """Five 640x480 views of a chessboard rendered with SYNTHETIC_CAMERA (no shared data needed)."""
    columns, rows, square = SYNTHETIC_BOARD
    board_image = np.full(((rows + 3) * 40, (columns + 3) * 40), 255, np.uint8)
    for r in range(rows + 1):
        for c in range(columns + 1):
            if (r + c) % 2 == 0:
                board_image[(r + 1) * 40 : (r + 2) * 40, (c + 1) * 40 : (c + 2) * 40] = 0
    pixel_to_metre = square / 40.0
    # The inner corner (0, 0) sits at board pixel (80, 80).
    source = np.float32(
        [
            [0, 0],
            [board_image.shape[1], 0],
            [board_image.shape[1], board_image.shape[0]],
            [0, board_image.shape[0]],
        ]
    )
    source_metric = np.column_stack([(source - 80) * pixel_to_metre, np.zeros(4)]).astype(np.float32)
    paths = []
    for index, (rx, ry, tz) in enumerate(
        [(0.3, 0.0, 0.5), (-0.3, 0.2, 0.55), (0.1, -0.35, 0.5), (0.25, 0.3, 0.6), (-0.2, -0.25, 0.45)]
    ):
        rvec = np.array([rx, ry, 0.1 * index])
        tvec = np.array([-0.09, -0.06, tz])
        projected, _ = cv2.projectPoints(source_metric, rvec, tvec, SYNTHETIC_CAMERA, None)
        homography = cv2.getPerspectiveTransform(source, projected.reshape(4, 2).astype(np.float32))
        view = cv2.warpPerspective(board_image, homography, (640, 480), flags=cv2.INTER_AREA, borderValue=255)
        path = directory / f"view{index}.png"
        cv2.imwrite(str(path), view)
        paths.append(path)
    return paths


def test_synthetic_chessboard_recovers_known_intrinsics(tmp_path: Path) -> None:
    """Render a board with a known camera, then calibrate: independent of any shared data."""
    columns, rows, square = SYNTHETIC_BOARD
    paths = synthetic_board_views(tmp_path)
    result = calibrate(paths, BoardSpec("chessboard", columns, rows, square))
    assert result.rms < 0.3
    assert _within(result.camera.fx, 600.0, 0.01) and _within(result.camera.fy, 600.0, 0.01)
    assert abs(result.camera.cx - 320) < 6 and abs(result.camera.cy - 240) < 6
    assert chessboard_object_points(columns, rows, square)[1, 0] == pytest.approx(square)


@needs_charuco
def test_charuco_tutorial_set_matches_file_intrinsics(tmp_path: Path) -> None:
    reference = read_camera_yaml(CHARUCO / "tutorial_camera_charuco.yml")
    spec = BoardSpec("charuco", 5, 7, 0.04, 0.02, "DICT_6X6_250")
    result = calibrate(list_images(CHARUCO, "img_0*"), spec)
    assert len(result.used) == 4 and result.rms < 0.5
    # Four views only: the reference file and OpenCV's own re-run differ by ~1.6% in focal length.
    for name in ("fx", "fy"):
        assert _within(getattr(result.camera, name), getattr(reference, name), 0.025)
    for name in ("cx", "cy"):
        assert _within(getattr(result.camera, name), getattr(reference, name), 0.01)


def test_mixed_image_sizes_name_each_size_and_its_files(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    paths = synthetic_board_views(tmp_path)
    for path in paths[3:]:  # two views from another camera mode: the board is still found in them
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (800, 600), interpolation=cv2.INTER_CUBIC))
    columns, rows, square = SYNTHETIC_BOARD
    code = cli.main(["calibrate", "--pattern", "chessboard", "--board", f"{columns}x{rows}", "--square-size", str(square),
                     "--images", str(tmp_path), "--out", str(tmp_path / "c.yaml")])  # fmt: skip
    errors = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(errors) == 1, errors
    line = errors[0]
    assert "640x480" in line and "800x600" in line, line
    # Each size is followed by the files that have it (and by no others).
    parts = re.split(r"\b(\d+x\d+)\b", line)
    after = {size: text for size, text in zip(parts[1::2], parts[2::2])}
    assert all(f"view{i}.png" in after["640x480"] for i in range(3)), line
    assert all(f"view{i}.png" not in after["640x480"] for i in (3, 4)), line
    assert all(f"view{i}.png" in after["800x600"] for i in (3, 4)), line
    assert all(f"view{i}.png" not in after["800x600"] for i in range(3)), line
    assert not (tmp_path / "c.yaml").exists()
