"""Visual odometry (vloc_runtime.odometry) and its scale sources (vloc_runtime.altitude).

The synthetic flight here is rendered from the project's world (exact planar ground, known
poses): a 24 m circle at 5 m altitude, a frame every 0.5 m (the seed-000 loop at its CSR),
320 x 240 with the generator's distorted camera.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime.altitude import AltimeterCSV, FixedAltitude
from vloc_runtime.errors import InputError
from vloc_runtime.formats import CameraModel, FormatError, Trajectory
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec
from vloc_runtime.odometry import (
    CSV_COLUMNS,
    RESTARTS_REFERENCE,
    STATUSES,
    OdometryConfig,
    VisualOdometry,
    nadir_pose,
    run_odometry,
    undistort_pixels,
    write_odometry_csv,
)
from vloc_runtime.trajectory_metrics import trajectory_metrics

from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.render import render
from vloc_train.data.synth.trajectories import loop
from vloc_train.data.synth.world import WorldConfig, build_world

ALTITUDE_M = 5.0


def shared_data() -> Path:
    root = os.environ.get("VLOC_SHARED_DATA")
    return Path(root) if root else Path(__file__).resolve().parents[1].parent / "shared" / "data"


EUROC = shared_data() / "euroc_V1_01_first30"


@pytest.fixture(scope="module")
def world():
    return build_world(WorldConfig(seed=0, extent_m=30.0))


@pytest.fixture(scope="module")
def flight(world):
    """(camera, frames, Trajectory) of a 24 m loop, 48 frames 0.5 m apart, nadir at 5 m."""
    camera = default_camera(320, 240)
    truth = loop((15.0, 15.0), length_m=24.0, spacing_m=0.5).trajectory(ALTITUDE_M)
    frames = [render(world, camera, pose).image for pose in truth.matrices()]
    return camera, frames, truth


def run_frames(camera, frames, truth, config=OdometryConfig(), count=None):
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), config, truth.matrices()[0])
    count = len(frames) if count is None else count
    return odometry, [odometry.process(frames[i], truth.timestamps[i]) for i in range(count)]


def rotation_angle_deg(rotation: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))


# -- the whole odometry on a rendered flight -----------------------------------------------------------------


def test_homography_odometry_on_a_synthetic_loop_has_bounded_ate(flight) -> None:
    """Bound: ATE (SE(3)-aligned) <= 5 cm and end error <= 15 cm over 23.5 m.

    Why: every step is measured to ~1-2 cm (per-step translation error is checked below at
    <= 5 cm), the scale comes from the exact altitude and the orientation from a planar
    homography, so the 47 errors add up to a few centimetres: measured here 2.1 cm ATE and
    7.1 cm at the end (OpenCV 5.1), the 640 x 480 flights 0.5-1.9 cm ATE (docs/odometry.md).
    A wrong decomposition or scale gives metres.
    """
    camera, frames, truth = flight
    _, steps = run_frames(camera, frames, truth)
    assert [s.status for s in steps] == ["init"] + ["ok"] * (len(frames) - 1)
    estimate = Trajectory.from_matrices(truth.timestamps, np.stack([s.pose for s in steps]))
    metrics = trajectory_metrics(estimate, truth, align="se3")
    assert metrics["matched"] == len(frames)
    assert metrics["ate_rmse_m"] <= 0.05
    assert np.linalg.norm(estimate.positions[-1] - truth.positions[-1]) <= 0.15
    true_poses = truth.matrices()
    for step in steps[1:]:
        true_relative = np.linalg.inv(true_poses[step.frame - 1]) @ true_poses[step.frame]
        assert np.linalg.norm(step.relative[:3, 3] - true_relative[:3, 3]) <= 0.05
        assert rotation_angle_deg(step.relative[:3, :3].T @ true_relative[:3, :3]) <= 0.5
        np.testing.assert_allclose(step.pose, steps[step.frame - 1].pose @ step.relative, atol=1e-12)
        assert step.tracks >= step.inliers >= OdometryConfig().min_inliers


def test_essential_odometry_on_a_synthetic_loop_stays_on_the_loop(flight) -> None:
    """The essential-matrix path: a planar scene is critical for it, so the bound is looser (ATE <= 30 cm; measured 16 cm)."""
    camera, frames, truth = flight
    _, steps = run_frames(camera, frames, truth, OdometryConfig(method="essential"))
    assert sum(s.status == "ok" for s in steps) >= len(frames) - 3
    estimate = Trajectory.from_matrices(truth.timestamps, np.stack([s.pose for s in steps]))
    assert trajectory_metrics(estimate, truth, align="se3")["ate_rmse_m"] <= 0.30


def test_set_pose_re_anchors_later_motion(flight) -> None:
    camera, frames, truth = flight
    odometry, steps = run_frames(camera, frames, truth, count=4)
    anchor = truth.matrices()[3].copy()
    anchor[:3, 3] += [1.0, -2.0, 0.0]  # a "loop correction" 2.2 m away
    odometry.set_pose(anchor)
    np.testing.assert_allclose(odometry.pose, anchor)
    step = odometry.process(frames[4], truth.timestamps[4])
    assert step.status == "ok"
    np.testing.assert_allclose(step.pose, anchor @ step.relative, atol=1e-12)
    # the same motion was measured as without the re-anchoring
    _, plain = run_frames(camera, frames, truth, count=5)
    np.testing.assert_allclose(step.relative, plain[4].relative, atol=1e-9)
    with pytest.raises(InputError, match="rotation"):
        odometry.set_pose(np.diag([1.0, 1.0, 2.0, 1.0]))


# -- degenerate steps ----------------------------------------------------------------------------------------


def test_a_repeated_frame_is_low_parallax_and_holds_the_pose(flight) -> None:
    camera, frames, truth = flight
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=truth.matrices()[0])
    first = odometry.process(frames[0], 0.0)
    assert first.status == "init" and first.relative is None and first.tracks > 100
    again = odometry.process(frames[0], 1.0)
    assert again.status == "low_parallax"
    assert again.relative is None and again.parallax_px < 0.1
    np.testing.assert_array_equal(again.pose, truth.matrices()[0])
    assert first.reference_frame == again.reference_frame == 0
    # the reference is kept: the next real frame measures the whole motion since frame 0
    moved = odometry.process(frames[1], 2.0)
    assert moved.status == "ok" and moved.reference_frame == 2
    true_relative = np.linalg.inv(truth.matrices()[0]) @ truth.matrices()[1]
    assert np.linalg.norm(moved.relative[:3, 3] - true_relative[:3, 3]) <= 0.05


def test_a_blank_image_gives_few_tracks_and_holds_the_pose(flight) -> None:
    camera, frames, truth = flight
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=truth.matrices()[0])
    odometry.process(frames[0], 0.0)
    blank = np.full_like(frames[0], 127)
    step = odometry.process(blank, 1.0)
    assert step.status == "few_tracks" and step.relative is None
    assert step.tracks < OdometryConfig().min_tracks
    np.testing.assert_array_equal(step.pose, truth.matrices()[0])
    assert odometry.process(blank, 2.0).status == "few_tracks"  # nothing to detect on it either
    # a blank first frame: nothing to track from
    fresh = VisualOdometry(camera, FixedAltitude(ALTITUDE_M))
    assert fresh.process(blank, 0.0).tracks == 0
    assert fresh.process(frames[0], 1.0).status == "few_tracks"


def test_reference_frame_follows_the_statuses(flight) -> None:
    """The frame becomes the reference exactly after the statuses in RESTARTS_REFERENCE; the others keep it."""
    camera, frames, truth = flight
    blank = np.full_like(frames[0], 127)
    sequence = [frames[0], frames[0], frames[1], blank, frames[2], frames[3], frames[3], frames[4]]
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=truth.matrices()[0])
    steps = [odometry.process(image, float(t)) for t, image in enumerate(sequence)]
    assert [s.status for s in steps] == ["init", "low_parallax", "ok", "few_tracks", "few_tracks", "ok",
                                         "low_parallax", "ok"]
    reference = -1
    for step in steps:
        if step.status in RESTARTS_REFERENCE:
            reference = step.frame
        assert step.reference_frame == reference
    assert set(RESTARTS_REFERENCE) | {"low_parallax", "pure_rotation"} == set(STATUSES)


def test_a_sudden_turn_is_recovered_by_feature_matching(world) -> None:
    """A 90-degree turn between two frames (the survey flight's corners): KLT loses every track, ORB finds the motion."""
    camera = default_camera(320, 240)
    before = camera_pose((14.0, 15.0, ALTITUDE_M), yaw_deg=0.0, tilt_deg=90.0)
    after = camera_pose((14.2, 15.1, ALTITUDE_M), yaw_deg=90.0, tilt_deg=90.0)
    images = [render(world, camera, pose).image for pose in (before, after)]
    true_relative = np.linalg.inv(before) @ after
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=before)
    odometry.process(images[0], 0.0)
    step = odometry.process(images[1], 1.0)
    assert step.status == "ok" and step.tracking == "orb"
    # ORB's rough homography only aligns the frames; KLT on the aligned frame gives the sub-pixel tracks
    assert np.linalg.norm(step.relative[:3, 3] - true_relative[:3, 3]) <= 0.01
    assert rotation_angle_deg(step.relative[:3, :3].T @ true_relative[:3, :3]) <= 0.2
    without = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), OdometryConfig(recover_with_features=False), before)
    without.process(images[0], 0.0)
    lost = without.process(images[1], 1.0)
    assert lost.status == "few_tracks" and lost.tracking == "klt"
    np.testing.assert_array_equal(lost.pose, before)


