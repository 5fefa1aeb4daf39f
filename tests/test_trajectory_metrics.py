"""Trajectory metrics against evo (when installed) and against hand computations."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from vloc_runtime.errors import InputError
from vloc_runtime.formats import Trajectory, read_trajectory, trajectory_format, write_kitti, write_tum
from vloc_runtime.trajectory_metrics import (
    absolute_trajectory_error,
    associate,
    average_drift,
    axis_errors_cm,
    drift_metrics,
    path_length,
    positioning_report,
    relative_pose_error,
    trajectory_metrics,
    umeyama_alignment,
)

from vloc_train.cli import metrics as metrics_cli


def random_walk(count: int = 60, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    positions = np.cumsum(rng.normal(0, 0.2, (count, 3)), axis=0)
    rotations = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (count, 3)), axis=0))
    quaternions = rotations.as_quat()  # x y z w, as TUM
    return Trajectory(np.arange(count, dtype=float), positions, quaternions)


def perturbed(reference: Trajectory, seed: int = 1, noise: float = 0.05) -> Trajectory:
    rng = np.random.default_rng(seed)
    rotation = Rotation.from_rotvec(rng.normal(0, 0.02, (len(reference), 3))) * Rotation.from_quat(
        reference.quaternions
    )
    return Trajectory(
        reference.timestamps.copy(),
        reference.positions + rng.normal(0, noise, reference.positions.shape),
        rotation.as_quat(),
    )


def transformed(
    trajectory: Trajectory, rotation: np.ndarray, translation: np.ndarray, scale: float = 1.0
) -> Trajectory:
    matrices = trajectory.matrices()
    out = matrices.copy()
    out[:, :3, :3] = rotation @ matrices[:, :3, :3]
    out[:, :3, 3] = scale * matrices[:, :3, 3] @ rotation.T + translation
    return Trajectory.from_matrices(trajectory.timestamps, out)


def test_umeyama_recovers_a_known_similarity() -> None:
    source = np.random.default_rng(3).normal(size=(40, 3))
    rotation = Rotation.from_euler("xyz", [10, -25, 40], degrees=True).as_matrix()
    target = 2.5 * source @ rotation.T + np.array([1.0, -2.0, 3.0])
    estimated_rotation, translation, scale = umeyama_alignment(source, target, with_scale=True)
    assert (
        np.allclose(estimated_rotation, rotation)
        and np.allclose(translation, [1, -2, 3])
        and scale == pytest.approx(2.5)
    )
    _, _, unit = umeyama_alignment(source, target, with_scale=False)
    assert unit == 1.0


def test_ate_is_zero_after_alignment_of_a_moved_copy_and_matches_hand_rmse() -> None:
    reference = random_walk()
    rotation = Rotation.from_euler("z", 70, degrees=True).as_matrix()
    moved = transformed(reference, rotation, np.array([5.0, 1.0, -2.0]), scale=1.7)
    assert absolute_trajectory_error(moved.positions, reference.positions, "sim3") < 1e-9
    assert absolute_trajectory_error(moved.positions, reference.positions, "se3") > 0.1
    offset = reference.positions + np.array([0.03, -0.04, 0.0])
    assert absolute_trajectory_error(offset, reference.positions, "none") == pytest.approx(0.05)


def test_rpe_and_drift_by_hand() -> None:
    """A constant 1 cm/frame excess along x: RPE translation 1 cm, no rotation error, linear drift."""
    count = 11
    reference = Trajectory(np.arange(count, dtype=float), np.column_stack([np.arange(count) * 0.1, np.zeros(count), np.zeros(count)]),
                           np.tile([0, 0, 0, 1.0], (count, 1)))  # fmt: skip
    estimate = Trajectory(
        reference.timestamps, reference.positions * 1.1 + np.array([3.0, 0, 0]), reference.quaternions
    )
    trans, rot = relative_pose_error(estimate.matrices(), reference.matrices(), delta=1)
    assert trans == pytest.approx(0.01) and rot == pytest.approx(0.0, abs=1e-6)
    # After moving the first pose onto the reference, frame i is off by 0.01 * i.
    assert average_drift(estimate.matrices(), reference.matrices()) == pytest.approx(
        np.mean(0.01 * np.arange(count))
    )
    drift = drift_metrics(estimate.matrices(), reference.matrices())
    assert drift["avg_drift_cm"] == pytest.approx(np.mean(np.arange(count)))  # cm
    assert drift["final_drift_cm"] == pytest.approx(10.0) and drift["path_length_m"] == pytest.approx(1.0)
    assert drift["drift_per_100m"] == pytest.approx(10.0)  # 0.1 m after 1 m: 10 m per 100 m
    assert drift["avg_drift_per_100m"] == pytest.approx(np.mean(0.01 * np.arange(count)) * 100)
    errors = axis_errors_cm(estimate.positions, reference.positions)
    assert (
        errors["err_x_cm"] == pytest.approx(np.mean(300 + 1.0 * np.arange(count))) and errors["err_y_cm"] == 0
    )


def test_association_by_timestamp_handles_gaps() -> None:
    reference = random_walk(10)
    estimate = Trajectory(
        np.array([0.0, 2.004, 5.0, 42.0]),
        reference.positions[[0, 2, 5, 0]],
        reference.quaternions[[0, 2, 5, 0]],
    )
    est_index, ref_index = associate(estimate, reference, 0.01)
    assert est_index.tolist() == [0, 1, 2] and ref_index.tolist() == [0, 2, 5]
    metrics = trajectory_metrics(estimate, reference, align="none")
    assert (
        metrics["matched"] == 3
        and metrics["localised_share"] == pytest.approx(0.3)
        and metrics["ate_rmse_m"] < 1e-9
    )


def test_positioning_report_groups_by_angle_and_altitude() -> None:
    truths = np.zeros((4, 3))
    estimates = [np.array([0.01, 0, 0]), None, np.array([0, 0.02, 0]), np.array([0, 0, -0.04])]
    report = positioning_report(
        estimates, truths, {"tilt_deg": [90, 90, 45, 45], "altitude_m": [5.0, 10.0, 5.0, 10.0]}
    )
    assert report["localised_share"] == 0.75
    assert report["err_x_cm"] == pytest.approx(1 / 3) and report["err_z_cm"] == pytest.approx(4 / 3)
    assert report["by_tilt_deg"]["90"]["localised"] == 1 and report["by_tilt_deg"]["90"][
        "err_x_cm"
    ] == pytest.approx(1.0)
    assert report["by_tilt_deg"]["45"]["err_3d_cm"] == pytest.approx(3.0)
    assert list(report["by_tilt_deg"]) == ["45", "90"] and list(report["by_altitude_m"]) == ["5", "10"]


evo = pytest.importorskip  # alias keeps the evo tests readable


@pytest.mark.parametrize("align", ["se3", "sim3", "none"])
def test_ate_matches_evo(align: str) -> None:
    evo_metrics = evo("evo.core.metrics")
    evo_trajectory = evo("evo.core.trajectory")
    reference = random_walk()
    estimate = transformed(
        perturbed(reference),
        Rotation.from_euler("y", 20, degrees=True).as_matrix(),
        np.array([1.0, 2, 3]),
        1.3,
    )
    ref = evo_trajectory.PoseTrajectory3D(
        reference.positions, reference.quaternions[:, [3, 0, 1, 2]], reference.timestamps
    )
    est = evo_trajectory.PoseTrajectory3D(
        estimate.positions, estimate.quaternions[:, [3, 0, 1, 2]], estimate.timestamps
    )
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = absolute_trajectory_error(estimate.positions, reference.positions, align)
    assert ours == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)


@pytest.mark.parametrize("delta", [1, 5])
def test_rpe_matches_evo(delta: int) -> None:
    evo_metrics = evo("evo.core.metrics")
    evo_trajectory = evo("evo.core.trajectory")
    reference = random_walk()
    estimate = perturbed(reference)
    ref = evo_trajectory.PoseTrajectory3D(
        reference.positions, reference.quaternions[:, [3, 0, 1, 2]], reference.timestamps
    )
    est = evo_trajectory.PoseTrajectory3D(
        estimate.positions, estimate.quaternions[:, [3, 0, 1, 2]], estimate.timestamps
    )
    trans, rot = relative_pose_error(estimate.matrices(), reference.matrices(), delta)
    for relation, ours in (
        (evo_metrics.PoseRelation.translation_part, trans),
        (evo_metrics.PoseRelation.rotation_angle_deg, rot),
    ):
        # Every overlapping pair (i, i + delta), as TUM's evaluate_rpe: evo's all_pairs mode.
        rpe = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
        rpe.process_data((ref, est))
        assert ours == pytest.approx(rpe.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6)


def test_vloc_metrics_trajectory_command(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    reference = random_walk(30)
    estimate = perturbed(reference, noise=0.02)
    write_tum(tmp_path / "ref.tum", reference)
    write_tum(tmp_path / "est.tum", estimate)
    assert (
        metrics_cli.main(
            [
                "trajectory",
                "--est",
                str(tmp_path / "est.tum"),
                "--ref",
                str(tmp_path / "ref.tum"),
                "--align",
                "none",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    for key in (
        "ate_rmse_m",
        "rpe_trans_m",
        "rpe_rot_deg",
        "avg_drift_m",
        "err_x_cm",
        "err_y_cm",
        "err_z_cm",
        "err_3d_cm",
    ):
        assert math.isfinite(result[key]), key
    assert result["ate_rmse_m"] == pytest.approx(
        absolute_trajectory_error(estimate.positions, reference.positions, "none"), rel=1e-6
    )
    (tmp_path / "bad.tum").write_text("0 1 2 3 0 0 0 1\n1 1 2 x 0 0 0 1\n")
    assert (
        metrics_cli.main(
            ["trajectory", "--est", str(tmp_path / "bad.tum"), "--ref", str(tmp_path / "ref.tum")]
        )
        == 2
    )
    assert "bad.tum:2" in capsys.readouterr().err


def test_drift_matches_evo_origin_alignment() -> None:
    """avg / final drift = evo's APE (translation) after align_origin; path length = evo's path_length."""
    evo_metrics = evo("evo.core.metrics")
    evo_trajectory = evo("evo.core.trajectory")
    reference = random_walk(80, seed=4)
    # A drifting estimate that also starts somewhere else: only the first-pose alignment may remove that.
    drifted = Trajectory(
        reference.timestamps,
        reference.positions + np.cumsum(np.random.default_rng(5).normal(0, 0.03, (80, 3)), axis=0),
        reference.quaternions,
    )
    estimate = transformed(drifted, Rotation.from_euler("z", 30, degrees=True).as_matrix(), np.array([4.0, -1, 2]))
    ref = evo_trajectory.PoseTrajectory3D(reference.positions, reference.quaternions[:, [3, 0, 1, 2]], reference.timestamps)
    est = evo_trajectory.PoseTrajectory3D(estimate.positions, estimate.quaternions[:, [3, 0, 1, 2]], estimate.timestamps)
    est.align_origin(ref)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    ours = trajectory_metrics(estimate, reference, align="se3")
    assert ours["avg_drift_cm"] == pytest.approx(100 * ape.get_statistic(evo_metrics.StatisticsType.mean), rel=1e-9)
    assert ours["avg_drift_m"] == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.mean), rel=1e-9)
    assert ours["final_drift_cm"] == pytest.approx(100 * ape.error[-1], rel=1e-9)
    assert ours["path_length_m"] == pytest.approx(ref.path_length, rel=1e-12) == path_length(reference.positions)
    assert ours["drift_per_100m"] == pytest.approx(100 * ape.error[-1] / ref.path_length, rel=1e-9)


def test_drift_uses_the_reference_time_order() -> None:
    reference = random_walk(20)
    estimate = perturbed(reference)
    shuffled = np.random.default_rng(0).permutation(20)
    shuffled_estimate = Trajectory(estimate.timestamps[shuffled], estimate.positions[shuffled], estimate.quaternions[shuffled])
    in_order, out_of_order = trajectory_metrics(estimate, reference), trajectory_metrics(shuffled_estimate, reference)
    for key in ("avg_drift_cm", "final_drift_cm", "path_length_m", "rpe_trans_m"):
        assert out_of_order[key] == pytest.approx(in_order[key], rel=1e-12), key


def _trajectory_command(*args: str) -> list[str]:
    return ["trajectory", *args]


def test_tum_against_kitti_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The issue's case: 160 poses at 40 Hz as TUM, the same flight as KITTI (line-index times)."""
    flight = random_walk(160)
    tum = Trajectory(flight.timestamps * 0.025, flight.positions, flight.quaternions)
    write_tum(tmp_path / "est.tum", tum)
    write_kitti(tmp_path / "ref.kitti", flight)
    assert trajectory_format(tmp_path / "est.tum") == "tum" and trajectory_format(tmp_path / "ref.kitti") == "kitti"
    code = metrics_cli.main(_trajectory_command("--est", str(tmp_path / "est.tum"), "--ref", str(tmp_path / "ref.kitti")))
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert "est.tum is TUM" in captured.err and "ref.kitti is KITTI" in captured.err
    # The library refuses the same pair on its own, by the share of matched timestamps (4 of 160 meet).
    with pytest.raises(InputError, match=r"est \(160 poses\) and ref \(160 poses\) share 4 timestamps.*at least 80"):
        trajectory_metrics(read_trajectory(tmp_path / "est.tum"), read_trajectory(tmp_path / "ref.kitti"), names=("est", "ref"))


