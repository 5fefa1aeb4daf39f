"""Pieces every preset shares: the world, camera files, split assignment, per-image metadata."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from vloc_runtime.formats import CameraModel, Trajectory, write_camera_yaml, write_tum

from vloc_train.data.synth.camera import DEFAULT_DISTORTION, camera_pose
from vloc_train.data.synth.conditions import Condition
from vloc_train.data.synth.generate import generator_stamp
from vloc_train.data.synth.io import write_csv
from vloc_train.data.synth.structures import MATERIAL_NAMES
from vloc_train.data.synth.world import World, WorldConfig, build_world


def preset_world(seed: int) -> World:
    return build_world(WorldConfig(seed=int(seed)))


def with_structures(world: World) -> World:
    """The same world (same config otherwise) with its objects standing as 3-D solids."""
    return build_world(dataclasses.replace(world.config, structures=True))


def structures_record(world: World, clearance_m: float, rule: str, lifted: dict[str, int]) -> dict[str, object]:
    """What a dataset rendered with 3-D solids records about them (dataset.yaml ``structures``).

    ``rule`` says how the preset keeps cameras ``clearance_m`` from the solids, ``lifted``
    counts what it had to move (e.g. ``{"lifted_poses": 7}``).
    """
    solids = world.structures
    counts: dict[str, int] = {}
    if solids is not None:
        for material in solids.material:
            name = MATERIAL_NAMES[int(material)]
            counts[name] = counts.get(name, 0) + 1
    return {
        "solids": counts,
        "pole_class": "building",
        "camera_clearance_m": clearance_m,
        "rule": rule,
        **{key: int(value) for key, value in lifted.items()},
        "true_surface": "vloc_train.data.synth.structures.surface_distance(world, points) / sample_surface",
    }


def world_record(world: World) -> dict[str, object]:
    cfg = world.config
    record: dict[str, object] = {"seed": cfg.seed, "extent_m": cfg.extent_m, "resolution_m": cfg.resolution_m,
                                 "frame": "x east, y north, z up, metres; ground plane z = 0; "
                                          "world covers [0, extent_m]^2"}
    if cfg.structures:  # only then: flat worlds keep the record of earlier versions
        record["structures"] = True
    return record


def camera_record(camera: CameraModel) -> dict[str, object]:
    return {"width": camera.image_width, "height": camera.image_height, "fx": camera.fx, "fy": camera.fy,
            "cx": camera.cx, "cy": camera.cy,
            "distortion_k1_k2_p1_p2_k3": [float(v) for v in np.asarray(camera.distortion_coefficients).reshape(-1)],
            "file": "camera.yaml"}


def header(preset: str, seed: int, size: str, options: dict[str, object] | None = None) -> dict[str, object]:
    return {"generator": generator_stamp(preset, seed, size, options)}


def write_camera(out: Path, camera: CameraModel) -> None:
    write_camera_yaml(out / "camera.yaml", camera)


def split_assignment(rng: np.random.Generator, count: int, fractions: tuple[float, float, float] = (0.7, 0.1, 0.2)
                     ) -> list[str]:
    """A seeded 7:1:2 (by default) train/val/test label per item, exact counts."""
    n_val = int(round(count * fractions[1]))
    n_test = int(round(count * fractions[2]))
    n_train = count - n_val - n_test
    labels = ["train"] * n_train + ["val"] * n_val + ["test"] * n_test
    order = rng.permutation(count)
    return [labels[int(i)] for i in order]


def pose_record(pose: np.ndarray) -> dict[str, str]:
    """Gimbal angles recovered from a pose (for the meta CSV; the TUM file is the exact record)."""
    forward = pose[:3, 2]
    tilt = math.degrees(math.asin(float(np.clip(-forward[2], -1.0, 1.0))))
    up_in_image = -pose[:3, 1]
    heading = forward[:2] if abs(forward[2]) < 0.999 else up_in_image[:2]
    yaw = math.degrees(math.atan2(heading[1], heading[0])) % 360.0
    return {"x": f"{pose[0, 3]:.4f}", "y": f"{pose[1, 3]:.4f}", "altitude_m": f"{pose[2, 3]:.4f}",
            "yaw_deg": f"{yaw:.3f}", "tilt_deg": f"{tilt:.3f}"}


META_POSE_FIELDS = ["x", "y", "altitude_m", "yaw_deg", "tilt_deg"]
META_CONDITION_FIELDS = Condition.record_fields()
DISTORTION = DEFAULT_DISTORTION


def pose_aimed_at(aim_xy: np.ndarray, altitude: float, yaw_deg: float, tilt_deg: float, roll_deg: float,
                  max_back_m: float = math.inf) -> np.ndarray:
    """Camera-to-world pose at ``altitude`` whose optical axis meets the ground at ``aim_xy``.

    The camera stands back from the aim point along its heading, at most ``max_back_m``
    (so low tilts do not put it far outside the world).
    """
    back = min(altitude / math.tan(math.radians(tilt_deg)), max_back_m) if tilt_deg < 89.999 else 0.0
    yaw = math.radians(yaw_deg)
    position = (aim_xy[0] - back * math.cos(yaw), aim_xy[1] - back * math.sin(yaw), altitude)
    return camera_pose(position, yaw_deg, tilt_deg, roll_deg)


class SplitSideFiles:
    """Per-split poses (TUM) and meta CSV rows of a still-image dataset, written at the end."""

    def __init__(self, count_column: str, splits: tuple[str, ...] = ("train", "val", "test")):
        self.count_column = count_column
        self.poses: dict[str, list[np.ndarray]] = {split: [] for split in splits}
        self.meta: dict[str, list[list[object]]] = {split: [] for split in splits}

    def next_frame(self, split: str) -> int:
        return len(self.poses[split])

    def add(self, split: str, image_name: str, pose: np.ndarray, condition: Condition, visit: int, count: int) -> None:
        record = {**pose_record(pose), **condition.as_record()}
        self.poses[split].append(pose)
        self.meta[split].append([image_name] + [record[f] for f in META_POSE_FIELDS] + [visit, count]
                                + [record[f] for f in META_CONDITION_FIELDS])

    def split_counts(self) -> dict[str, int]:
        return {split: len(poses) for split, poses in self.poses.items()}

    def write(self, out: Path) -> None:
        for split, poses in self.poses.items():
            matrices = np.stack(poses) if poses else np.zeros((0, 4, 4))
            write_tum(out / "poses" / f"{split}.txt", Trajectory.from_matrices(range(len(matrices)), matrices))
            write_csv(out / "meta" / f"{split}.csv",
                      ["image"] + META_POSE_FIELDS + ["visit", self.count_column] + META_CONDITION_FIELDS, self.meta[split])