def test_pure_rotation_is_reported_and_not_integrated() -> None:
    """Synthetic tracks of a camera that only turns about its optical axis (no translation)."""
    camera, points_world, pose_a = planar_scene()
    pose_b = pose_a.copy()
    pose_b[:3, :3] = pose_a[:3, :3] @ cv2.Rodrigues(np.array([0.0, 0.0, math.radians(8.0)]))[0]
    reference, current = undistorted_pixels(camera, points_world, pose_a), undistorted_pixels(camera, points_world, pose_b)
    assert np.median(np.linalg.norm(current - reference, axis=1)) > 10  # plenty of image motion
    for method in ("homography", "essential"):
        odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), OdometryConfig(method=method), pose_a)
        motion = getattr(odometry, f"_{method}_motion")(reference, current, ALTITUDE_M)
        assert motion[0] == "pure_rotation", method


# -- the two-view geometry against known motion --------------------------------------------------------------


def planar_scene(seed: int = 0, box: tuple[int, int, int, int] = (20, 20, 300, 220)
                 ) -> tuple[CameraModel, np.ndarray, np.ndarray]:
    """A distorted camera 5 m above z = 0 tilted 10 degrees off nadir, and 200 ground points it sees in ``box``."""
    camera = default_camera(320, 240)
    pose = camera_pose((3.0, 4.0, ALTITUDE_M), yaw_deg=30.0, tilt_deg=80.0)
    rng = np.random.default_rng(seed)
    pixels = np.column_stack([rng.uniform(box[0], box[2], 200), rng.uniform(box[1], box[3], 200)])
    rays = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(camera.camera_matrix).T @ pose[:3, :3].T
    scale = -pose[2, 3] / rays[:, 2]
    return camera, pose[:3, 3] + rays * scale[:, None], pose