def test_too_few_shared_timestamps_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    reference = random_walk(160)  # t = 0, 1, ..., 159 s
    estimate = Trajectory(reference.timestamps * 0.1, reference.positions, reference.quaternions)  # t = 0, 0.1, ... 15.9 s
    write_tum(tmp_path / "ref.tum", reference)
    write_tum(tmp_path / "est.tum", estimate)
    arguments = _trajectory_command("--est", str(tmp_path / "est.tum"), "--ref", str(tmp_path / "ref.tum"))
    assert metrics_cli.main(arguments) == 2
    error = capsys.readouterr().err
    assert "est.tum (160 poses)" in error and "ref.tum (160 poses)" in error and "share 16 timestamps" in error
    assert "at least 80" in error
    # The threshold is an option: 16 of 160 is enough at --min-matched 0.1.
    assert metrics_cli.main([*arguments, "--min-matched", "0.1"]) == 0
    assert json.loads(capsys.readouterr().out)["matched"] == 16
    assert metrics_cli.main([*arguments, "--min-matched", "1.5"]) == 2
    assert "--min-matched 1.5" in capsys.readouterr().err


def test_fewer_than_three_matches_are_refused_whatever_the_share() -> None:
    reference = random_walk(10)
    estimate = Trajectory(np.array([0.0, 1.0, 50.0, 60.0]), reference.positions[:4], reference.quaternions[:4])
    with pytest.raises(InputError, match="share 2 timestamps.*at least 3"):
        trajectory_metrics(estimate, reference, min_matched=0.0)
    two_poses = Trajectory(np.array([0.0, 1.0]), reference.positions[:2], reference.quaternions[:2])
    assert trajectory_metrics(two_poses, reference, align="none")["matched"] == 2  # all an estimate of 2 can match
