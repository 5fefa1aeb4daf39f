"""Marker-based PnP positioning: exact recovery, degenerate frames, corner refinement, the pnp command."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from vloc_runtime import cli
from vloc_runtime.formats import (
    CameraModel,
    Marker,
    Trajectory,
    read_tum,
    write_camera_yaml,
    write_markers_csv,
    write_tum,
)
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec
from vloc_runtime.positioning import (
    STATUS_AMBIGUOUS,
    STATUS_BEHIND_GROUND,
    STATUS_COLLINEAR,
    STATUS_NO_MARKERS,
    STATUS_OK,
    STATUS_TOO_FEW_POINTS,
    STATUS_UNKNOWN_MARKER,
    STATUSES,
    MarkerObservation,
    MarkerPositioner,
    are_collinear,
    camera_centre,
    diagonal_intersection,
    refine_marker_quad,
)

CAMERA = CameraModel.from_intrinsics(
    500.0, 500.0, 320.0, 240.0, 640, 480, (-0.05, 0.01, 0.0005, -0.0003, 0.0)
)
MARKERS = {
    0: Marker(0, 0.0, 0.0, 0.0, 0.6, 0.0),
    1: Marker(1, 2.0, 0.3, 0.0, 0.5, 30.0),
    2: Marker(2, -1.5, 1.8, 0.0, 0.8, -20.0),
    3: Marker(3, 0.8, -1.6, 0.0, 0.4, 75.0),
    4: Marker(4, -1.2, -1.1, 0.0, 0.7, 10.0),
    5: Marker(5, 1.6, 1.7, 0.0, 0.5, 45.0),
}


def look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of a camera at ``position`` whose optical axis points at ``target`` (image up ~ north)."""
    forward = (target - position) / np.linalg.norm(target - position)
    up_hint = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.99 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, up_hint)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([right, down, forward])
    pose[:3, 3] = position
    return pose


def project_observations(pose: np.ndarray, camera: CameraModel = CAMERA, ids=None) -> list[MarkerObservation]:
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    observations = []
    for marker_id in ids if ids is not None else MARKERS:
        keypoints, _ = cv2.projectPoints(
            MARKERS[marker_id].keypoints_world(),
            rvec,
            tvec,
            camera.camera_matrix,
            camera.distortion_coefficients,
        )
        keypoints = keypoints.reshape(5, 2)
        box = np.r_[keypoints[:4].min(axis=0), keypoints[:4].max(axis=0)]
        observations.append(MarkerObservation(marker_id, box, 0.9, keypoints))
    return observations


POSES = [
    look_at(np.array([0.3, -0.2, 6.0]), np.array([0.3, -0.19, 0.0])),  # nadir (90 degrees)
    look_at(np.array([0.0, -4.0, 4.0]), np.array([0.0, 0.0, 0.0])),  # 45 degrees
    look_at(np.array([1.0, -3.0, 5.2]), np.array([0.2, 0.0, 0.0])),  # about 60 degrees
]


@pytest.mark.parametrize("pose", POSES)
def test_noise_free_corners_recover_camera_centre_within_a_micrometre(pose: np.ndarray) -> None:
    positioner = MarkerPositioner(CAMERA, MARKERS, keypoints="label-corners")
    estimate = positioner.estimate(project_observations(pose))
    assert estimate.status == STATUS_OK, estimate.message
    assert np.linalg.norm(estimate.position - pose[:3, 3]) < 1e-6
    assert estimate.reprojection_error_px < 1e-6
    # Orientation: the estimated camera-to-world rotation equals the true one.
    from vloc_runtime.geometry import quaternion_to_rotation

    assert np.allclose(quaternion_to_rotation(estimate.quaternion), pose[:3, :3], atol=1e-7)
    # OpenCV reference: solvePnP on the same correspondences, camera centre = -R^T t.
    world = np.vstack([m.keypoints_world() for m in MARKERS.values()])
    image = np.vstack([o.keypoints for o in project_observations(pose)])
    ok, rvec, tvec = cv2.solvePnP(
        world, image, CAMERA.camera_matrix, CAMERA.distortion_coefficients, flags=cv2.SOLVEPNP_ITERATIVE
    )
    assert ok and np.linalg.norm(camera_centre(rvec, tvec) - estimate.position) < 1e-6