def undistorted_pixels(camera: CameraModel, points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Project through the distortion (as a real image would) and undistort again (as the odometry does)."""
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    raw, _ = cv2.projectPoints(points_world, rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    return undistort_pixels(raw, camera.camera_matrix, camera.distortion_coefficients)


@pytest.mark.parametrize("method", ["homography", "essential"])
def test_two_view_motion_recovers_a_known_metric_motion(method: str) -> None:
    camera, points_world, pose_a = planar_scene()
    pose_b = pose_a @ np.block([[cv2.Rodrigues(np.radians([2.0, -3.0, 6.0]))[0], np.array([[0.4], [0.25], [0.1]])],
                                [np.zeros((1, 3)), np.ones((1, 1))]])
    reference, current = undistorted_pixels(camera, points_world, pose_a), undistorted_pixels(camera, points_world, pose_b)
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), OdometryConfig(method=method), pose_a)
    status, relative, inliers, *_ = getattr(odometry, f"_{method}_motion")(reference, current, ALTITUDE_M)
    assert status == "ok" and inliers.all()
    true_relative = np.linalg.inv(pose_a) @ pose_b
    np.testing.assert_allclose(relative[:3, 3], true_relative[:3, 3], atol=1e-4)
    assert rotation_angle_deg(relative[:3, :3].T @ true_relative[:3, :3]) < 1e-3


def test_homography_decomposition_has_several_candidates_and_the_ground_normal_picks_the_true_one() -> None:
    """OpenCV returns four (R, t/d, n); with the tracks in one corner of the image two put every point in front
    of the plane, and the expected ground normal decides (over the whole image the visibility test alone would)."""
    camera, points_world, pose_a = planar_scene(seed=1, box=(220, 20, 300, 100))
    pose_b = pose_a @ np.block([[cv2.Rodrigues(np.radians([1.0, 4.0, -5.0]))[0], np.array([[-0.3], [0.5], [0.05]])],
                                [np.zeros((1, 3)), np.ones((1, 1))]])
    reference, current = undistorted_pixels(camera, points_world, pose_a), undistorted_pixels(camera, points_world, pose_b)
    homography, _ = cv2.findHomography(reference, current, 0)
    _, rotations, translations, normals = cv2.decomposeHomographyMat(homography, camera.camera_matrix)
    rays = np.column_stack([reference, np.ones(len(reference))]) @ np.linalg.inv(camera.camera_matrix).T
    visible = [i for i, n in enumerate(normals) if np.all(rays @ n.reshape(3) > 0)]
    assert len(rotations) == 4 and len(visible) == 2
    true_relative = np.linalg.inv(pose_a) @ pose_b
    true_rotation = true_relative[:3, :3].T  # OpenCV's R: X_b = R X_a + t
    errors = [rotation_angle_deg(rotations[i].T @ true_rotation) for i in visible]
    assert max(errors) > 1.0 and min(errors) < 1e-3  # the two visible candidates really differ
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=pose_a)
    status, relative, _, _ = odometry._homography_motion(reference, current, ALTITUDE_M)
    assert status == "ok"
    np.testing.assert_allclose(relative, true_relative, atol=1e-4)
    # with a wrong belief about the ground (camera pose upside down) no candidate is accepted
    flipped = pose_a.copy()
    flipped[:3, :3] = pose_a[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    odometry.set_pose(flipped)
    assert odometry._homography_motion(reference, current, ALTITUDE_M)[0] == "no_solution"


# -- inputs, outputs, scale sources --------------------------------------------------------------------------


def test_inputs_that_disagree_are_refused(flight) -> None:
    camera, frames, _ = flight
    with pytest.raises(InputError, match="method"):
        OdometryConfig(method="orb_slam")
    with pytest.raises(InputError, match="min_inliers"):
        OdometryConfig(min_inliers=2)
    odometry = VisualOdometry(camera, FixedAltitude(ALTITUDE_M))
    with pytest.raises(InputError, match="320x240"):
        odometry.process(cv2.resize(frames[0], (160, 120)), 0.0)
    odometry.process(frames[0], 1.0)
    np.testing.assert_array_equal(odometry.pose, nadir_pose(ALTITUDE_M))  # no initial pose: nadir above the origin
    with pytest.raises(InputError, match="timestamp"):
        odometry.process(frames[1], 1.0)
    with pytest.raises(InputError, match="4x4"):
        VisualOdometry(camera, FixedAltitude(ALTITUDE_M), initial_pose=np.eye(3))
    with pytest.raises(InputError, match="positive"):
        FixedAltitude(0.0)


def test_run_odometry_and_the_per_frame_csv(flight, tmp_path: Path) -> None:
    camera, frames, truth = flight
    paths = []
    for index in range(4):
        paths.append(tmp_path / f"{index:03d}.png")
        cv2.imwrite(str(paths[-1]), frames[index])
    with pytest.raises(InputError, match="4 images but 3 timestamps"):
        run_odometry(paths, truth.timestamps[:3], camera, FixedAltitude(ALTITUDE_M))
    steps = run_odometry(paths, truth.timestamps[:4], camera, FixedAltitude(ALTITUDE_M),
                         initial_pose=truth.matrices()[0], progress=False)
    assert [s.status for s in steps] == ["init", "ok", "ok", "ok"]
    out = tmp_path / "vo" / "steps.csv"
    write_odometry_csv(out, steps)
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(CSV_COLUMNS) == "frame,timestamp,status,tracks,inliers,parallax_px,ms"
    assert len(lines) == 5 and lines[2].split(",")[2] == "ok"
    assert int(lines[2].split(",")[3]) == steps[1].tracks
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(FormatError, match="broken.png"):
        run_odometry([tmp_path / "broken.png"], [0.0], camera, FixedAltitude(ALTITUDE_M), progress=False)


def test_altimeter_csv_interpolates_and_refuses_what_it_does_not_cover(tmp_path: Path) -> None:
    path = tmp_path / "alt.csv"
    path.write_text("timestamp,altitude_m\n0.0,5.0\n2.0,6.0\n\n4.0,4.0\n")
    altimeter = AltimeterCSV.read(path)
    assert altimeter.altitude_at(0.0) == 5.0
    assert altimeter.altitude_at(1.0) == pytest.approx(5.5)
    assert altimeter.altitude_at(3.0) == pytest.approx(5.0)
    assert altimeter.altitude_at(4.0) == 4.0
    with pytest.raises(InputError, match=r"alt.csv.*outside"):
        altimeter.altitude_at(4.5)
    with pytest.raises(InputError, match="outside"):
        altimeter.altitude_at(-0.1)


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("time,alt\n0,5\n", 1, "header"),
        ("", 1, "header"),
        ("timestamp,altitude_m\n0,5\n1,five\n", 3, "non-numeric"),
        ("timestamp,altitude_m\n0,5\n1,5,7\n", 3, "expected 2 fields"),
        ("timestamp,altitude_m\n0,5\n1,-2\n", 3, "positive"),
        ("timestamp,altitude_m\n0,5\n2,5\n1,5\n", 4, "strictly increasing"),
        ("timestamp,altitude_m\n0,5\nnan,5\n", 3, "finite"),
        ("timestamp,altitude_m\n", None, "no altitude samples"),
    ],
)
def test_altimeter_csv_errors_name_file_and_line(tmp_path: Path, text: str, line: int | None, message: str) -> None:
    path = tmp_path / "altimeter.csv"
    path.write_text(text)
    with pytest.raises(FormatError, match=message) as error:
        AltimeterCSV.read(path)
    assert error.value.path == str(path) and error.value.line == line
    assert str(error.value).startswith(f"{path}:{line}:" if line else f"{path}:")


def test_the_altimeter_scales_the_motion(flight, tmp_path: Path) -> None:
    """The same frames with an altimeter that reads twice the height: twice the translation, the same rotation."""
    camera, frames, truth = flight
    path = tmp_path / "alt.csv"
    path.write_text("timestamp,altitude_m\n" + "".join(f"{t:.3f},{2 * ALTITUDE_M}\n" for t in truth.timestamps[:3]))
    doubled = VisualOdometry(camera, AltimeterCSV.read(path), initial_pose=truth.matrices()[0])
    steps = [doubled.process(frames[i], truth.timestamps[i]) for i in range(2)]
    _, plain = run_frames(camera, frames, truth, count=2)
    np.testing.assert_allclose(steps[1].relative[:3, 3], 2 * plain[1].relative[:3, 3], atol=1e-9)
    np.testing.assert_allclose(steps[1].relative[:3, :3], plain[1].relative[:3, :3], atol=1e-12)
    with pytest.raises(InputError, match="outside"):
        doubled.process(frames[3], truth.timestamps[3] + 100.0)


# -- real data -----------------------------------------------------------------------------------------------


@pytest.mark.skipif(not EUROC.is_dir(), reason="shared EuRoC sample not available")
def test_euroc_static_start_holds_the_pose() -> None:
    """EuRoC V1_01 before take-off (GT motion < 3 mm): every step is low_parallax, the pose is held."""
    storage = cv2.FileStorage(str(EUROC / "mav0" / "cam0" / "sensor.yaml"), cv2.FILE_STORAGE_READ)
    fu, fv, cu, cv = (storage.getNode("intrinsics").at(i).real() for i in range(4))
    distortion = [storage.getNode("distortion_coefficients").at(i).real() for i in range(4)]
    storage.release()
    camera = CameraModel.from_intrinsics(fu, fv, cu, cv, 752, 480, distortion)
    images = sorted((EUROC / "mav0" / "cam0" / "data").glob("*.png"))[:10]
    stamps = [int(path.stem) * 1e-9 for path in images]
    steps = run_odometry(images, stamps, camera, FixedAltitude(0.95), progress=False)
    assert steps[0].tracks >= 200
    assert [s.status for s in steps[1:]] == ["low_parallax"] * 9
    assert all(s.parallax_px < 1.0 for s in steps[1:])
    np.testing.assert_array_equal(steps[-1].pose, steps[0].pose)
