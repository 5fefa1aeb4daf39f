"""``vloc-runtime map``: a dense semantic point cloud from segmented images, depth and camera poses (seed 003).

Every pixel with a usable depth is undistorted, back-projected (X = (u - cx) Z / fx,
Y = (v - cy) Z / fy, Z the depth along the optical axis), moved into the world by its frame's
camera-to-world pose and fused into a voxel grid. A voxel's label is the majority vote of the
class ids that fell into it (ties: the lower id), its point the centroid, its colour the mean.
Sky, invalid depth (0), depth beyond --max-depth and the dynamic classes never enter the map.

Inputs: --images (sorted by file name), --depth (uint16 PNGs with the same stems, --depth-scale
metres per unit, 0 = invalid), --poses (TUM or KITTI, one camera-to-world pose per image in
sorted file-name order), --camera (OpenCV YAML), and either --model (a segmentation ONNX, as
``vloc-runtime segment``) or --labels (class-id PNGs with the same stems; class names from
--classes, default the dataset.yaml above the labels folder). Files that disagree (sizes,
a missing depth or mask, a pose count, a depth PNG that is not uint16, class ids beyond the
class list) are refused with the file named.

Writes, under --out: ``map.ply`` (binary PLY, one vertex per voxel: x y z red green blue label),
``top_view.png`` (orthographic, north up, class colours, the highest voxel of each cell wins;
legend on the right) and ``class_counts.json`` (voxels per class, pixel fates, settings).

Examples::

    vloc-runtime map --labels datasets/seg/masks/test --camera datasets/seg/camera.yaml \\
        --images datasets/seg/images/test --depth datasets/seg/depth/test --poses datasets/seg/poses/test.txt --out map_gt
    vloc-runtime map --model yolov5s_psp.onnx --camera camera.yaml --images DIR --depth DIR --poses poses.txt \\
        --out map_pred --voxel-size 0.05 --exclude sky,person,animal,car
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from vloc_runtime.errors import InputError, MissingDependencyError
from vloc_runtime.formats import (
    FormatError,
    atomic_write_bytes,
    atomic_write_text,
    read_camera_yaml,
    read_trajectory,
)
from vloc_runtime.images import list_images
from vloc_runtime.pointcloud import write_ply
from vloc_runtime.semantic_map import (
    DEFAULT_DEPTH_SCALE,
    DEFAULT_EXCLUDED,
    DEFAULT_MAX_DEPTH_M,
    DEFAULT_VOXEL_SIZE_M,
    FrameReader,
    FusedMap,
    MapClasses,
    SemanticMapper,
    fuse_frames,
    pair_frames,
    top_view,
    with_legend,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", type=Path, help="segmentation ONNX (vloc_task = segment) that labels every image")
    source.add_argument("--labels", type=Path, help="folder of class-id PNGs (same stems as the images) instead of a model")
    parser.add_argument("--classes", type=Path, default=None,
                        help="with --labels: dataset YAML ('names', 'palette', 'ignore_index') or a text file, one class a line "
                             "(default: dataset.yaml in a parent folder of --labels)")
    parser.add_argument("--camera", required=True, type=Path, help="OpenCV FileStorage camera YAML (intrinsics + distortion)")
    parser.add_argument("--images", required=True, type=Path, help="folder of images, mapped in sorted file-name order")
    parser.add_argument("--depth", required=True, type=Path, help="folder of uint16 depth PNGs along the optical axis, same stems")
    parser.add_argument("--poses", required=True, type=Path, help="camera-to-world poses (TUM or KITTI), one per image in order")
    parser.add_argument("--out", required=True, type=Path, help="output folder (map.ply, top_view.png, class_counts.json)")
    parser.add_argument("--voxel-size", type=float, default=DEFAULT_VOXEL_SIZE_M, help=f"voxel edge in metres (default {DEFAULT_VOXEL_SIZE_M})")
    parser.add_argument("--max-depth", type=float, default=DEFAULT_MAX_DEPTH_M,
                        help=f"drop pixels farther than this many metres along the optical axis (default {DEFAULT_MAX_DEPTH_M})")
    parser.add_argument("--depth-scale", type=float, default=DEFAULT_DEPTH_SCALE,
                        help=f"metres per depth-PNG unit (default {DEFAULT_DEPTH_SCALE}: millimetres)")
    parser.add_argument("--exclude", default=None,
                        help=f"comma-separated class names kept out of the map, or 'none' (default: {','.join(DEFAULT_EXCLUDED)} "
                             "where the class list has them)")
    parser.add_argument("--pixel-step", type=int, default=1, help="use every N-th pixel in each direction (default 1: all)")
    parser.add_argument("--workers", type=int, default=2, help="threads reading and back-projecting frames (default 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def read_class_file(path: Path) -> tuple[list[str], list[list[int]] | None, int | None]:
    """Class names, palette (RGB, or None) and ignore index (None when not declared) from a dataset YAML or a text list."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: class list not found")
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise MissingDependencyError(f"{path}: reading a YAML class list needs PyYAML (pip install pyyaml), "
                                         "or give a text file with one class name a line") from None
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as error:
            raise FormatError(path, f"not valid YAML ({error})") from None
        names = data.get("names") if isinstance(data, dict) else None
        if isinstance(names, dict):
            names = [names[key] for key in sorted(names, key=int)]
        if not isinstance(names, list) or not names:
            raise FormatError(path, "expected a 'names' list (or id: name mapping) of class names")
        palette = data.get("palette")
        if palette is not None and not (isinstance(palette, list) and all(isinstance(c, list) and len(c) >= 3 for c in palette)):
            raise FormatError(path, "field palette: expected a list of [r, g, b] colours")
        ignore = data.get("ignore_index")
        return [str(n) for n in names], palette, (int(ignore) if ignore is not None else None)
    names = [line.split("#", 1)[0].strip() for line in path.read_text().splitlines()]
    names = [name for name in names if name]
    if not names:
        raise FormatError(path, "no class names (one a line expected)")
    return names, None, None


