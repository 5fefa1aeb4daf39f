#!/usr/bin/env python
"""One run, one table: positioning error of oracle boxes, YOLOv8nPnP and Lightv8nPnP on a markers split.

Example::

    python scripts/positioning_table.py --data datasets/markers --split test \\
        --detector YOLOv8nPnP=outputs/detect/yolov8n/.../yolov8n.onnx \\
        --detector Lightv8nPnP=outputs/detect/lightv8n/.../lightv8n.onnx --out outputs/positioning_table

Rows (every one on the same images, camera.yaml and markers.csv):

- ``oracle boxes / box-centre``: ground-truth boxes, marker centre = box centre (the
  paper's keypoint); isolates the geometry from the detector.
- ``oracle boxes / refined``: ground-truth boxes, corners fitted inside each box.
- ``oracle corners``: the labelled corners themselves (the floor set by PnP and labels).
- ``jittered boxes N%``: ground-truth boxes with each edge moved by Gaussian noise of N %
  of the box size (``--box-jitter``), a stand-in for a detector's box imprecision.
- for each ``--detector NAME=FILE``: its boxes with box-centre and with refined keypoints (marker ids
  read from the printed bits: the dataset's marker_patterns.json, else the synthetic world's code
  book), and refined with the detector's classes as ids.

Per row: mean absolute error per axis (cm, as seed 002 Tables 8-9), mean 3D error, the
share of frames localised and of the localisable frames localised (at least 4 markers whole
in view in the labels), the failures by status (JSON: all, localisable, others), overall
and per camera angle and altitude (from
``meta/<split>.csv``). Writes ``table.md``, ``table.json``, one ``trajectory.tum`` per row
and ``positions.png`` (estimated vs true X, Y, Z, like the paper's Fig. 7). The JSON
records each detector file's ``exported_from`` metadata, i.e. which checkpoint made it.
With ``--generate`` a missing dataset is generated first (``vloc-data generate markers``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from vloc_runtime.formats import (
    Trajectory,
    atomic_write_text,
    read_camera_yaml,
    read_markers_csv,
    read_trajectory,
    write_tum,
)
from vloc_runtime.marker_observations import localisable_mask
from vloc_runtime.positioning import (
    MarkerObservation,
    MarkerPositioner,
    PoseEstimate,
    localisation_rates,
    observations_from_detections,
    read_marker_labels,
)
from vloc_runtime.progress import progress
from vloc_runtime.trajectory_metrics import json_safe, positioning_report

from vloc_train.data.synth.markers import dataset_patterns

sys.path.insert(0, str(Path(__file__).resolve().parent))
from plot_positioning import plot_positions  # noqa: E402


def _read_groups(path: Path, images: list[Path]) -> dict[str, list[object]]:
    from vloc_runtime.commands.pnp import dataset_altitude_levels, read_groups

    return read_groups(path, images, dataset_altitude_levels(images[0].parent)) if path.is_file() else {}


def _trajectory(estimates: list[PoseEstimate]) -> Trajectory:
    localised = [i for i, e in enumerate(estimates) if e.ok]
    return Trajectory(
        np.array(localised, dtype=float),
        np.array([estimates[i].position for i in localised]).reshape(-1, 3),
        np.array([estimates[i].quaternion for i in localised]).reshape(-1, 4),
    )


def run_rows(
    data: Path,
    split: str,
    detectors: dict[str, Path],
    limit: int | None = None,
    box_jitter: tuple[float, ...] = (),
    low_score: float | None = None,
) -> dict:
    """Every row over the same frames. ``box_jitter``: extra rows with ground-truth boxes whose
    edges are moved by Gaussian noise of that fraction of the box size (a detector's imprecision).
    ``low_score``: an extra refined row per detector with its boxes down to that score, those
    under the model's threshold counted only where their printed bits are read."""
    camera = read_camera_yaml(data / "camera.yaml")
    markers = read_markers_csv(data / "markers.csv")
    images = sorted((data / "images" / split).glob("*.png"))[:limit]
    if not images:
        raise SystemExit(f"{data / 'images' / split}: no images")
    truth = read_trajectory(data / "poses" / f"{split}.txt")
    if len(truth) < len(images):
        raise SystemExit(f"{data}/poses/{split}.txt: {len(truth)} poses for {len(images)} images")
    true_positions = truth.positions[: len(images)]
    # Localisable: at least 4 markers whole in view (all 5 keypoints visible in the labels).
    localisable = localisable_mask([data / "labels" / split / f"{p.stem}.txt" for p in images])
    groups = _read_groups(data / "meta" / f"{split}.csv", images)
    patterns = dataset_patterns(data)
    positioners = {
        mode: MarkerPositioner(camera, markers, mode, patterns=patterns)
        for mode in ("box-centre", "refined", "label-corners")
    }
    # Refined detector rows twice: marker ids read from the bits, and the detector's classes as ids.
    detector_modes = ["box-centre", "refined", "refined, detector ids"]
    positioners["refined, detector ids"] = MarkerPositioner(camera, markers, "refined", patterns=patterns, identify_markers=False)

    rows: dict[str, list[PoseEstimate]] = {
        "oracle boxes / box-centre": [],
        "oracle boxes / refined": [],
        "oracle corners": [],
    }
    sources: dict[str, dict] = {name: {"source": "ground-truth labels"} for name in rows}
    jitter_rng = np.random.default_rng(0)
    for sigma in box_jitter:
        for mode in ("box-centre", "refined"):
            name = f"jittered boxes {100 * sigma:g}% / {mode}"
            rows[name] = []
            sources[name] = {"source": f"ground-truth boxes, edges moved by N(0, {sigma:g} x size)"}
    pipelines = {}
    thresholds: dict[str, float] = {}
    if detectors:
        from vloc_runtime.detection import Detector
        from vloc_runtime.model import load_onnx

        for name, path in detectors.items():
            model = load_onnx(path, "detect")
            # One network run per frame at the lowest threshold any row needs; the rows at the model's
            # threshold take the boxes above it (NMS keeps the same ones: a weaker box never suppresses).
            pipelines[name] = Detector(model, conf_threshold=low_score)
            thresholds[name] = Detector(model).conf_threshold
            if low_score is not None:
                faint = f"refined, boxes down to {low_score:g} if bits read"
                positioners[faint] = MarkerPositioner(camera, markers, "refined", patterns=patterns,
                                                      verified_below_score=thresholds[name])  # fmt: skip
                if faint not in detector_modes:
                    detector_modes.append(faint)
            for mode in detector_modes:
                rows[f"{name} / {mode}"] = []
                sources[f"{name} / {mode}"] = {
                    "source": str(path),
                    "exported_from": model.metadata.get("exported_from"),
                }
    for path in progress(images, "positioning", minimum=1):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        labels = read_marker_labels(
            data / "labels" / split / f"{path.stem}.txt", camera.image_width, camera.image_height
        )
        rows["oracle boxes / box-centre"].append(positioners["box-centre"].estimate(labels, image))
        rows["oracle boxes / refined"].append(positioners["refined"].estimate(labels, image))
        with_corners = [o for o in labels if o.keypoints is not None]
        rows["oracle corners"].append(positioners["label-corners"].estimate(with_corners, image))
        for sigma in box_jitter:
            jittered = []
            for observation in labels:
                box = np.asarray(observation.box_xyxy, dtype=float)
                size = np.tile(box[2:] - box[:2], 2)
                jittered.append(
                    MarkerObservation(observation.marker_id, box + jitter_rng.normal(0, sigma, 4) * size)
                )
            for mode in ("box-centre", "refined"):
                rows[f"jittered boxes {100 * sigma:g}% / {mode}"].append(
                    positioners[mode].estimate(jittered, image)
                )
        for name, detector in pipelines.items():
            found = detector(image)
            every = observations_from_detections(found.boxes_xyxy, found.scores, found.class_ids)
            confident = [o for o in every if o.score > thresholds[name]]
            for mode in detector_modes:
                observations = every if mode.startswith("refined, boxes down to") else confident
                rows[f"{name} / {mode}"].append(positioners[mode].estimate(observations, image))
    results = {}
    for name, estimates in rows.items():
        report = positioning_report([e.position if e.ok else None for e in estimates], true_positions, groups)
        rates = localisation_rates(estimates, localisable)
        results[name] = {**report, **sources[name], **{k: v for k, v in rates.items() if k not in report}}
    return {"data": str(data), "split": split, "frames": len(images), "rows": results,
            "_estimates": rows, "_truth": Trajectory(np.arange(len(images), dtype=float), true_positions, truth.quaternions[: len(images)])}  # fmt: skip


def _cell(value: float) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.2f}"