def test_four_marker_centres_recover_the_nadir_camera() -> None:
    """Box centres are exact for a nadir view of a flat marker only up to distortion; centres from labels are exact."""
    pose = POSES[0]
    observations = [
        MarkerObservation(o.marker_id, np.r_[o.keypoints[4] - 5, o.keypoints[4] + 5])
        for o in project_observations(pose, ids=[0, 1, 2, 3])
    ]
    estimate = MarkerPositioner(CAMERA, MARKERS, keypoints="box-centre").estimate(observations)
    assert estimate.status == STATUS_OK and estimate.num_points == 4
    assert np.linalg.norm(estimate.position - pose[:3, 3]) < 1e-6
    assert estimate.method.startswith("SOLVEPNP_IPPE")


def test_half_pixel_noise_matches_reference_magnitude() -> None:
    """REFERENCE.md: 0.5 px noise on a 4-point 0.2 m square at 1.5 m gives about 4 cm; 20 planar points about 1 cm."""
    rng = np.random.default_rng(0)
    # A fronto-parallel view is the ill-conditioned case (tilt and position trade off); 20 degrees off it
    # the numbers match the reference's magnitudes.
    camera = CameraModel.from_intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
    pose = look_at(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.6, -1.5]))
    pose[:3, 3] = -1.5 * pose[:3, 2]
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    square = Marker(0, 0.0, 0.0, 0.0, 0.2, 0.0).corners_world()
    grid = np.array([[x, y, 0.0] for x in np.linspace(-0.1, 0.1, 5) for y in np.linspace(-0.1, 0.1, 4)])
    errors = {}
    for name, world in (("square", square), ("grid", grid)):
        clean, _ = cv2.projectPoints(world, rvec, tvec, camera.camera_matrix, None)
        trial_errors = []
        for _ in range(200):
            noisy = clean.reshape(-1, 2) + rng.normal(0, 0.5, (len(world), 2))
            ok, r, t = cv2.solvePnP(world, noisy, camera.camera_matrix, None, flags=cv2.SOLVEPNP_IPPE)
            trial_errors.append(np.linalg.norm(camera_centre(r, t) - pose[:3, 3]))
        errors[name] = float(np.mean(trial_errors))
    assert 0.015 < errors["square"] < 0.08
    assert errors["grid"] < 0.8 * errors["square"]


def test_degenerate_frames_get_a_status_and_no_pose() -> None:
    positioner = MarkerPositioner(CAMERA, MARKERS, keypoints="box-centre")
    observations = project_observations(POSES[0])
    assert positioner.estimate([]).status == STATUS_NO_MARKERS
    three = positioner.estimate(observations[:3])
    assert three.status == STATUS_TOO_FEW_POINTS and three.position is None and "3 usable" in three.message
    unknown = positioner.estimate([MarkerObservation(42, np.array([0, 0, 10, 10.0]))])
    assert unknown.status == STATUS_UNKNOWN_MARKER and unknown.unknown_marker_ids == [42]
    # An unknown id among good ones is reported but does not stop the frame.
    mixed = positioner.estimate([*observations[:4], MarkerObservation(42, np.array([0, 0, 10, 10.0]))])
    assert mixed.status == STATUS_OK and mixed.unknown_marker_ids == [42] and "42" in mixed.message
    line = {i: Marker(i, float(i), 2.0 * i, 0.0, 0.3, 0.0) for i in range(4)}
    collinear_pose = look_at(np.array([1.5, 3.0, 8.0]), np.array([1.5, 3.01, 0.0]))
    rvec, tvec = camera_to_world_to_rvec_tvec(collinear_pose)
    collinear_observations = []
    for marker in line.values():
        centre, _ = cv2.projectPoints(marker.center.reshape(1, 3), rvec, tvec, CAMERA.camera_matrix, None)
        collinear_observations.append(
            MarkerObservation(marker.id, np.r_[centre.reshape(2) - 4, centre.reshape(2) + 4])
        )
    assert are_collinear(np.array([m.center for m in line.values()]))
    assert MarkerPositioner(CAMERA, line).estimate(collinear_observations).status == STATUS_COLLINEAR
    single = MarkerPositioner(CAMERA, MARKERS, keypoints="refined")
    grey = np.full((480, 640), 200, np.uint8)
    quad = project_observations(POSES[0], ids=[0])[0]
    cv2.fillConvexPoly(grey, np.round(quad.keypoints[:4]).astype(np.int32), 0)
    assert single.estimate([quad], grey).status == STATUS_AMBIGUOUS