def _find_dataset_yaml(labels: Path) -> Path:
    for folder in [labels, *labels.resolve().parents][:4]:
        candidate = folder / "dataset.yaml"
        if candidate.is_file():
            return candidate
    raise InputError(f"{labels}: no dataset.yaml in it or its parent folders; name the class list with --classes")


def parse_exclude(value: str | None) -> list[str] | None:
    if value is None:
        return None
    if value.strip().lower() == "none":
        return []
    names = [name.strip() for name in value.split(",") if name.strip()]
    if not names:
        raise InputError("--exclude: give class names separated by commas, or 'none'")
    return names


def write_map_outputs(out: Path, fused: FusedMap, classes: MapClasses, mapper: SemanticMapper, settings: dict) -> dict:
    """map.ply, top_view.png and class_counts.json under ``out``; returns the class_counts.json content."""
    out.mkdir(parents=True, exist_ok=True)
    comments = [f"vloc semantic map: voxel_size_m {fused.voxel_size}", "frame: world, metres; one vertex per voxel (centroid)"]
    write_ply(out / "map.ply", fused.point_cloud(classes.names, comments))
    counts = fused.class_counts(classes.names)
    shown = [index for index, name in enumerate(classes.names) if counts[name]]
    image = with_legend(top_view(fused, classes.palette), classes.names, classes.palette, shown)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise InputError(f"{out / 'top_view.png'}: could not encode PNG")
    atomic_write_bytes(out / "top_view.png", encoded.tobytes())
    summary = {
        "voxels": len(fused),
        "voxels_per_class": counts,
        "frames": mapper.frames,
        "pixels": mapper.statistics.as_dict(),
        "voxel_size_m": fused.voxel_size,
        "max_depth_m": mapper.max_depth_m,
        "excluded_classes": [classes.names[i] for i in sorted(classes.excluded)],
        "label_fusion": "majority vote per voxel (ties: lower class id)",
        **settings,
    }
    atomic_write_text(out / "class_counts.json", json.dumps(summary, indent=1) + "\n")
    return summary


def run(args: argparse.Namespace) -> int:
    camera = read_camera_yaml(args.camera)
    exclude = parse_exclude(args.exclude)
    segment = None
    if args.model is not None:
        from vloc_runtime.segmentation import Segmenter

        segmenter = Segmenter(args.model)
        if segmenter.seg_output is None:
            raise InputError(f"{args.model}: the model has no segmentation output (seg_logits / seg_class_ids)")
        classes = MapClasses.create(segmenter.class_names, segmenter.palette or None, exclude, segmenter.ignore_index)

        def segment(image: np.ndarray) -> np.ndarray:
            return segmenter(image).class_ids

        source = {"labels_from": f"model {args.model}"}
    else:
        class_file = args.classes or _find_dataset_yaml(args.labels)
        names, palette, ignore = read_class_file(class_file)
        classes = MapClasses.create(names, palette, exclude, 255 if ignore is None else ignore)
        source = {"labels_from": f"masks {args.labels}", "classes_file": str(class_file)}
    trajectory = read_trajectory(args.poses)
    frames = pair_frames(list_images(args.images, error=InputError), args.depth, trajectory, args.poses, args.labels)
    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    mapper = SemanticMapper(camera, classes, args.voxel_size, args.max_depth, args.pixel_step)
    reader = FrameReader(camera, classes, args.depth_scale, segment)
    started = time.perf_counter()
    fused = fuse_frames(mapper, frames, trajectory.matrices(), reader, args.workers, None if args.quiet else "mapping")
    seconds = time.perf_counter() - started
    summary = write_map_outputs(args.out, fused, classes, mapper, {**source, "seconds": round(seconds, 3)})
    print(f"mapped {summary['frames']} frames into {summary['voxels']} voxels of {args.voxel_size} m "
          f"({summary['frames'] / max(seconds, 1e-9):.1f} frames/s) -> {args.out}", file=sys.stderr)
    return 0
