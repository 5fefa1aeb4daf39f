"""The world itself: seeded layout and textures, markers, conditions and the seed-000 trajectories."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.conditions import Condition, apply_condition, motion_kernel, random_condition
from vloc_train.data.synth.markers import CODEBOOK, MARKER_SIZES_M, marker_sheet
from vloc_train.data.synth.trajectories import SCENE_LENGTHS_M, figure8, loop, s_shape, survey
from vloc_train.data.synth.world import World, WorldConfig

SMALL = dict(extent_m=40.0, resolution_m=0.04)


def _digest(world: World) -> str:
    return hashlib.sha256(world.orthophoto.tobytes() + world.class_map.tobytes()).hexdigest()


def test_world_is_a_function_of_its_seed():
    first, second = World(WorldConfig(seed=7, **SMALL)), World(WorldConfig(seed=7, **SMALL))
    other = World(WorldConfig(seed=8, **SMALL))
    assert _digest(first) == _digest(second)
    assert _digest(first) != _digest(other)
    assert first.markers == second.markers and first.static_objects == second.static_objects
    assert first.dynamic_objects(3) == second.dynamic_objects(3)


def test_world_has_the_required_classes_objects_and_markers():
    world = World(WorldConfig(seed=0, **SMALL))
    present = set(np.unique(world.class_map).tolist())
    assert {C.ROAD, C.GRASS, C.BUILDING, C.WATER, C.TREE, C.PAVEMENT, C.CAR, C.BENCH} <= present
    assert len(world.markers) == 13 and sorted(m.id for m in world.markers) == list(range(13))
    for marker in world.markers:
        assert world.class_at(marker.x, marker.y) == C.PAVEMENT  # flat on the open plaza
    kinds = {agent.class_id for agent in world.agents}
    assert kinds == {C.PERSON, C.ANIMAL}


def test_dynamic_objects_move_or_vanish_between_visits_static_ones_stay():
    world = World(WorldConfig(seed=0, **SMALL))
    first, later = world.dynamic_objects(0), world.dynamic_objects(1)
    assert first != later
    assert world.dynamic_objects(0) == first  # a visit is reproducible
    by_agent_first = {o.index: (o.x, o.y) for o in first}
    by_agent_later = {o.index: (o.x, o.y) for o in later}
    common = set(by_agent_first) & set(by_agent_later)
    assert common and all(by_agent_first[i] != by_agent_later[i] for i in common)
    assert set(by_agent_first) != set(by_agent_later) or len(first) < len(world.agents)


def test_ground_resolution_and_extent_are_configurable():
    world = World(WorldConfig(seed=0, extent_m=30.0, resolution_m=0.05))
    assert world.class_map.shape == (600, 600) and world.orthophoto.shape == (600, 600, 3)
    with pytest.raises(ValueError, match="px a side"):
        World(WorldConfig(extent_m=1.0, resolution_m=0.1))


def test_marker_codebook_is_distinct_under_rotation():
    assert len(CODEBOOK) == 13
    for i, a in enumerate(CODEBOOK):
        for k in range(1, 4):
            assert np.sum(a != np.rot90(a, k)) >= 4  # orientation is recoverable
        for b in CODEBOOK[i + 1:]:
            assert min(np.sum(a != np.rot90(b, k)) for k in range(4)) >= 5
    sheet = marker_sheet(0)
    assert sheet.shape == (8, 8) and np.all(sheet[0] == 255) and np.all(sheet[1, 1:-1] == 0)
    assert MARKER_SIZES_M[0] == pytest.approx(0.3) and MARKER_SIZES_M[-1] == pytest.approx(1.5)


@pytest.mark.parametrize("name,maker,frames", [("loop", loop, 192), ("figure8", figure8, 340), ("s_shape", s_shape, 177)])
def test_seed000_scene_lengths_and_spacing(name, maker, frames):
    fine = maker((40.0, 40.0), SCENE_LENGTHS_M[name], 0.001)
    length = np.linalg.norm(np.diff(fine.positions, axis=0), axis=1).sum()
    closing = np.linalg.norm(fine.positions[-1] - fine.positions[0]) if name != "s_shape" else 0.0
    assert length + closing == pytest.approx(SCENE_LENGTHS_M[name], rel=1e-3)
    assert len(maker((40.0, 40.0), SCENE_LENGTHS_M[name], 0.125).distances_m) == frames
    # Heading follows the path.
    step = np.diff(fine.positions, axis=0)
    direction = np.degrees(np.arctan2(step[:, 1], step[:, 0]))
    error = (direction - fine.headings_deg[:-1] + 180) % 360 - 180
    assert np.abs(error).max() < 0.5
    if name != "s_shape":
        assert np.linalg.norm(fine.positions[-1] - fine.positions[0]) < 0.01  # closes the loop


def test_trajectory_poses_follow_speed_and_altitude():
    samples = loop((40.0, 40.0), 24.0, 0.125)
    trajectory = samples.trajectory(altitude_m=5.0, tilt_deg=90.0, speed_m_s=0.5)
    assert np.allclose(np.diff(trajectory.timestamps), 0.25)
    assert np.allclose(trajectory.positions[:, 2], 5.0)
    forward = trajectory.rotations()[:, :, 2]
    assert np.allclose(forward, [0, 0, -1])  # nadir


def test_survey_is_seeded_and_inside_bounds():
    a = survey(np.random.default_rng(3), (10, 10, 70, 70))
    b = survey(np.random.default_rng(3), (10, 10, 70, 70))
    assert np.array_equal(a.positions, b.positions)
    assert a.positions.min() >= 10 - 1e-9 and a.positions.max() <= 70 + 1e-9


def test_conditions_are_seeded_recorded_and_change_the_image():
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    condition = random_condition(rng_a)
    assert condition == random_condition(rng_b)
    record = condition.as_record()
    assert set(record) == set(Condition.record_fields())
    image = np.full((32, 48, 3), 128, np.uint8)
    image[:, ::4] = 30
    assert np.array_equal(apply_condition(image, condition), apply_condition(image, condition))
    dusk = apply_condition(image, Condition(time_of_day="dusk", brightness=0.5, gamma=1.3, temperature_k=3300))
    assert dusk.mean() < image.mean() - 30
    warm = apply_condition(image, Condition(temperature_k=3000))
    assert warm[..., 2].mean() > warm[..., 0].mean()  # warm light: more red than blue
    blurred = apply_condition(image, Condition(gaussian_blur_sigma=1.5))
    assert blurred.std() < image.std()
    noisy = apply_condition(image, Condition(noise_sigma=8.0, noise_seed=1))
    assert 5.0 < float(np.std(noisy.astype(float) - image)) < 11.0
    jpeg = apply_condition(image, Condition(jpeg_quality=20))
    assert not np.array_equal(jpeg, image) and abs(float(jpeg.mean()) - float(image.mean())) < 5
    kernel = motion_kernel(5.0, 0.0)
    assert kernel.sum() == pytest.approx(1.0) and np.count_nonzero(kernel.sum(axis=1)) == 1
