"""Trajectory and positioning errors: per-axis MAE in cm, ATE with Umeyama alignment, RPE, drift.

Keys follow DESIGN.md: positioning ``err_x_cm err_y_cm err_z_cm err_3d_cm`` and trajectory
``ate_rmse_m rpe_trans_m rpe_rot_deg avg_drift_m`` (+ ``drift_per_100m``). Definitions (the
same as evo's where evo has the metric):

- Poses are matched by timestamp (:func:`associate`) and taken in the reference's time order.
- ATE: RMSE of the position differences after aligning the estimate to the reference
  (Umeyama 1991: least-squares rotation + translation, ``sim3`` adds a scale).
- RPE over every overlapping frame pair (i, i + ``delta``) (TUM's evaluate_rpe; evo with
  ``--all_pairs``): E_i = (Q_i^-1 Q_{i+d})^-1 (P_i^-1 P_{i+d}) for the reference Q and
  estimate P; ``rpe_trans_m`` is the RMSE of |trans(E_i)|, ``rpe_rot_deg`` the RMSE of its angle.
- Drift (seed 000's Table III "average drift"): the estimate is moved rigidly so that its
  first matched pose coincides with the reference's, P'_i = (Q_0 P_0^-1) P_i (evo's
  ``align_origin``; the identity when the estimate starts at the true pose, as a VO seeded
  with it does), and nothing else is fitted. e_i = |c(P'_i) - c(Q_i)| is the camera-centre
  error of matched frame i. ``avg_drift_m`` / ``avg_drift_cm`` = mean of e_i over the matched
  frames; ``final_drift_cm`` = e at the last matched frame (the flight's end);
  ``path_length_m`` = the reference's arc length over the matched frames (sum of
  |c(Q_i+1) - c(Q_i)|, evo's ``path_length``); ``drift_per_100m`` = final drift / path
  length x 100 (metres of end-point error per 100 m flown, i.e. percent);
  ``avg_drift_per_100m`` = mean drift / path length x 100, likewise.
- per-axis errors are mean absolute differences of camera centres, in centimetres, over the
  frames that were localised; ``localised_share`` is localised frames / reference frames.

Refusals (:class:`InputError`, naming both trajectories and the counts): fewer matched poses
than ``min_matched`` x the estimate's poses (default half), or fewer than 3 (or fewer than the
estimate has, when it has under 3) -- e.g. a TUM file against a KITTI file, whose line-index
"timestamps" meet a few TUM times by chance. ``vloc-metrics trajectory`` also refuses two
files of different formats (:func:`vloc_runtime.formats.trajectory_format`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from vloc_runtime.errors import InputError
from vloc_runtime.formats import Trajectory

ALIGNMENTS = ("se3", "sim3", "none")
DEFAULT_MIN_MATCHED = 0.5  # share of the estimate's poses that must find a reference timestamp


def associate(
    estimate: Trajectory, reference: Trajectory, max_difference: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (estimate, reference) with timestamps within ``max_difference``, each reference used once."""
    if len(estimate) == 0 or len(reference) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    order = np.argsort(reference.timestamps)
    sorted_times = reference.timestamps[order]
    est_indices, ref_indices, taken = [], [], set()
    for index, stamp in enumerate(estimate.timestamps):
        position = int(np.searchsorted(sorted_times, stamp))
        best = None
        for candidate in (position - 1, position):
            if 0 <= candidate < len(sorted_times):
                difference = abs(sorted_times[candidate] - stamp)
                if difference <= max_difference and (best is None or difference < best[0]):
                    best = (difference, int(order[candidate]))
        if best is not None and best[1] not in taken:
            taken.add(best[1])
            est_indices.append(index)
            ref_indices.append(best[1])
    return np.asarray(est_indices, dtype=int), np.asarray(ref_indices, dtype=int)


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |target - (s R source + t)|^2 (Umeyama 1991)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(
            f"alignment needs two (N, 3) arrays of equal shape, got {source.shape} and {target.shape}"
        )
    if len(source) < 3:
        raise ValueError(f"alignment needs at least 3 matched poses, got {len(source)}")
    mean_source, mean_target = source.mean(axis=0), target.mean(axis=0)
    centred_source, centred_target = source - mean_source, target - mean_target
    covariance = centred_target.T @ centred_source / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1
    rotation = u @ sign @ vt
    variance = np.mean(np.sum(centred_source**2, axis=1))
    scale = float(np.trace(np.diag(singular) @ sign) / variance) if with_scale and variance > 0 else 1.0
    translation = mean_target - scale * rotation @ mean_source
    return rotation, translation, scale