def markdown(result: dict) -> str:
    lines = [
        f"Positioning on `{result['data']}` split `{result['split']}` ({result['frames']} frames). "
        "Mean absolute error per axis over localised frames (cm); paper goal < 5.5 cm per axis, ours < 2 cm with Lightv8n.",
        "",
        "| row | X (cm) | Y (cm) | Z (cm) | 3D (cm) | localised | localisable localised | failures (localisable) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, row in result["rows"].items():
        localisable = ""
        if row.get("localisable_frames"):
            localisable = (f"{100 * row['localised_share_localisable']:.1f}% "
                           f"({row['localised_localisable']}/{row['localisable_frames']})")  # fmt: skip
        failures = ", ".join(f"{k} {v}" for k, v in row.get("status_counts_localisable", {}).items() if k != "ok") or "-"
        lines.append(f"| {name} | {_cell(row['err_x_cm'])} | {_cell(row['err_y_cm'])} | {_cell(row['err_z_cm'])} | "
                     f"{_cell(row['err_3d_cm'])} | {100 * row['localised_share']:.1f}% | {localisable} | {failures} |")  # fmt: skip
    for group, title in (("by_tilt_deg", "camera angle (deg)"), ("by_altitude_m", "altitude (m)")):
        first = next(iter(result["rows"].values()))
        if group not in first:
            continue
        labels = list(first[group])
        lines += ["", f"3D error (cm) / localised share by {title}", "",
                  "| row | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]  # fmt: skip
        for name, row in result["rows"].items():
            cells = [
                f"{_cell(row[group][label]['err_3d_cm'])} / {100 * row[group][label]['localised_share']:.0f}%"
                for label in labels
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += [
            "",
            f"X / Y / Z (cm) by {title}",
            "",
            "| row | " + " | ".join(labels) + " |",
            "|---|" + "---|" * len(labels),
        ]
        for name, row in result["rows"].items():
            cells = [
                "/".join(_cell(row[group][label][f"err_{axis}_cm"]) for axis in "xyz") for label in labels
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    sources = {
        name: row.get("exported_from") for name, row in result["rows"].items() if row.get("exported_from")
    }
    if sources:
        lines += ["", "Detector files:"] + [
            f"- {name}: {result['rows'][name]['source']} (exported_from {value})"
            for name, value in sources.items()
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=Path("datasets/markers"), help="markers dataset folder")
    parser.add_argument("--split", default="test")
    parser.add_argument(
        "--detector", action="append", default=[], metavar="NAME=FILE.onnx", help="detector row, repeatable"
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/positioning_table"))
    parser.add_argument(
        "--box-jitter",
        type=float,
        nargs="*",
        default=[0.05, 0.1],
        help="extra rows: ground-truth boxes with edge noise of these fractions of the size (default 0.05 0.1)",
    )
    parser.add_argument("--limit", type=int, help="only the first N images (quick checks)")
    parser.add_argument("--low-score", type=float, metavar="S",
                        help="extra refined row per detector: boxes down to score S, those under the model's threshold "
                        "counted only where their printed bits are read (vloc-runtime pnp --low-score)")  # fmt: skip
    parser.add_argument(
        "--generate", action="store_true", help="generate the markers dataset first if --data is missing"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for --generate")
    parser.add_argument(
        "--size", default="small", choices=("small", "paper"), help="dataset size for --generate"
    )
    args = parser.parse_args(argv)
    if not (args.data / "dataset.yaml").is_file():
        if not args.generate:
            parser.error(
                f"{args.data}: no markers dataset; pass --generate or run `vloc-data generate markers --out {args.data}`"
            )
        from vloc_train.data.synth import generate

        generate("markers", args.data, seed=args.seed, size=args.size)
    detectors = {}
    for item in args.detector:
        name, separator, path = item.partition("=")
        if not separator:
            parser.error(f"--detector {item!r}: expected NAME=FILE.onnx")
        detectors[name] = Path(path)
    result = run_rows(args.data, args.split, detectors, args.limit, tuple(args.box_jitter), args.low_score)
    estimates, truth = result.pop("_estimates"), result.pop("_truth")
    args.out.mkdir(parents=True, exist_ok=True)
    trajectories = {}
    for name, rows in estimates.items():
        trajectories[name] = _trajectory(rows)
        write_tum(args.out / f"{name.replace(' / ', '_').replace(' ', '_')}.tum", trajectories[name])
    write_tum(args.out / "truth.tum", truth)
    shown = {
        name: t
        for name, t in trajectories.items()
        if name.endswith("/ refined") or name == "oracle boxes / box-centre"
    }
    plot_positions(
        truth,
        shown,
        args.out / "positions.png",
        f"{args.data.name} {args.split}: estimated vs true camera position",
    )
    text = markdown(result)
    atomic_write_text(args.out / "table.md", text)
    atomic_write_text(args.out / "table.json", json.dumps(json_safe(result), indent=2) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