def test_pose_below_the_ground_is_flagged() -> None:
    """Markers seen 'from below' (mirror image) can only be explained by a camera under the ground plane."""
    pose = POSES[0].copy()
    below = pose.copy()
    below[2, 3] = -pose[2, 3]
    below[:3, 2] = -pose[:3, 2]  # looking up
    below[:3, 0] = -pose[:3, 0]
    observations = project_observations(below)
    estimate = MarkerPositioner(CAMERA, MARKERS, keypoints="label-corners").estimate(observations)
    assert estimate.status == STATUS_BEHIND_GROUND and estimate.position[2] < 0


def test_consensus_drops_a_marker_with_a_wrong_id() -> None:
    pose = POSES[2]
    observations = project_observations(pose)
    wrong = observations[1]
    # Marker 1's keypoints reported under id 5: its world position is 1.5 m away.
    swapped = [o for o in observations if o.marker_id not in (1, 5)] + [
        MarkerObservation(5, wrong.box_xyxy, 0.9, wrong.keypoints)
    ]
    estimate = MarkerPositioner(CAMERA, MARKERS, keypoints="label-corners").estimate(swapped)
    assert estimate.status == STATUS_OK and 5 not in estimate.markers_used
    assert estimate.method.startswith("consensus+") and np.linalg.norm(estimate.position - pose[:3, 3]) < 1e-5


def test_consensus_drops_a_marker_with_one_bad_corner_among_three() -> None:
    """A covered corner (8 px off) among 3 markers: the other two agree on the true pose, that marker goes."""
    pose = POSES[1]
    observations = project_observations(pose, ids=[0, 2, 4])
    bent = observations[1].keypoints.copy()
    bent[2] += (6.0, -5.0)
    observations[1] = MarkerObservation(2, observations[1].box_xyxy, 0.9, bent)
    estimate = MarkerPositioner(CAMERA, MARKERS, keypoints="label-corners").estimate(observations)
    assert estimate.status == STATUS_OK and estimate.markers_used == [0, 4]
    assert np.linalg.norm(estimate.position - pose[:3, 3]) < 1e-5 and estimate.num_inliers == 10
    # Every marker agreeing: the pose of all of them is kept as it is (no marker dropped).
    clean = MarkerPositioner(CAMERA, MARKERS, keypoints="label-corners").estimate(project_observations(pose))
    assert clean.method == "SOLVEPNP_IPPE+LM" and clean.markers_used == sorted(MARKERS)


def test_box_centres_keep_ransac_for_a_wrong_id() -> None:
    """One point per marker: RANSAC over the marker centres still drops the misplaced one."""
    pose = POSES[0]
    observations = [
        MarkerObservation(o.marker_id, np.r_[o.keypoints[4] - 5, o.keypoints[4] + 5]) for o in project_observations(pose)
    ]
    observations[1] = MarkerObservation(5, observations[1].box_xyxy)
    observations = [o for i, o in enumerate(observations) if o.marker_id != 5 or i == 1]
    estimate = MarkerPositioner(CAMERA, MARKERS, keypoints="box-centre").estimate(observations)
    assert estimate.status == STATUS_OK and estimate.method.startswith("RANSAC+") and 5 not in estimate.markers_used


def test_a_marker_cut_by_the_image_border_gives_no_square() -> None:
    """The outline of a cut marker runs along the border: its polygon's corners there are not the marker's."""
    grey = np.full((120, 160), 200, np.uint8)
    inside = np.array([[60, 30], [100, 30], [100, 70], [60, 70]], np.int32)
    cv2.fillConvexPoly(grey, inside, 10)
    assert refine_marker_quad(grey, [60, 30, 100, 70]) is not None
    cut = np.array([[-20, 40], [25, 40], [25, 85], [-20, 85]], np.int32)
    cv2.fillConvexPoly(grey, cut, 10)
    assert refine_marker_quad(grey, [0, 40, 25, 85]) is None