def _aligned_positions(estimate: np.ndarray, reference: np.ndarray, align: str) -> np.ndarray:
    if align not in ALIGNMENTS:
        raise ValueError(f"align {align!r}: expected one of {', '.join(ALIGNMENTS)}")
    if align == "none":
        return estimate
    rotation, translation, scale = umeyama_alignment(estimate, reference, with_scale=align == "sim3")
    return scale * estimate @ rotation.T + translation


def absolute_trajectory_error(estimate: np.ndarray, reference: np.ndarray, align: str = "se3") -> float:
    """ATE RMSE (metres) of matched (N, 3) positions after the chosen alignment."""
    aligned = _aligned_positions(np.asarray(estimate, float), np.asarray(reference, float), align)
    return float(np.sqrt(np.mean(np.sum((aligned - reference) ** 2, axis=1))))


def _rotation_angle_deg(rotation: np.ndarray) -> float:
    cosine = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return math.degrees(math.acos(cosine))


def relative_pose_error(estimate: np.ndarray, reference: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """(RMSE translation m, RMSE rotation deg) over frame pairs ``delta`` apart; inputs are (N, 4, 4) poses."""
    estimate, reference = np.asarray(estimate, float), np.asarray(reference, float)
    if len(estimate) <= delta:
        return math.nan, math.nan
    translations, angles = [], []
    for i in range(len(estimate) - delta):
        reference_step = np.linalg.inv(reference[i]) @ reference[i + delta]
        estimate_step = np.linalg.inv(estimate[i]) @ estimate[i + delta]
        error = np.linalg.inv(reference_step) @ estimate_step
        translations.append(np.linalg.norm(error[:3, 3]))
        angles.append(_rotation_angle_deg(error[:3, :3]))
    return float(np.sqrt(np.mean(np.square(translations)))), float(np.sqrt(np.mean(np.square(angles))))


def drift_errors(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-frame camera-centre errors (m) after moving the estimate so its first pose coincides with the reference's."""
    estimate, reference = np.asarray(estimate, float), np.asarray(reference, float)
    if len(estimate) == 0:
        return np.zeros(0)
    correction = reference[0] @ np.linalg.inv(estimate[0])
    moved = np.einsum("ij,njk->nik", correction, estimate)
    return np.linalg.norm(moved[:, :3, 3] - reference[:, :3, 3], axis=1)


def average_drift(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Mean position error (m) after moving the estimate so its first pose coincides with the reference's."""
    errors = drift_errors(estimate, reference)
    return float(np.mean(errors)) if len(errors) else math.nan


def path_length(positions: np.ndarray) -> float:
    """Arc length (m) of an (N, 3) polyline."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1)))


def drift_metrics(estimate: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Seed 000's drift figures for matched (N, 4, 4) poses in time order (definitions in the module docstring)."""
    errors = drift_errors(estimate, reference)
    if len(errors) == 0:
        return {key: math.nan for key in ("avg_drift_m", "avg_drift_cm", "final_drift_cm", "path_length_m", "drift_per_100m", "avg_drift_per_100m")}
    length = path_length(np.asarray(reference, float)[:, :3, 3])
    mean, final = float(np.mean(errors)), float(errors[-1])
    return {
        "avg_drift_m": mean,
        "avg_drift_cm": mean * 100.0,
        "final_drift_cm": final * 100.0,
        "path_length_m": length,
        "drift_per_100m": final / length * 100.0 if length > 0 else math.nan,
        "avg_drift_per_100m": mean / length * 100.0 if length > 0 else math.nan,
    }


def required_matches(estimate_poses: int, min_matched: float = DEFAULT_MIN_MATCHED) -> int:
    """Matched poses needed: ``min_matched`` x the estimate's poses (rounded up), and at least min(3, poses)."""
    if not 0.0 <= min_matched <= 1.0:
        raise InputError(f"min_matched {min_matched}: expected a share of the estimate's poses in [0, 1]")
    return max(math.ceil(min_matched * estimate_poses - 1e-9), min(3, estimate_poses))


def trajectory_metrics(
    estimate: Trajectory,
    reference: Trajectory,
    align: str = "se3",
    delta: int = 1,
    max_time_difference: float = 0.01,
    min_matched: float = DEFAULT_MIN_MATCHED,
    names: tuple[str, str] = ("estimate", "reference"),
) -> dict[str, float]:
    """ATE, RPE, drift and per-axis errors for an estimate against a reference trajectory.

    Refuses (InputError) an estimate of which fewer than :func:`required_matches` poses find a
    reference timestamp within ``max_time_difference``; ``names`` name the two in the message.
    """
    est_index, ref_index = associate(estimate, reference, max_time_difference)
    matched = len(est_index)
    needed = required_matches(len(estimate), min_matched)
    if matched == 0 or matched < needed:
        raise InputError(
            f"{names[0]} ({len(estimate)} poses) and {names[1]} ({len(reference)} poses) share {matched} timestamps "
            f"within {max_time_difference} s; at least {needed} needed (min matched {min_matched:g} of the estimate's "
            "poses, and 3): check that both use the same time base and format"
        )
    order = np.argsort(reference.timestamps[ref_index], kind="stable")  # the reference's time order
    est_index, ref_index = est_index[order], ref_index[order]
    result: dict[str, float] = {
        "frames": len(reference),
        "matched": matched,
        "localised_share": matched / len(reference) if len(reference) else 0.0,
    }
    est_matrices = estimate.matrices()[est_index]
    ref_matrices = reference.matrices()[ref_index]
    est_positions, ref_positions = est_matrices[:, :3, 3], ref_matrices[:, :3, 3]
    result.update(axis_errors_cm(est_positions, ref_positions))
    if matched >= 3 or align == "none":
        result["ate_rmse_m"] = absolute_trajectory_error(est_positions, ref_positions, align)
    else:
        result["ate_rmse_m"] = math.nan
    result["rpe_trans_m"], result["rpe_rot_deg"] = relative_pose_error(est_matrices, ref_matrices, delta)
    result.update(drift_metrics(est_matrices, ref_matrices))
    result["align"] = align
    result["rpe_delta_frames"] = delta
    result["min_matched"] = min_matched
    return result


def axis_errors_cm(estimate: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Mean absolute error per axis and mean 3D error, in centimetres, of matched (N, 3) positions."""
    estimate, reference = (
        np.asarray(estimate, float).reshape(-1, 3),
        np.asarray(reference, float).reshape(-1, 3),
    )
    if len(estimate) == 0:
        return {"err_x_cm": math.nan, "err_y_cm": math.nan, "err_z_cm": math.nan, "err_3d_cm": math.nan}
    difference = (estimate - reference) * 100.0
    mae = np.mean(np.abs(difference), axis=0)
    return {
        "err_x_cm": float(mae[0]),
        "err_y_cm": float(mae[1]),
        "err_z_cm": float(mae[2]),
        "err_3d_cm": float(np.mean(np.linalg.norm(difference, axis=1))),
    }


def positioning_report(
    estimates: Sequence[np.ndarray | None],
    truths: np.ndarray,
    groups: Mapping[str, Sequence[object]] | None = None,
) -> dict:
    """Per-axis errors over localised frames plus the localised share, overall and per group value.

    ``estimates[i]`` is frame i's camera centre or None when it was not localised;
    ``groups`` maps a grouping name (``tilt_deg``) to one label per frame; each gets a
    ``by_<name>`` entry keyed by label.
    """
    truths = np.asarray(truths, dtype=np.float64).reshape(-1, 3)
    if len(estimates) != len(truths):
        raise ValueError(f"{len(estimates)} estimates but {len(truths)} true poses")

    def summarise(indices: Sequence[int]) -> dict:
        localised = [i for i in indices if estimates[i] is not None]
        errors = axis_errors_cm(
            np.array([estimates[i] for i in localised]).reshape(-1, 3), truths[list(localised)].reshape(-1, 3)
        )
        return {
            **errors,
            "frames": len(indices),
            "localised": len(localised),
            "localised_share": len(localised) / max(len(indices), 1),
        }

    report = summarise(range(len(truths)))
    for name, labels in (groups or {}).items():
        if len(labels) != len(truths):
            raise ValueError(f"group {name!r} has {len(labels)} labels for {len(truths)} frames")
        by_label: dict[str, list[int]] = {}
        for index, label in enumerate(labels):
            by_label.setdefault(_label_text(label), []).append(index)
        report[f"by_{name}"] = {
            label: summarise(indices)
            for label, indices in sorted(by_label.items(), key=lambda kv: _sort_key(kv[0]))
        }
    return report


def _label_text(label: object) -> str:
    if isinstance(label, float) and label.is_integer():
        return str(int(label))
    return str(label)


def _sort_key(label: str) -> tuple[int, float, str]:
    try:
        return (0, float(label), label)
    except ValueError:
        return (1, 0.0, label)


def json_safe(value):
    """NaN / inf (no pose, no error) as JSON null, so every reader can parse the file."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    return value
