"""Loop correction on synthetic pose chains (no images): reset and the GTSAM pose graph against known truth."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from vloc_runtime.errors import InputError, MissingDependencyError
from vloc_runtime.loop_correction import (
    GraphNoise,
    LoopConstraint,
    PoseGraphCorrector,
    make_corrector,
)

pytest.importorskip("gtsam")


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


NADIR = np.diag([1.0, -1.0, -1.0])  # camera z looks down, x along the heading


def circle_truth(frames: int = 48, length_m: float = 24.0, altitude_m: float = 5.0) -> np.ndarray:
    """Camera-to-world poses every length/frames metres around a circle, heading along the tangent."""
    radius = length_m / (2 * np.pi)
    poses = []
    for index in range(frames):
        angle = 2 * np.pi * index / frames
        pose = np.eye(4)
        pose[:3, :3] = _yaw(angle + np.pi / 2) @ NADIR
        pose[:3, 3] = [radius * np.cos(angle), radius * np.sin(angle), altitude_m]
        poses.append(pose)
    return np.stack(poses)


def drifting_motions(truth: np.ndarray, seed: int = 0) -> list[np.ndarray]:
    """VO steps with a 4 % scale error, a 1.5 degree yaw bias a step and a little noise."""
    rng = np.random.default_rng(seed)
    motions = []
    for a, b in zip(truth[:-1], truth[1:]):
        motion = np.linalg.inv(a) @ b
        motion[:3, 3] *= 1.04
        motion[:3, 3] += rng.normal(0, 0.005, 3)
        # A yaw bias about the world vertical is a rotation about the nadir camera's optical axis.
        motion[:3, :3] = motion[:3, :3] @ _yaw(np.radians(1.5))
        motions.append(motion)
    return motions


def run_corrector(mode: str, truth: np.ndarray, motions, loops: dict[int, np.ndarray], noise=GraphNoise()) -> np.ndarray:
    corrector = make_corrector(mode, noise)
    poses = [corrector.start(truth[0])]
    for frame, motion in enumerate(motions, start=1):
        pose = corrector.add_odometry(motion)
        if frame in loops:
            pose = corrector.add_loop(LoopConstraint(frame, frame, loops[frame], np.eye(4)))
        poses.append(pose)
    return np.stack(poses)


def average_drift_m(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)))


def true_loops(truth: np.ndarray, every: int = 2, start: int = 4, seed: int = 1) -> dict[int, np.ndarray]:
    rng = np.random.default_rng(seed)
    loops = {}
    for frame in range(start, len(truth), every):
        pose = truth[frame].copy()
        pose[:3, 3] += rng.normal(0, 0.01, 3)
        loops[frame] = pose
    return loops


@pytest.fixture(scope="module")
def chain():
    truth = circle_truth()
    return truth, drifting_motions(truth)


def test_none_integrates_the_odometry(chain) -> None:
    truth, motions = chain
    poses = run_corrector("none", truth, motions, true_loops(truth))
    expected = truth[0].copy()
    for motion in motions:
        expected = expected @ motion
    np.testing.assert_allclose(poses[-1], expected, atol=1e-9)
    assert average_drift_m(poses, truth) > 0.5  # the drifting chain really drifts


@pytest.mark.parametrize("mode", ["reset", "graph"])
def test_loops_reduce_drift(chain, mode: str) -> None:
    truth, motions = chain
    vo = average_drift_m(run_corrector("none", truth, motions, {}), truth)
    corrected = run_corrector(mode, truth, motions, true_loops(truth))
    assert average_drift_m(corrected, truth) < vo / 5
    # Right after a loop the pose is within a few centimetres of the truth.
    assert np.linalg.norm(corrected[30, :3, 3] - truth[30, :3, 3]) < 0.05


def test_reset_snaps_to_the_measured_pose(chain) -> None:
    truth, motions = chain
    loops = true_loops(truth)
    poses = run_corrector("reset", truth, motions, loops)
    np.testing.assert_allclose(poses[10], loops[10], atol=1e-12)
    np.testing.assert_allclose(poses[11], loops[10] @ motions[10], atol=1e-12)


def test_measured_pose_composes_the_verified_relative_pose() -> None:
    keyframe = circle_truth()[5]
    relative = np.eye(4)
    relative[:3, 3] = [0.1, -0.2, 0.0]
    assert np.allclose(LoopConstraint(3, 5, keyframe, relative).measured_pose, keyframe @ relative)
    unverified = LoopConstraint(3, 5, keyframe)
    assert not unverified.verified and np.allclose(unverified.measured_pose, keyframe)


def test_false_loop_does_not_make_the_graph_worse_than_vo(chain) -> None:
    truth, motions = chain
    vo = run_corrector("none", truth, motions, {})
    loops = true_loops(truth)
    clean = run_corrector("graph", truth, motions, loops)
    wrong = dict(loops)
    wrong[20] = truth[44].copy()  # a keyframe on the other side of the circle, about 7 m away
    poisoned = run_corrector("graph", truth, motions, wrong)
    assert average_drift_m(poisoned, truth) < average_drift_m(vo, truth)
    # The robust kernel all but ignores it: the pose at the false loop stays where the odometry put it.
    assert np.linalg.norm(poisoned[20, :3, 3] - truth[20, :3, 3]) < 0.15
    assert average_drift_m(poisoned, truth) < average_drift_m(clean, truth) + 0.02
    # Without the robust kernel the same false loop drags the trajectory far away.
    plain = run_corrector("graph", truth, motions, wrong, GraphNoise(robust="none"))
    assert np.linalg.norm(plain[20, :3, 3] - truth[20, :3, 3]) > 1.0
    # And reset follows it blindly (what the verification step protects it from).
    reset = run_corrector("reset", truth, motions, wrong)
    assert np.linalg.norm(reset[20, :3, 3] - truth[20, :3, 3]) > 5.0


def test_graph_is_online(chain) -> None:
    """The pose reported for frame t is the same whether or not later frames exist."""
    truth, motions = chain
    loops = true_loops(truth)
    full = run_corrector("graph", truth, motions, loops)
    short = run_corrector("graph", truth[:21], motions[:20], {k: v for k, v in loops.items() if k <= 20})
    np.testing.assert_allclose(full[:21], short, atol=1e-9)


def test_degenerate_steps_are_weak_factors(chain) -> None:
    truth, motions = chain
    corrector = PoseGraphCorrector()
    corrector.start(truth[0])
    corrector.add_odometry(motions[0])
    # A degenerate step that integrated no motion (the VO held its pose).
    corrector.add_odometry(np.eye(4), reliable=False)
    pose = corrector.add_loop(LoopConstraint(2, 2, truth[2], np.eye(4)))
    # The weak factor yields to the loop; a reliable "no motion" factor would have kept it half a metre off.
    assert np.linalg.norm(pose[:3, 3] - truth[2, :3, 3]) < 0.02


def test_errors() -> None:
    with pytest.raises(InputError, match="correction 'snap'"):
        make_corrector("snap")
    with pytest.raises(InputError, match="before start"):
        make_corrector("reset").add_odometry(np.eye(4))
    with pytest.raises(InputError, match="robust kernel"):
        PoseGraphCorrector(GraphNoise(robust="tukeyy"))
    corrector = make_corrector("reset")
    corrector.start(np.eye(4))
    with pytest.raises(InputError, match="4x4"):
        corrector.add_odometry(np.eye(3))
    with pytest.raises(InputError, match="frame 7 arrived at frame 0"):
        corrector.add_loop(LoopConstraint(7, 0, np.eye(4)))


def test_missing_gtsam_names_the_extra(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "gtsam", None)
    with pytest.raises(MissingDependencyError, match=r"pip install vloc-runtime\[graph\]"):
        make_corrector("graph")