def render_markers(pose: np.ndarray, camera: CameraModel, seed: int = 0) -> np.ndarray:
    """Render markers (black square, white inner pattern) on a textured ground by a ground-plane homography."""
    rng = np.random.default_rng(seed)
    metres_per_px, half_extent = 0.005, 4.0
    size = int(2 * half_extent / metres_per_px)
    ground = cv2.GaussianBlur(rng.integers(120, 220, (size // 8, size // 8), dtype=np.uint8), (3, 3), 0)
    ground = cv2.resize(ground, (size, size), interpolation=cv2.INTER_LINEAR)

    def to_px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack(
            [(xy[:, 0] + half_extent) / metres_per_px, (half_extent - xy[:, 1]) / metres_per_px]
        )

    for marker in MARKERS.values():
        corners = to_px(marker.corners_world()[:, :2])
        cv2.fillConvexPoly(ground, np.round(corners * 16).astype(np.int32), 10, cv2.LINE_AA, 4)
        inner = Marker(0, marker.x, marker.y, 0, marker.size_m * 0.5, marker.yaw_deg).corners_world()[:, :2]
        cv2.fillConvexPoly(ground, np.round(to_px(inner) * 16).astype(np.int32), 245, cv2.LINE_AA, 4)
        dot = Marker(
            0,
            marker.x - marker.size_m * 0.12,
            marker.y + marker.size_m * 0.12,
            0,
            marker.size_m * 0.12,
            marker.yaw_deg,
        )
        cv2.fillConvexPoly(
            ground, np.round(to_px(dot.corners_world()[:, :2]) * 16).astype(np.int32), 10, cv2.LINE_AA, 4
        )
    # Ground pixel (u, v) -> world (x, y, 0) -> image.
    ground_to_world = np.array(
        [[metres_per_px, 0, -half_extent], [0, -metres_per_px, half_extent], [0, 0, 1]]
    )
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    rotation, _ = cv2.Rodrigues(rvec)
    world_to_image = camera.camera_matrix @ np.column_stack([rotation[:, 0], rotation[:, 1], tvec])
    homography = world_to_image @ ground_to_world
    grey = cv2.warpPerspective(
        ground, homography, (camera.image_width, camera.image_height), flags=cv2.INTER_AREA, borderValue=150
    )
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


@pytest.mark.parametrize("pose", POSES)
def test_refined_corners_land_on_the_true_corners(pose: np.ndarray) -> None:
    camera = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    image = render_markers(pose, camera)
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    for observation in project_observations(pose, camera):
        quad = refine_marker_quad(grey, observation.box_xyxy)
        assert quad is not None, observation.marker_id
        distances = [
            np.max(np.linalg.norm(np.roll(quad, -s, axis=0) - observation.keypoints[:4], axis=1))
            for s in range(4)
        ]
        assert min(distances) < 0.75, (observation.marker_id, min(distances))
        assert np.linalg.norm(diagonal_intersection(quad) - observation.keypoints[4]) < 0.4


def test_refined_keypoints_beat_box_centres_on_an_oblique_view() -> None:
    camera = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    pose = POSES[1]
    image = render_markers(pose, camera)
    observations = [MarkerObservation(o.marker_id, o.box_xyxy) for o in project_observations(pose, camera)]
    baseline = MarkerPositioner(camera, MARKERS, keypoints="box-centre").estimate(observations, image)
    refined = MarkerPositioner(camera, MARKERS, keypoints="refined").estimate(observations, image)
    assert baseline.status == STATUS_OK and refined.status == STATUS_OK
    baseline_error = np.linalg.norm(baseline.position - pose[:3, 3])
    refined_error = np.linalg.norm(refined.position - pose[:3, 3])
    assert refined_error < 0.02 and refined_error < baseline_error
    # Two markers are enough once corners are refined (8 corner points, labelling by search).
    two = MarkerPositioner(camera, MARKERS, keypoints="refined").estimate(observations[:2], image)
    assert two.status == STATUS_OK and np.linalg.norm(two.position - pose[:3, 3]) < 0.10


def _write_scene(root: Path, poses: list[np.ndarray], camera: CameraModel) -> None:
    (root / "images" / "test").mkdir(parents=True)
    (root / "labels" / "test").mkdir(parents=True)
    write_camera_yaml(root / "camera.yaml", camera)
    write_markers_csv(root / "markers.csv", MARKERS.values())
    for index, pose in enumerate(poses):
        cv2.imwrite(
            str(root / "images" / "test" / f"{index:06d}.png"), render_markers(pose, camera, seed=index)
        )
        lines = []
        for o in project_observations(pose, camera):
            (x0, y0, x1, y1), w, h = o.box_xyxy, camera.image_width, camera.image_height
            values = [(x0 + x1) / 2 / w, (y0 + y1) / 2 / h, (x1 - x0) / w, (y1 - y0) / h]
            for x, y in o.keypoints:
                values += [x / w, y / h, 2]
            lines.append(" ".join([str(o.marker_id)] + [f"{v:.7f}" for v in values]))
        (root / "labels" / "test" / f"{index:06d}.txt").write_text("\n".join(lines) + "\n")
    truth = Trajectory.from_matrices(range(len(poses)), np.stack(poses))
    (root / "poses").mkdir()
    write_tum(root / "poses" / "test.txt", truth)
    (root / "meta").mkdir()
    with (root / "meta" / "test.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["image", "tilt_deg", "altitude_m"])
        for index, (tilt, altitude) in enumerate([(90, 6.0), (45, 4.0), (60, 5.2)][: len(poses)]):
            writer.writerow([f"{index:06d}.png", tilt, altitude])


def _scene_command(tmp_path: Path, poses: list[np.ndarray]) -> tuple[Path, list[str]]:
    """A rendered scene under ``tmp_path/set`` and the ``pnp`` arguments that read it (camera, markers, images)."""
    root = tmp_path / "set"
    _write_scene(root, poses, CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480))
    return root, ["pnp", "--camera", str(root / "camera.yaml"), "--markers", str(root / "markers.csv"),
                  "--images", str(root / "images" / "test")]  # fmt: skip


def test_pnp_command_with_oracle_labels_writes_trajectory_csv_and_metrics(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root, command = _scene_command(tmp_path, POSES)
    out = tmp_path / "out"
    code = cli.main(
        [*command, "--oracle-labels", str(root / "labels" / "test"), "--keypoints", "label-corners",
         "--truth", str(root / "poses" / "test.txt"), "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 3 and report["localised_share"] == 1.0
    for axis in "xyz":
        assert report[f"err_{axis}_cm"] < 1e-3  # labels are exact to 1e-7 of the image size
    assert set(report["by_tilt_deg"]) == {"45", "60", "90"}
    trajectory = read_tum(out / "trajectory.tum")
    assert np.allclose(trajectory.positions, np.stack(POSES)[:, :3, 3], atol=1e-4)
    rows = list(csv.DictReader((out / "poses.csv").open()))
    assert [r["status"] for r in rows] == ["ok"] * 3 and rows[0]["markers_used"] == "0 1 2 3 4 5"


def test_pnp_command_says_when_refined_keypoints_run_without_marker_patterns(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root, command = _scene_command(tmp_path, POSES)
    common = [*command, "--oracle-labels", str(root / "labels" / "test")]
    assert cli.main([*common, "--keypoints", "refined", "--out", str(tmp_path / "refined")]) == 0
    assert f"note: no marker patterns ({root / 'marker_patterns.json'} is absent)" in capsys.readouterr().err
    assert cli.main([*common, "--keypoints", "label-corners", "--out", str(tmp_path / "corners")]) == 0
    assert "marker patterns" not in capsys.readouterr().err  # the label corners need no bits


def test_pnp_command_refuses_a_bad_markers_csv_naming_line_and_field(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    root, command = _scene_command(tmp_path, POSES[:1])
    command += ["--oracle-labels", str(root / "labels" / "test"), "--out", str(tmp_path / "o")]
    (root / "markers.csv").write_text("id,x,y,z,size_m,yaw_deg\n0,0,0,0,0.5,0\n1,2,zero,0,0.5,0\n")
    code = cli.main(command)
    err = capsys.readouterr().err
    assert code == 2 and "markers.csv:3" in err and "field y" in err
    (root / "camera.yaml").write_text("%YAML:1.0\n---\nimage_width: 640\n")
    code = cli.main(command)
    assert code == 2 and "camera_matrix" in capsys.readouterr().err


def test_camera_centre_is_minus_r_transpose_t() -> None:
    rvec = np.array([0.1, -0.2, 0.3])
    tvec = np.array([1.0, 2.0, 3.0])
    rotation, _ = cv2.Rodrigues(rvec)
    assert np.allclose(camera_centre(rvec, tvec), -rotation.T @ tvec)
    assert math.isclose(
        float(np.linalg.norm(rotation.T @ (camera_centre(rvec, tvec) * 0 - tvec))),
        float(np.linalg.norm(tvec)),
    )


@pytest.fixture(scope="session")
def markers_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The synthetic world's markers set (small, seed 0): the repo's copy if present, else rendered (~1 min)."""
    existing = Path(__file__).resolve().parents[1] / "datasets" / "markers_small"
    if (existing / "dataset.yaml").is_file():
        return existing
    from vloc_train.data.synth import generate

    return generate("markers", tmp_path_factory.mktemp("markers"), seed=0, size="small")


@pytest.mark.slow
def test_oracle_rows_on_the_synthetic_markers_test_split(markers_dataset: Path) -> None:
    """Ground-truth corners are exact; refined corners inside ground-truth boxes beat box centres."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from positioning_table import run_rows

    result = run_rows(markers_dataset, "test", {})
    rows = result["rows"]
    corners, refined, centres = (
        rows["oracle corners"],
        rows["oracle boxes / refined"],
        rows["oracle boxes / box-centre"],
    )
    assert corners["err_3d_cm"] < 0.05 and corners["localised_share"] > 0.7
    assert (
        refined["err_3d_cm"] < centres["err_3d_cm"]
        and refined["localised_share"] >= centres["localised_share"]
    )
    for axis in "xyz":
        assert refined[f"err_{axis}_cm"] < 3.0
    assert set(refined["by_tilt_deg"]) == {"45", "60", "90"}


def _scripts():
    import sys

    scripts = str(Path(__file__).resolve().parents[1] / "scripts")
    if scripts not in sys.path:
        sys.path.insert(0, scripts)


def test_plot_and_table_scripts_write_their_files(tmp_path: Path) -> None:
    _scripts()
    from plot_positioning import plot_positions
    from positioning_table import markdown

    truth = Trajectory.from_matrices(range(3), np.stack(POSES))
    estimate = Trajectory(np.array([0.0, 2.0]), truth.positions[[0, 2]] + 0.01, truth.quaternions[[0, 2]])
    out = plot_positions(truth, {"refined": estimate}, tmp_path / "fig.png")
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 400
    row = {"err_x_cm": 1.0, "err_y_cm": 2.0, "err_z_cm": 3.0, "err_3d_cm": 4.0, "localised_share": 0.5,
           "by_tilt_deg": {"45": {"err_x_cm": 1.0, "err_y_cm": 2.0, "err_z_cm": 3.0, "err_3d_cm": 4.0, "localised_share": 0.5}}}  # fmt: skip
    row.update(localisable_frames=2, localised_localisable=1, localised_share_localisable=0.5,
               status_counts_localisable={"ok": 1, "inconsistent": 1})  # fmt: skip
    text = markdown({"data": "d", "split": "test", "frames": 2, "rows": {"oracle corners": row}})
    assert "| oracle corners | 1.00 | 2.00 | 3.00 | 4.00 | 50.0% | 50.0% (1/2) | inconsistent 1 |" in text
    assert "| 45 |" in text


@pytest.mark.slow
def test_pnp_command_runs_an_exported_detector(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """Plumbing: an (untrained) Lightv8n exported through the project's exporter feeds vloc-runtime pnp."""
    _scripts()
    from bench_positioning import export_untrained

    model = export_untrained("lightv8n", 320, tmp_path)
    root, command = _scene_command(tmp_path, POSES)
    code = cli.main([*command, "--model", str(model), "--truth", str(root / "poses" / "test.txt"),
                     "--keypoints", "refined", "--out", str(tmp_path / "out")])  # fmt: skip
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 3 and sum(report["status_counts"].values()) == 3
    rows = list(csv.DictReader((tmp_path / "out" / "poses.csv").open()))
    assert len(rows) == 3 and all(r["status"] in STATUSES for r in rows)


def test_positioning_runs_where_torch_cannot_be_imported(tmp_path: Path) -> None:
    import subprocess
    import sys

    camera = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    _write_scene(tmp_path / "set", POSES[:1], camera)
    root = tmp_path / "set"
    program = (
        "import sys; sys.modules['torch'] = None; sys.modules['vloc_train'] = None\n"
        "from vloc_runtime import cli\n"
        f"sys.exit(cli.main(['pnp', '--oracle-labels', {str(root / 'labels' / 'test')!r}, '--camera', {str(root / 'camera.yaml')!r},"
        f" '--markers', {str(root / 'markers.csv')!r}, '--images', {str(root / 'images' / 'test')!r}, '--out', {str(tmp_path / 'o')!r}]))\n"
    )
    result = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["status_counts"] == {"ok": 1}


def render_single_marker(bits: np.ndarray):
    """A marker with data ``bits`` on grey ground, seen from a known pose: (grey image, camera, marker, pose, box, corners)."""
    n = bits.shape[0]
    cells = n + 4  # quiet zone, black border, n data cells, border, quiet zone
    sheet = np.full((cells, cells), 240, np.uint8)
    sheet[1 : cells - 1, 1 : cells - 1] = 15
    sheet[2 : cells - 2, 2 : cells - 2] = np.where(bits == 1, 240, 15)
    scale = 400 // cells
    sheet = cv2.resize(sheet, (cells * scale, cells * scale), interpolation=cv2.INTER_NEAREST)
    marker = Marker(0, 0.0, 0.0, 0.0, 0.6, 30.0)
    camera = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    pose = look_at(np.array([0.5, -0.8, 2.0]), np.array([0.0, 0.0, 0.0]))
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    corners, _ = cv2.projectPoints(marker.corners_world(), rvec, tvec, camera.camera_matrix, None)
    corners = corners.reshape(4, 2)
    # Sheet pixels of the black square's corners (inside the one-cell quiet zone).
    low, high = scale, (cells - 1) * scale
    source = np.float32([[low, low], [high, low], [high, high], [low, high]])
    homography = cv2.getPerspectiveTransform(source - 0.5, corners.astype(np.float32))
    ground = np.full((480, 640), 120, np.uint8)
    warped = cv2.warpPerspective(sheet, homography, (640, 480), flags=cv2.INTER_AREA, borderValue=0)
    mask = cv2.warpPerspective(np.full_like(sheet, 255), homography, (640, 480), flags=cv2.INTER_NEAREST)
    grey = np.where(mask > 0, warped, ground).astype(np.uint8)
    box = np.r_[corners.min(axis=0), corners.max(axis=0)]
    return grey, camera, marker, pose, box, corners


def test_printed_data_bits_fix_the_corner_order_of_a_single_marker(tmp_path: Path) -> None:
    """A 4x4-bit marker rendered with a known pose: its bits give the first corner, so one marker gives a pose."""
    from vloc_runtime.positioning import decode_corner_shift, read_marker_patterns

    bits = np.array([[1, 0, 0, 1], [0, 1, 1, 1], [0, 0, 1, 0], [1, 0, 0, 0]], np.uint8)
    grey, camera, marker, pose, box, corners = render_single_marker(bits)
    quad = refine_marker_quad(grey, box)
    assert quad is not None
    shift = decode_corner_shift(grey, quad, bits)
    assert shift is not None and np.max(np.linalg.norm(np.roll(quad, -shift, axis=0) - corners, axis=1)) < 1.0
    (tmp_path / "patterns.json").write_text(json.dumps({"patterns": {"0": bits.tolist()}}))
    patterns = read_marker_patterns(tmp_path / "patterns.json")
    estimate = MarkerPositioner(camera, {0: marker}, "refined", patterns=patterns).estimate(
        [MarkerObservation(0, box)], cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    )
    assert estimate.status == STATUS_OK and np.linalg.norm(estimate.position - pose[:3, 3]) < 0.03
    without = MarkerPositioner(camera, {0: marker}, "refined").estimate([MarkerObservation(0, box)], grey)
    assert without.status == STATUS_AMBIGUOUS
    (tmp_path / "bad.json").write_text(json.dumps({"patterns": {"0": [[0, 2], [1, 1]]}}))
    with pytest.raises(ValueError, match="square grid of 0/1 bits"):
        read_marker_patterns(tmp_path / "bad.json")


def test_the_printed_bits_correct_a_misclassified_marker() -> None:
    """The detector calls marker 0 'marker 1': its bits say 0, so the pose is marker 0's; trusting the class is not."""
    from vloc_runtime.positioning import decode_marker

    bits_0 = np.array([[1, 0, 0, 1], [0, 1, 1, 1], [0, 0, 1, 0], [1, 0, 0, 0]], np.uint8)
    bits_1 = np.array([[0, 1, 1, 0], [1, 1, 0, 0], [0, 1, 0, 1], [1, 1, 1, 0]], np.uint8)
    grey, camera, marker, pose, box, _ = render_single_marker(bits_0)
    other = Marker(1, 5.0, 3.0, 0.0, 0.6, 0.0)
    patterns = {0: bits_0, 1: bits_1}
    quad = refine_marker_quad(grey, box)
    assert decode_marker(grey, quad, patterns)[0] == 0
    wrong_class = [MarkerObservation(1, box)]
    positioner = MarkerPositioner(camera, {0: marker, 1: other}, "refined", patterns=patterns)
    estimate = positioner.estimate(wrong_class, cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    assert estimate.status == STATUS_OK and estimate.markers_used == [0]
    assert np.linalg.norm(estimate.position - pose[:3, 3]) < 0.03 and "1->0" in estimate.message
    trusting = MarkerPositioner(camera, {0: marker, 1: other}, "refined", patterns=patterns, identify_markers=False)
    assert trusting.estimate(wrong_class, grey).status == STATUS_AMBIGUOUS  # marker 1's bits do not match


def test_low_score_detections_count_only_with_legible_bits() -> None:
    """verified_below_score: a faint detection of a readable marker is kept; a faint box on bare ground is not."""
    bits = np.array([[1, 0, 0, 1], [0, 1, 1, 1], [0, 0, 1, 0], [1, 0, 0, 0]], np.uint8)
    grey, camera, marker, pose, box, _ = render_single_marker(bits)
    image = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    positioner = MarkerPositioner(camera, {0: marker}, "refined", patterns={0: bits}, verified_below_score=0.25)
    faint = positioner.estimate([MarkerObservation(0, box, 0.08)], image)
    assert faint.status == STATUS_OK and np.linalg.norm(faint.position - pose[:3, 3]) < 0.03
    bare = np.array([5.0, 5.0, 60.0, 60.0])  # a corner of the image: ground only
    assert positioner.estimate([MarkerObservation(0, bare, 0.08)], image).status == STATUS_NO_MARKERS
    # A faint second box over the same marker under another class is the same marker again: not refined twice.
    doubled = positioner._without_weak_duplicates([MarkerObservation(0, box, 0.9), MarkerObservation(3, box + 1, 0.1)])
    assert [o.marker_id for o in doubled] == [0]
    with pytest.raises(ValueError, match="verified_below_score needs"):
        MarkerPositioner(camera, {0: marker}, "box-centre", patterns={0: bits}, verified_below_score=0.25)


def test_min_markers_refuses_a_pose_from_one_square() -> None:
    bits = np.array([[1, 0, 0, 1], [0, 1, 1, 1], [0, 0, 1, 0], [1, 0, 0, 0]], np.uint8)
    grey, camera, marker, pose, box, _ = render_single_marker(bits)
    image = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    one = MarkerPositioner(camera, {0: marker}, "refined", patterns={0: bits})
    assert one.estimate([MarkerObservation(0, box)], image).status == STATUS_OK
    two = MarkerPositioner(camera, {0: marker}, "refined", patterns={0: bits}, min_markers=2)
    refused = two.estimate([MarkerObservation(0, box)], image)
    assert refused.status == STATUS_TOO_FEW_POINTS and "min_markers" in refused.message
    # With two markers that agree, min_markers=2 is met (label corners: exact).
    estimate = MarkerPositioner(CAMERA, MARKERS, "label-corners", min_markers=2).estimate(
        project_observations(POSES[1], ids=[0, 2])
    )
    assert estimate.status == STATUS_OK and estimate.markers_used == [0, 2]


def test_a_lone_square_whose_two_ippe_poses_fit_alike_gives_no_pose() -> None:
    """A small marker seen head-on from 8 m: IPPE's two poses reproject within a fraction of a pixel, metres apart."""
    camera = CameraModel.from_intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    marker = Marker(0, 0.0, 0.0, 0.0, 0.4, 0.0)
    positioner = MarkerPositioner(camera, {0: marker}, "label-corners")
    head_on = look_at(np.array([0.05, -0.05, 8.0]), np.array([0.05, -0.04, 0.0]))
    rvec, tvec = camera_to_world_to_rvec_tvec(head_on)
    keypoints, _ = cv2.projectPoints(marker.keypoints_world(), rvec, tvec, camera.camera_matrix, None)
    noisy = keypoints.reshape(5, 2) + np.random.default_rng(0).normal(0, 0.2, (5, 2))
    box = np.r_[noisy.min(axis=0), noisy.max(axis=0)]
    assert positioner._flip_ambiguous(marker.keypoints_world(), noisy)
    assert not positioner.estimate([MarkerObservation(0, box, 1.0, noisy)]).ok
    # The same marker seen obliquely from 2 m: one pose fits, the other does not.
    oblique = look_at(np.array([0.5, -1.2, 1.8]), np.array([0.0, 0.0, 0.0]))
    rvec, tvec = camera_to_world_to_rvec_tvec(oblique)
    keypoints, _ = cv2.projectPoints(marker.keypoints_world(), rvec, tvec, camera.camera_matrix, None)
    keypoints = keypoints.reshape(5, 2)
    estimate = positioner.estimate([MarkerObservation(0, np.r_[keypoints.min(0), keypoints.max(0)], 1.0, keypoints)])
    assert estimate.ok and np.linalg.norm(estimate.position - oblique[:3, 3]) < 1e-4
