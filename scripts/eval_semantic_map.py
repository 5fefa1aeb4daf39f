"""Evaluate ``vloc-runtime map`` against the synthetic world's truth, in one command.

    python scripts/eval_semantic_map.py --data datasets/seg3d --sequence test --model yolov5s_psp.onnx --out outputs/map_eval
    python scripts/eval_semantic_map.py --data datasets/flight3d --sequence figure8/learning --vo --out outputs/map_eval_f8

Sequences: a segmentation-preset split (``images/<split>``, ``depth/<split>``, ``masks/<split>``,
``poses/<split>.txt``) or a flight pass (``<trajectory>/<pass>/{images,depth,masks,poses.txt}``).

Maps are built with the runtime's mapper (same code as the command) over the sequence, from
ground-truth masks and, with ``--model``, from the model's predicted masks (run once, cached
as PNGs under OUT/predicted_masks), each with three pose sources: the ground-truth poses,
noisy poses (seeded, in the camera frame: a rotation exp(w), w drawn N(0, rot^2) per axis, and a
translation drawn N(0, trans^2) per axis, default 2 cm / 0.5 deg; on a flight pass a random
walk, each frame's error composed onto the previous one's; on a split of unrelated views a
fresh error per frame, ``--noise-model``), and with ``--vo`` the runtime's visual
odometry (``vloc_runtime.odometry``: started at the first true pose, metric scale from the
first true altitude, no alignment afterwards).

Metrics (DESIGN.md ``map`` keys, plus ``geometric_p95_m``):

- ``label_accuracy`` / ``map_miou``: per voxel, the map's label against the reference map
  (ground-truth masks, ground-truth poses), over the voxels both have; mIoU over the classes
  present in either.
- ``geometric_rmse_m`` / ``geometric_p95_m``: distance of every map point (voxel centroid)
  to the true surface, ``vloc_train.data.synth.structures.surface_distance`` of the world the
  dataset was rendered from (flat worlds: the ground plane).
- ``completeness``: share of the true surface voxels the map holds. The true surface as
  observed is every pixel with a valid ground-truth depth (within --max-depth, whatever its
  class), back-projected with the true poses (a pixel covers 1-5 cm at these ranges, finer
  than the voxels) and voxelised at the map's voxel size; a truth voxel counts when the map
  has the same voxel.

Fig. 4 of seed 003 (sky in the map): the synthetic depth has 0 (invalid) at the sky, so a map
that keeps the sky gets no sky points from it. A stereo or RGB-D sensor returns garbage
depth there instead; the comparison gives sky pixels a depth drawn uniformly from
[--sky-depth-min, --max-depth] (seeded) and builds the map with and without the sky
excluded: two top views and the number of sky points and voxels that would enter.

Writes OUT/metrics.json, OUT/report.md and OUT/top_view_*.png.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml
from vloc_runtime.errors import InputError
from vloc_runtime.formats import (
    CameraModel,
    atomic_write_bytes,
    atomic_write_text,
    read_camera_yaml,
    read_trajectory,
)
from vloc_runtime.images import list_images
from vloc_runtime.semantic_map import (
    DEFAULT_MAX_DEPTH_M,
    DEFAULT_VOXEL_SIZE_M,
    FrameFiles,
    FrameReader,
    FusedMap,
    MapClasses,
    SemanticMapper,
    fuse_frames,
    pair_frames,
    top_view,
    with_legend,
)

_SHORT = {"ground": "gt", "ground truth": "gt", "predicted": "pred", "noisy": "noisy", "visual": "vo"}
NOISE_TRANSLATION_M = 0.02
NOISE_ROTATION_DEG = 0.5


@dataclass
class Sequence:
    """Where one sequence of a vloc dataset keeps its files."""

    name: str
    root: Path
    images: Path
    depth: Path
    masks: Path
    poses: Path
    camera: Path
    dataset_yaml: Path
    sequential: bool  # a flight pass (frames in flight order) rather than independent views


def dataset_sequence(data: Path, name: str | None) -> Sequence:
    """The segmentation-preset split or flight pass ``name`` of the dataset at ``data``."""
    data = Path(data)
    if not (data / "camera.yaml").is_file():
        raise InputError(f"{data}: no camera.yaml (not a vloc dataset folder)")
    flight_passes = sorted(str(p.parent.relative_to(data)) for p in data.glob("*/*/images") if p.is_dir())
    if name is None:
        if (data / "images" / "test").is_dir():
            name = "test"
        else:
            raise InputError(f"{data}: name the sequence with --sequence (one of {', '.join(flight_passes) or 'none found'})")
    if (data / "images" / name).is_dir():
        return Sequence(name, data, data / "images" / name, data / "depth" / name, data / "masks" / name,
                        data / "poses" / f"{name}.txt", data / "camera.yaml", data / "dataset.yaml", False)
    if (data / name / "images").is_dir():
        folder = data / name
        return Sequence(name, data, folder / "images", folder / "depth", folder / "masks", folder / "poses.txt",
                        data / "camera.yaml", data / "dataset.yaml", True)
    splits = sorted(p.name for p in (data / "images").iterdir() if p.is_dir()) if (data / "images").is_dir() else []
    raise InputError(f"{data}: no sequence {name!r}; splits {splits or 'none'}, flight passes {flight_passes or 'none'}")


def dataset_classes(sequence: Sequence) -> tuple[list[str], list[list[int]], int | None]:
    record = yaml.safe_load(sequence.dataset_yaml.read_text()) if sequence.dataset_yaml.is_file() else {}
    names, palette = record.get("names"), record.get("palette")
    from vloc_train.data.synth import classes as synth_classes

    if not names:  # the synthetic world's class list
        names = list(synth_classes.CLASS_NAMES)
    if not palette and [str(n) for n in names] == list(synth_classes.CLASS_NAMES):  # flight sets name it without colours
        palette = [list(c) for c in synth_classes.PALETTE]
    return [str(n) for n in names], palette, record.get("ignore_index", 255)


def dataset_world(sequence: Sequence):
    """The synthetic world the dataset was rendered from (dataset.yaml ``world``), or None."""
    record = yaml.safe_load(sequence.dataset_yaml.read_text()) if sequence.dataset_yaml.is_file() else {}
    world = record.get("world") if isinstance(record, dict) else None
    if not world:
        return None
    from vloc_train.data.synth.world import WorldConfig, build_world

    return build_world(WorldConfig(seed=int(world["seed"]), extent_m=float(world["extent_m"]),
                                   resolution_m=float(world["resolution_m"]), structures=bool(world.get("structures", False))))


def surface_distances(world, points: np.ndarray) -> np.ndarray:
    """Distance of world points to the true surface (the world's solids and the ground)."""
    try:
        from vloc_train.data.synth.structures import surface_distance
    except ImportError:
        if getattr(world.config, "structures", False):
            raise InputError("this world has 3-D structures but vloc_train.data.synth.structures.surface_distance is missing") from None
        return np.abs(points[:, 2])
    return surface_distance(world, points)


# ---------------------------------------------------------------- poses


def _rotation(vector: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(vector, dtype=np.float64).reshape(3, 1))[0]


def noisy_poses(poses: np.ndarray, translation_m: float, rotation_deg: float, seed: int, walk: bool = True) -> np.ndarray:
    """Pose noise in the camera frame, seeded: noisy_k = true_k E_k.

    ``walk``: E_k = E_{k-1} dE_k (drift, for a flight's consecutive frames); otherwise E_k = dE_k
    (independent, for unrelated views). dE: rotation exp(w), w ~ N(0, rotation^2) per axis, and a
    translation ~ N(0, translation^2) per axis.
    """
    rng = np.random.default_rng(seed)
    error = np.eye(4)
    noisy = np.empty_like(poses)
    for index, pose in enumerate(poses):
        step = np.eye(4)
        step[:3, :3] = _rotation(rng.normal(0.0, math.radians(rotation_deg), 3))
        step[:3, 3] = rng.normal(0.0, translation_m, 3)
        error = error @ step if walk else step
        noisy[index] = pose @ error
    return noisy


def odometry_poses(camera: CameraModel, frames: list[FrameFiles], poses: np.ndarray, timestamps: np.ndarray
                   ) -> tuple[np.ndarray, dict]:
    """The runtime's visual odometry over the frames: first true pose and altitude given, nothing else."""
    from vloc_runtime.altitude import FixedAltitude
    from vloc_runtime.odometry import VisualOdometry

    odometry = VisualOdometry(camera, FixedAltitude(float(poses[0][2, 3])), initial_pose=poses[0])
    estimated, statuses = [], {}
    for frame, timestamp in zip(frames, timestamps):
        step = odometry.process(cv2.imread(str(frame.image), cv2.IMREAD_COLOR), float(timestamp))
        statuses[step.status] = statuses.get(step.status, 0) + 1
        estimated.append(odometry.pose)
    estimated = np.stack(estimated)
    errors = np.linalg.norm(estimated[:, :3, 3] - poses[:, :3, 3], axis=1)
    return estimated, {"statuses": statuses, "position_error_mean_m": float(errors.mean()),
                       "position_error_final_m": float(errors[-1])}


# ---------------------------------------------------------------- metrics


def label_scores(fused: FusedMap, reference: FusedMap, num_classes: int) -> dict:
    common, mine, theirs = np.intersect1d(fused.keys, reference.keys, assume_unique=True, return_indices=True)
    if len(common) == 0:
        return {"label_accuracy": None, "map_miou": None, "common_voxels": 0, "iou_per_class": {}}
    predicted, truth = fused.labels[mine], reference.labels[theirs]
    confusion = np.bincount(truth * num_classes + predicted, minlength=num_classes * num_classes).reshape(num_classes, -1)
    intersection = np.diag(confusion).astype(float)
    union = confusion.sum(0) + confusion.sum(1) - intersection
    present = union > 0
    iou = np.where(present, intersection / np.maximum(union, 1), np.nan)
    return {"label_accuracy": float((predicted == truth).mean()), "map_miou": float(np.nanmean(iou[present])),
            "common_voxels": int(len(common)), "iou_per_class": {int(c): float(iou[c]) for c in np.flatnonzero(present)}}


def geometric_scores(fused: FusedMap, world) -> dict:
    if world is None or len(fused) == 0:
        return {"geometric_rmse_m": None, "geometric_p95_m": None, "geometric_mean_m": None}
    distance = surface_distances(world, fused.centroids)
    return {"geometric_rmse_m": float(np.sqrt(np.mean(distance ** 2))), "geometric_p95_m": float(np.percentile(distance, 95)),
            "geometric_mean_m": float(distance.mean())}


def completeness(fused: FusedMap, truth_keys: np.ndarray) -> float | None:
    if len(truth_keys) == 0:
        return None
    return float(np.isin(truth_keys, fused.keys, assume_unique=True).mean())


# ---------------------------------------------------------------- builds


class SkyDepthReader:
    """FrameReader that gives sky pixels the garbage depth a stereo or RGB-D sensor reports there (Fig. 4)."""

    def __init__(self, reader: FrameReader, sky_id: int, low_m: float, high_m: float, seed: int):
        self.reader, self.sky_id, self.low, self.high, self.seed = reader, sky_id, low_m, high_m, seed

    def __call__(self, frame: FrameFiles):
        image, labels, depth = self.reader(frame)
        sky = labels == self.sky_id
        if sky.any():
            rng = np.random.default_rng([self.seed, frame.index])
            depth = depth.copy()
            depth[sky] = rng.uniform(self.low, self.high, int(sky.sum())).astype(np.float32)
        return image, labels, depth


def build(camera: CameraModel, classes: MapClasses, frames: list[FrameFiles], poses: np.ndarray, read, args,
          label: str) -> tuple[FusedMap, SemanticMapper, float]:
    mapper = SemanticMapper(camera, classes, args.voxel_size, args.max_depth)
    started = time.perf_counter()
    fused = fuse_frames(mapper, frames, poses, read, args.workers, label)
    return fused, mapper, time.perf_counter() - started


def write_png(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError(f"{path}: could not encode PNG")
    atomic_write_bytes(path, encoded.tobytes())


def predicted_masks(model: Path, frames: list[FrameFiles], out: Path, class_names: list[str]) -> tuple[Path, dict]:
    """Run the segmentation model once over the images; masks as PNGs (same stems) under ``out``."""
    from vloc_runtime.progress import progress
    from vloc_runtime.segmentation import Segmenter

    segmenter = Segmenter(model)
    if [n.lower() for n in segmenter.class_names] != [n.lower() for n in class_names]:
        raise InputError(f"{model}: classes {segmenter.class_names} differ from the dataset's {class_names}")
    out.mkdir(parents=True, exist_ok=True)
    seconds = 0.0
    for frame in progress(frames, "segmenting", minimum=2):
        image = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
        started = time.perf_counter()
        class_ids = segmenter(image).class_ids
        seconds += time.perf_counter() - started
        write_png(out / f"{frame.image.stem}.png", class_ids)
    return out, {"model": str(model), "input_size": list(segmenter.input_size), "segment_ms_mean": 1000 * seconds / len(frames)}


def _fmt(value, digits: int = 4) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def report_markdown(result: dict) -> str:
    voxel = result["settings"]["voxel_size_m"]
    lines = [f"# Semantic map evaluation: {result['data']} / {result['sequence']}", "",
             f"{result['frames']} frames, voxel {voxel} m, max depth {result['settings']['max_depth_m']} m, "
             f"excluded {', '.join(result['settings']['excluded_classes'])}; reference = ground-truth masks + ground-truth poses.", "",
             "| labels | poses | voxels | label_accuracy | map_miou | geometric_rmse_m | geometric_p95_m | RMSE / voxel | completeness |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for row in result["rows"]:
        rmse = row["geometric_rmse_m"]
        lines.append(f"| {row['labels']} | {row['poses']} | {row['voxels']} | {_fmt(row['label_accuracy'])} | {_fmt(row['map_miou'])} | "
                     f"{_fmt(rmse)} | {_fmt(row['geometric_p95_m'])} | {_fmt(rmse / voxel if rmse is not None else None, 2)} | "
                     f"{_fmt(row['completeness'])} |")
    sky = result["fig4"]
    lines += ["", "## Fig. 4: sky in the map", "",
              f"Sky pixels: {sky['sky_pixels']} (with a valid depth as rendered: {sky['sky_pixels_valid_depth_as_rendered']}). "
              f"With simulated sensor depth at the sky ({sky['simulated_sky_depth_m'][0]}-{sky['simulated_sky_depth_m'][1]} m): "
              f"{sky['sky_points_entering']} sky points would enter, {sky['sky_voxels']} sky voxels; they cover "
              f"{sky['top_view_cells_covered_by_sky']} top-view cells ({100 * sky['top_view_share_covered_by_sky']:.1f} % of the "
              f"cells the map covers). Top views: `{sky['top_view_with_sky']}`, `{sky['top_view_sky_excluded']}`.", ""]
    if result.get("vo"):
        lines += [f"VO: {json.dumps(result['vo'])}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--data", type=Path, required=True, help="vloc synthetic dataset (segmentation or flight preset)")
    parser.add_argument("--sequence", default=None, help="split (segmentation: test) or flight pass (e.g. figure8/learning)")
    parser.add_argument("--model", type=Path, default=None, help="segmentation ONNX whose predicted masks are mapped and scored")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--voxel-size", type=float, default=DEFAULT_VOXEL_SIZE_M)
    parser.add_argument("--max-depth", type=float, default=DEFAULT_MAX_DEPTH_M)
    parser.add_argument("--exclude", default=None, help="classes kept out (default: sky, person, animal)")
    parser.add_argument("--noise-translation", type=float, default=NOISE_TRANSLATION_M, help="random walk, m per frame per axis")
    parser.add_argument("--noise-rotation", type=float, default=NOISE_ROTATION_DEG, help="random walk, degrees per frame per axis")
    parser.add_argument("--noise-seed", type=int, default=0)
    parser.add_argument("--noise-model", choices=("auto", "walk", "independent"), default="auto",
                        help="walk: errors accumulate frame to frame; independent: a fresh error per frame "
                             "(auto: walk for flight passes, independent for a split's unrelated views)")
    parser.add_argument("--vo", action="store_true", help="also map with vloc_runtime.odometry poses (flight passes)")
    parser.add_argument("--sky-depth-min", type=float, default=5.0, help="Fig. 4: simulated sky depth lower bound, metres")
    parser.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (InputError, FileNotFoundError) as error:
        print(f"eval_semantic_map: error: {error}", file=sys.stderr)
        return 2


def run(args: argparse.Namespace) -> int:
    sequence = dataset_sequence(args.data, args.sequence)
    camera = read_camera_yaml(sequence.camera)
    names, palette, ignore = dataset_classes(sequence)
    exclude = None if args.exclude is None else ([] if args.exclude == "none" else args.exclude.split(","))
    classes = MapClasses.create(names, palette, exclude, ignore)
    trajectory = read_trajectory(sequence.poses)
    frames = pair_frames(list_images(sequence.images, error=InputError), sequence.depth, trajectory, sequence.poses, sequence.masks)
    true_poses = trajectory.matrices()
    if args.frames is not None:
        frames, true_poses = frames[: args.frames], true_poses[: args.frames]
    args.out.mkdir(parents=True, exist_ok=True)
    world = dataset_world(sequence)
    print(f"{sequence.name}: {len(frames)} frames, world {'with' if getattr(world, 'structures', None) is not None else 'without'} "
          "3-D structures", file=sys.stderr)

    walk = sequence.sequential if args.noise_model == "auto" else args.noise_model == "walk"
    noise_name = f"noisy ({args.noise_translation * 100:g} cm, {args.noise_rotation:g} deg {'walk' if walk else 'per frame'})"
    pose_sources = {"ground truth": true_poses,
                    noise_name: noisy_poses(true_poses, args.noise_translation, args.noise_rotation, args.noise_seed, walk)}
    vo_report = None
    if args.vo:
        if not sequence.sequential:
            raise InputError(f"{sequence.name}: --vo needs a flight pass (consecutive frames), not independent views")
        estimated, vo_report = odometry_poses(camera, frames, true_poses, trajectory.timestamps[: len(frames)])
        pose_sources["visual odometry"] = estimated
    gt_reader = FrameReader(camera, classes)
    label_sources = {"ground truth": gt_reader}
    segmentation = None
    if args.model is not None:
        masks, segmentation = predicted_masks(args.model, frames, args.out / "predicted_masks", names)
        predicted_frames = [FrameFiles(f.index, f.image, f.depth, masks / f"{f.image.stem}.png") for f in frames]
        pred_reader = FrameReader(camera, classes)
        label_sources = {"predicted": lambda frame: pred_reader(predicted_frames[frame.index]), **label_sources}

    # the true surface as observed: every valid-depth pixel, every class, true poses
    truth_map, _, _ = build(camera, classes.with_excluded([]), frames, true_poses, gt_reader, args, "truth surface")
    truth_keys = truth_map.keys
    reference, reference_mapper, reference_seconds = build(camera, classes, frames, true_poses, gt_reader, args, "reference")
    rows = []
    for pose_name, poses in pose_sources.items():
        for label_name, reader in label_sources.items():
            if pose_name == "ground truth" and label_name == "ground truth":
                fused, seconds = reference, reference_seconds
            else:
                fused, _, seconds = build(camera, classes, frames, poses, reader, args, f"{label_name} / {pose_name}")
            row = {"labels": label_name, "poses": pose_name, "voxels": len(fused), "map_seconds": round(seconds, 2),
                   **label_scores(fused, reference, len(names)), **geometric_scores(fused, world),
                   "completeness": completeness(fused, truth_keys)}
            row["iou_per_class"] = {names[c]: v for c, v in row["iou_per_class"].items()}
            slug = f"labels-{_SHORT[label_name]}_poses-{_SHORT[pose_name.split(' ')[0]]}"
            write_png(args.out / f"top_view_{slug}.png", with_legend(top_view(fused, classes.palette), names, classes.palette,
                                                                     sorted(set(fused.labels.tolist()))))
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("labels", "poses", "label_accuracy", "geometric_rmse_m", "completeness")}),
                  file=sys.stderr)

    fig4 = fig4_comparison(camera, classes, frames, true_poses, gt_reader, reference, args)
    primary = next(row for row in rows if row["poses"] == "ground truth" and row["labels"] == ("predicted" if args.model else "ground truth"))
    result = {
        "data": str(args.data), "sequence": sequence.name, "frames": len(frames),
        **{key: primary[key] for key in ("label_accuracy", "map_miou", "geometric_rmse_m", "geometric_p95_m", "completeness")},
        "primary_row": f"{primary['labels']} labels, {primary['poses']} poses",
        "rows": rows, "fig4": fig4, "vo": vo_report, "segmentation": segmentation,
        "truth_surface_voxels": int(len(truth_keys)), "reference_pixels": reference_mapper.statistics.as_dict(),
        "settings": {"voxel_size_m": args.voxel_size, "max_depth_m": args.max_depth,
                     "excluded_classes": [names[i] for i in sorted(classes.excluded)],
                     "noise": {"model": f"{'random walk' if walk else 'independent per frame'} in the camera frame",
                               "translation_m_per_axis": args.noise_translation,
                               "rotation_deg_per_axis": args.noise_rotation, "seed": args.noise_seed},
                     "world_structures": bool(getattr(world, "structures", None) is not None) if world is not None else None,
                     "truth": "vloc_train.data.synth.structures.surface_distance" if world is not None else None},
    }
    atomic_write_text(args.out / "metrics.json", json.dumps(result, indent=1) + "\n")
    atomic_write_text(args.out / "report.md", report_markdown(result))
    print(report_markdown(result))
    return 0


def fig4_comparison(camera, classes: MapClasses, frames, poses, reader: FrameReader, excluded_map: FusedMap, args) -> dict:
    sky_id = classes.sky_id
    if sky_id is None:
        return {"note": "the class list has no sky"}
    sky_pixels = valid_sky = 0
    for frame in frames:
        _, labels, depth = reader(frame)
        sky = labels == sky_id
        sky_pixels += int(sky.sum())
        valid_sky += int((sky & (depth > 0)).sum())
    keep_sky = classes.with_excluded(sorted(classes.excluded - {sky_id}))
    sky_reader = SkyDepthReader(reader, sky_id, args.sky_depth_min, args.max_depth, args.noise_seed)
    with_sky, mapper, _ = build(camera, keep_sky, frames, poses, sky_reader, args, "with sky")
    with_sky_path, without_path = args.out / "top_view_with_sky.png", args.out / "top_view_sky_excluded.png"
    shown = sorted(set(with_sky.labels.tolist()) | set(excluded_map.labels.tolist()))
    view_with = top_view(with_sky, classes.palette)
    write_png(with_sky_path, with_legend(view_with, classes.names, classes.palette, shown))
    write_png(without_path, with_legend(top_view(excluded_map, classes.palette), classes.names, classes.palette, shown))
    # top-view cells whose highest voxel is sky: the "shadows" over the roads in the paper's figure
    sky_colour = np.array(classes.palette[sky_id][::-1], np.uint8)
    background = (view_with == 255).all(axis=2)
    covered = int((view_with == sky_colour).all(axis=2).sum())
    return {"sky_pixels": sky_pixels, "sky_pixels_valid_depth_as_rendered": valid_sky,
            "simulated_sky_depth_m": [args.sky_depth_min, args.max_depth],
            "sky_points_entering": int(mapper.statistics.fused - excluded_map.observations.sum()),
            "sky_voxels": int((with_sky.labels == sky_id).sum()), "top_view_cells_covered_by_sky": covered,
            "top_view_share_covered_by_sky": covered / max(int((~background).sum()), 1),
            "top_view_with_sky": str(with_sky_path), "top_view_sky_excluded": str(without_path)}


if __name__ == "__main__":
    sys.exit(main())
