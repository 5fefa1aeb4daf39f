"""3-D solids of the synthetic world: exact depth, masks, occlusion and the true surface, against OpenCV.

The reference hashes of the structures-off check were computed from the committed code
before the solids existed (commit da353b8, run in a separate ``git worktree``), so the
flat world's renders and the default segmentation / flight files are proven unchanged.
OpenCV's resampling differs between releases, so the references are per OpenCV version
(the checks skip, saying so, on a version without references).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import yaml
from vloc_runtime.formats import read_camera_yaml, read_tum
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec
from vloc_runtime.subcommands import CommandError

from vloc_train.cli.data import main as vloc_data
from vloc_train.data.synth import classes as C
from vloc_train.data.synth import generate
from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.presets import flight, segmentation
from vloc_train.data.synth.render import render
from vloc_train.data.synth.solid_labels import solid_object_labels
from vloc_train.data.synth.structures import (
    CROWN,
    WALL,
    clear_altitude,
    inside_solid,
    sample_surface,
    signed_distances,
    signed_surface_distance,
    surface_distance,
)
from vloc_train.data.synth.world import World, WorldConfig, WorldObject, build_world

CONFIG = WorldConfig(seed=3, extent_m=40.0, resolution_m=0.04)
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
# Per OpenCV version, from da353b8: sha256 of (image, classes, depth) bytes of four renders of
# the flat world, and of the sorted "path:sha256" lines of every file of the tiny default
# segmentation and flight datasets (with their file counts).
FLAT_REFERENCES = {
    "4.14.0": {
        "renders": ("9db458483cb585617eacb39db0c6aed26fe8d77702ae8cc296394fa7c6f74bbb",
                    "d557b0fca9ec51a4016f991917f38cc0e2b785ba6b7fa2cc6f57c82c441c4e05",
                    "eeec4ca1c5293bbba6cf629eb98b722dd598ea1e0893bfd7ce2baa0b66e117f2",
                    "49ba5816ed47a91de439fa1ebe9efad967e72a38a523fde6e7966c913784be4d"),
        "segmentation": ("07750b271d59785fc216988a95e46c87ac14b35db7f2a637f15c8990a2b1d95d", 32),
        "flight": ("159a88b78463c41e19e18dfca9de9d3e90d6f841c10c753b95a54c5a35a75a44", 83),
    },
    "5.1.0": {
        "renders": ("1bc9e13956cc91bded7e0ce0aed6205f249b7ae9a6715f06c14d8dcffd2b03b7",
                    "1f0c3c3a88aefa154280bf3a150bb9801f8059f0fc11e43bc59304df6a17503a",
                    "69c8f76b73c5667641ed85f3b1abe3bda96d8ac3613f1f1c9d62e635f44de200",
                    "31dfc7507f51647ea5d04e6579cd883a81b0f7511b3db25f4cf3db046bd3bbdd"),
        "segmentation": ("42ee716c1475732e3872ffc27e2ec28c30514a629a91992c66c21c46a004bcef", 32),
        "flight": ("eec20f88e84b0411c9c068993569984a918bbdc0860b3de88ac38f33dff6c385", 83),
    },
}
FLAT_RENDER_POSES = (((20, 20, 7), 30, 90), ((12, 25, 9), 200, 60), ((30, 8, 5), 95, 45), ((20, 5, 3), 80, 20))


def _flat_references() -> dict:
    if cv2.__version__ not in FLAT_REFERENCES:
        pytest.skip(f"no da353b8 reference hashes for OpenCV {cv2.__version__} (have {', '.join(FLAT_REFERENCES)})")
    return FLAT_REFERENCES[cv2.__version__]


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(replace(CONFIG, structures=True))


@pytest.fixture(scope="module")
def camera():
    return default_camera(320, 240)


def _undistorted_rays(camera, pose, rows, cols) -> np.ndarray:
    """World ray directions (x, y, 1 in the camera frame) of pixels, by OpenCV's own iterative undistortion."""
    pixels = np.column_stack([cols, rows]).astype(np.float64).reshape(-1, 1, 2)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.14 dropped undistortPoints' criteria
        normalised = cv2.undistortPointsIter(pixels, camera.camera_matrix, camera.distortion_coefficients,
                                             None, None, CRITERIA)
    else:  # OpenCV 5 has it back and no undistortPointsIter
        normalised = cv2.undistortPoints(pixels, camera.camera_matrix, camera.distortion_coefficients,
                                         criteria=CRITERIA)
    normalised = normalised.reshape(-1, 2)
    return np.column_stack([normalised, np.ones(len(normalised))]) @ pose[:3, :3].T


def _project(camera, pose, points) -> np.ndarray:
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    pixels, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 3), rvec, tvec, camera.camera_matrix,
                                  camera.distortion_coefficients)
    return pixels.reshape(-1, 2)


def _buildings(world):
    return [int(i) for i in np.flatnonzero(world.structures.material == WALL)]


def _looking_at(target_xyz, distance: float, yaw: float, tilt: float) -> np.ndarray:
    """A pose whose optical axis passes through ``target_xyz`` from ``distance`` away."""
    yaw_r, tilt_r = math.radians(yaw), math.radians(tilt)
    forward = np.array([math.cos(tilt_r) * math.cos(yaw_r), math.cos(tilt_r) * math.sin(yaw_r), -math.sin(tilt_r)])
    return camera_pose(np.asarray(target_xyz, np.float64) - distance * forward, yaw, tilt)


# ----- structures off: nothing changed ---------------------------------------------------------------

def test_flat_world_renders_are_byte_identical_to_before():
    references = _flat_references()
    flat = build_world(CONFIG)
    assert flat.structures is None
    camera = default_camera(160, 120)
    for visit, ((position, yaw, tilt), expected) in enumerate(zip(FLAT_RENDER_POSES, references["renders"])):
        view = render(flat, camera, camera_pose(position, yaw, tilt), visit=visit)
        digest = hashlib.sha256()
        for array in (view.image, view.classes, view.depth):
            digest.update(np.ascontiguousarray(array).tobytes())
        assert digest.hexdigest() == expected, f"flat render {visit} changed"
        assert view.solid is None


def test_default_segmentation_and_flight_files_are_byte_identical_to_before(tmp_path, monkeypatch):
    references = _flat_references()
    monkeypatch.setitem(segmentation.SETTINGS, "small", {"images": 6, "width": 160, "height": 120})
    monkeypatch.setitem(flight.SETTINGS, "small", {"width": 96, "height": 72, "survey": False})
    monkeypatch.setitem(flight.PASSES, "learning", (2.0, "noon", 0))
    monkeypatch.setitem(flight.PASSES, "localization", (4.0, "evening", 1))
    for module in (segmentation, flight):
        monkeypatch.setattr(module, "preset_world", lambda seed: build_world(replace(CONFIG, seed=int(seed))))
    for preset in ("segmentation", "flight"):
        expected, count = references[preset]
        out = generate(preset, tmp_path / preset, seed=0)
        files = sorted(p for p in out.rglob("*") if p.is_file())
        # New files (the flight passes' depth/ and masks/) are allowed; every old one must be unchanged.
        old = [p for p in files if p.parent.name not in ("depth", "masks") or preset == "segmentation"]
        lines = "\n".join(f"{p.relative_to(out)}:{hashlib.sha256(p.read_bytes()).hexdigest()}" for p in old)
        assert len(old) == count
        assert hashlib.sha256(lines.encode()).hexdigest() == expected, f"default {preset} files changed"
        if preset == "flight":
            for folder in (out / "loop" / "learning", out / "s_shape" / "localization"):
                images = sorted(p.name for p in (folder / "images").glob("*.png"))
                assert sorted(p.name for p in (folder / "depth").glob("*.png")) == images
                assert sorted(p.name for p in (folder / "masks").glob("*.png")) == images


# ----- exact geometry of the solids -----------------------------------------------------------------

@pytest.mark.parametrize("tilt", (90.0, 60.0, 45.0))
def test_depth_back_projects_onto_the_solid_and_reprojects_with_opencv(world, camera, tilt):
    """Every solid pixel: its depth along OpenCV's undistorted ray lands on its solid's surface (1e-4 m),
    and cv2.projectPoints of that point lands back on the pixel."""
    building = world.structures.centre[_buildings(world)[0]]
    pose = _looking_at((building[0], building[1], 2.0), 14.0, 35.0, tilt)
    view = render(world, camera, pose)
    rows, cols = np.nonzero(view.solid >= 0)
    assert rows.size > 2000
    pick = np.arange(0, rows.size, 7)
    rows, cols = rows[pick], cols[pick]
    points = pose[:3, 3] + view.depth[rows, cols, None].astype(np.float64) * _undistorted_rays(camera, pose, rows, cols)
    solids = world.structures
    for index in np.unique(view.solid[rows, cols]):
        mine = view.solid[rows, cols] == index
        distance = signed_distances(solids, int(index), points[mine], buried=False)
        assert np.abs(distance).max() < 1e-4, f"{solids.describe(int(index))}: {np.abs(distance).max():.2e} m off"
        assert np.all(view.classes[rows[mine], cols[mine]] == solids.class_id[index])
    error = np.hypot(*(_project(camera, pose, points) - np.column_stack([cols, rows])).T)
    assert error.max() < 0.01, f"reprojection {error.max():.4f} px"
    assert surface_distance(world, points).max() < 1e-4


def test_projected_roof_corner_lands_on_its_building(world, camera):
    solids = world.structures
    index = _buildings(world)[1]
    cx, cy, _ = solids.centre[index]
    a, b, _ = solids.half[index]
    top = solids.top[index]
    pose = camera_pose((cx - 6.0, cy - 9.0, top + 12.0), 60.0, 60.0)
    view = render(world, camera, pose, dynamic_objects=[])
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corner = np.array([cx + sx * (a - 0.15), cy + sy * (b - 0.15), top])  # just inside the roof edge
        (u, v), = _project(camera, pose, corner)
        assert 0 <= u < camera.image_width and 0 <= v < camera.image_height
        row, col = int(round(v)), int(round(u))
        assert view.solid[row, col] == index and view.classes[row, col] == C.BUILDING
        expected_depth = (corner - pose[:3, 3]) @ pose[:3, 2]
        # The pixel centre sees a roof point within half a pixel of the corner.
        assert abs(view.depth[row, col] - expected_depth) < 0.05 * expected_depth


def test_a_building_hides_the_ground_and_a_person_behind_it(world, camera):
    solids = world.structures
    index = _buildings(world)[0]
    centre = solids.centre[index]
    pose = camera_pose((centre[0], centre[1] + 12.0, 5.0), 270.0, 20.0)  # north of it, looking south
    origin = pose[:3, 3]
    # The ground point on the far side of the building, on the line through a point 2 m up its middle.
    target = np.array([centre[0], centre[1], 2.0])
    direction = target - origin
    behind = origin + direction * (origin[2] / (origin[2] - target[2]))
    assert behind[1] < centre[1] - solids.half[index, 1] - 1.0  # really behind the far wall
    (u, v), = _project(camera, pose, behind)
    row, col = int(round(v)), int(round(u))
    person = WorldObject(C.PERSON, float(behind[0]), float(behind[1]), 0.0, 0.6, 0.4, "ellipse", (50, 50, 200), 0)
    view = render(world, camera, pose, dynamic_objects=[person])
    distance_to_ground_point = (behind - origin) @ pose[:3, 2]
    assert view.solid[row, col] == index and view.classes[row, col] == C.BUILDING
    assert view.depth[row, col] < distance_to_ground_point - 1.0
    assert not view.hit[row, col]
    # The person is not drawn over any solid; on a flat world the same pixel shows it.
    assert not np.any((view.classes == C.PERSON) & (view.solid >= 0))
    flat = render(build_world(CONFIG), camera, pose, dynamic_objects=[person])
    assert flat.classes[row, col] == C.PERSON


def test_sky_only_where_no_surface(world, camera):
    pose = camera_pose((20.0, 3.0, 2.5), 80.0, 5.0)
    view = render(world, camera, pose)
    sky = view.classes == C.SKY
    assert sky.any() and np.all(view.depth[sky] == 0) and np.all(view.depth[~sky] > 0)
    assert np.all(view.solid[sky] == -1) and not view.hit[sky].any()


def test_camera_inside_a_solid_is_refused_and_clear_altitude_lifts_it_out(world, camera):
    solids = world.structures
    index = _buildings(world)[0]
    cx, cy, _ = solids.centre[index]
    inside = camera_pose((cx, cy, 2.0), 0.0, 90.0)
    with pytest.raises(ValueError, match=r"inside .*the building"):
        render(world, camera, inside)
    on_roof = camera_pose((cx, cy, solids.top[index] + 1e-4), 0.0, 90.0)
    with pytest.raises(ValueError, match="within 1 mm"):
        render(world, camera, on_roof)
    lifted = clear_altitude(world, cx, cy, 2.0, 1.0)
    assert lifted == pytest.approx(solids.top[index] + 1.0)
    assert not inside_solid(world, np.array([[cx, cy, lifted]]), 0.999)[0]
    assert clear_altitude(world, cx, cy, 30.0, 1.0) == 30.0
    render(world, camera, camera_pose((cx, cy, lifted), 0.0, 90.0))
    assert clear_altitude(world, cx, cy, 2.0, 1.0, lift_above_m=6.0) == pytest.approx(solids.top[index] + 6.0)
    # Beside the wall but within the clearance counts too; clear of it, nothing moves.
    beside = cx + solids.half[index, 0] + 0.5
    assert clear_altitude(world, beside, cy, 2.0, 1.0) == pytest.approx(solids.top[index] + 1.0)
    assert clear_altitude(world, beside + 1.0, cy, 2.0, 1.0) == 2.0


def _sun_blocked_by_marching(world, points: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """Sphere tracing towards the sun on the signed distances: independent of the analytic ray tests."""
    solids = world.structures
    top = float(solids.top.max())
    position = points + 1e-3 * sun
    blocked = np.zeros(len(points), bool)
    active = np.ones(len(points), bool)
    for _ in range(5000):
        active &= ~blocked & (position[:, 2] <= top)
        if not active.any():
            break
        here = position[active]
        distance = np.min([signed_distances(solids, i, here, buried=False) for i in range(len(solids))], axis=0)
        rows = np.flatnonzero(active)
        blocked[rows[distance < 1e-6]] = True
        position[rows] += np.maximum(distance, 1e-4)[:, None] * sun
    return blocked


def test_cast_shadows_darken_exactly_what_a_solid_hides_from_the_sun(world, camera):
    from vloc_train.data.synth.render import _AMBIENT, _SUN

    solids = world.structures
    cx, cy, _ = solids.centre[_buildings(world)[0]]
    pose = camera_pose((cx - 2.0, cy + 2.0, 14.0), 0.0, 90.0)
    lit, plain = render(world, camera, pose, dynamic_objects=[]), render(world, camera, pose, dynamic_objects=[],
                                                                        shadows=False)
    for name in ("classes", "depth", "solid", "hit"):
        assert np.array_equal(getattr(lit, name), getattr(plain, name)), name
    darker = (lit.image != plain.image).any(axis=2)
    ground_factor = _AMBIENT / (_AMBIENT + (1 - _AMBIENT) * _SUN[2])
    ground = darker & lit.hit
    assert ground.sum() > 500
    expected = np.floor(plain.image[ground].astype(np.float64) * ground_factor)
    assert np.abs(lit.image[ground].astype(np.float64) - expected).max() <= 1.0
    # Independent check of which ground pixels are in shadow, on a sample.
    rows, cols = np.nonzero(lit.hit)
    rng = np.random.default_rng(0)
    pick = rng.choice(rows.size, 150, replace=False)
    points = np.column_stack([lit.ground_x[rows[pick], cols[pick]], lit.ground_y[rows[pick], cols[pick]],
                              np.zeros(pick.size)]).astype(np.float64)
    blocked = _sun_blocked_by_marching(world, points, _SUN)
    # A pixel is darker iff its ground point is blocked (a pure-black texel could hide it: none here).
    np.testing.assert_array_equal(blocked, darker[rows[pick], cols[pick]])
    assert blocked.sum() > 10


def test_structured_render_is_deterministic(camera):
    config = replace(CONFIG, structures=True)
    first, second = World(config), World(config)
    pose = camera_pose((14.0, 30.0, 9.0), 20.0, 50.0)
    a, b = render(first, camera, pose, visit=4), render(second, camera, pose, visit=4)
    for name in ("image", "classes", "depth", "solid"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # Another visit moves people, never the solids or their look.
    c = render(first, camera, pose, visit=5)
    solid = (a.solid >= 0) & (c.solid >= 0)
    assert solid.any() and np.array_equal(a.image[solid], c.image[solid])


def test_people_never_stand_inside_solids(world):
    for visit in range(6):
        objects = world.dynamic_objects(visit)
        points = np.array([[o.x, o.y, 0.01] for o in objects]).reshape(-1, 3)
        assert not inside_solid(world, points).any()


def test_trees_stand_on_trunks_and_are_not_painted_on_the_ground(world):
    solids = world.structures
    crowns = np.flatnonzero(solids.material == CROWN)
    assert crowns.size >= 3
    for index in crowns:
        x, y = solids.centre[index, :2]
        assert world.class_at(x, y) != C.TREE  # the ground under a standing tree is its ground
        assert solids.bottom[index] >= 1.6 - 1e-9
    assert not np.any(world.class_map == C.TREE) and not np.any(world.class_map == C.BUILDING)


# ----- the true surface --------------------------------------------------------------------------------

def test_surface_distance_is_zero_on_samples_and_the_offset_off_them(world):
    points, classes = sample_surface(world, (0.0, 0.0, 40.0, 40.0), spacing_m=0.2)
    assert {C.BUILDING, C.TREE, C.CAR, C.BENCH} <= set(np.unique(classes).tolist())
    assert np.abs(signed_surface_distance(world, points)).max() < 1e-6
    solids = world.structures
    index = _buildings(world)[0]
    cx, cy, _ = solids.centre[index]
    a, b, _ = solids.half[index]
    top = solids.top[index]
    queries = np.array([[cx, cy, top + 0.3],  # above the roof
                        [cx + a + 0.25, cy, 1.0],  # in front of the east wall
                        [cx, cy, top - 0.4],  # inside, under the roof
                        [cx + a + 3.0, cy + b + 4.0, 0.7]])  # over open ground, far enough from walls
    expected = np.array([0.3, 0.25, 0.4, 0.7])
    np.testing.assert_allclose(surface_distance(world, queries), expected, atol=1e-9)
    assert signed_surface_distance(world, queries[2:3])[0] < 0
    # A flat world's surface is the ground plane.
    flat = build_world(CONFIG)
    np.testing.assert_allclose(surface_distance(flat, queries), np.abs(queries[:, 2]))


def test_surface_distance_culling_matches_brute_force(world):
    """The per-solid culling changes nothing: the same as the minimum over every part."""
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-2, 42, (3000, 2)), rng.uniform(-1.0, 16.0, 3000)])
    samples, _ = sample_surface(world, (20.0, 20.0, 40.0, 40.0), spacing_m=0.25)
    points = np.vstack([points, samples[::5] + rng.normal(0, 0.3, (len(samples[::5]), 3))])
    reference = points[:, 2].copy()
    for index in range(len(world.structures)):
        reference = np.minimum(reference, signed_distances(world.structures, index, points))
    np.testing.assert_array_equal(signed_surface_distance(world, points), reference)


def test_surface_distance_against_dense_samples(world):
    """Nearest-neighbour distance to a dense surface sample bounds the analytic distance from above."""
    from scipy.spatial import cKDTree

    region = (24.0, 28.0, 40.0, 40.0)
    points, _ = sample_surface(world, region, spacing_m=0.03)
    rng = np.random.default_rng(0)
    queries = np.column_stack([rng.uniform(26, 38, 400), rng.uniform(30, 38, 400), rng.uniform(0.05, 6.0, 400)])
    queries = queries[~inside_solid(world, queries)]
    exact = surface_distance(world, queries)
    nearest, _ = cKDTree(points).query(queries)
    assert np.all(exact <= nearest + 1e-9)
    assert np.all(nearest - exact < 0.03)  # the sample spacing


# ----- presets with --structures -----------------------------------------------------------------------

@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(segmentation.SETTINGS, "small", {"images": 6, "width": 160, "height": 120})
    monkeypatch.setitem(flight.SETTINGS, "small", {"width": 96, "height": 72, "survey": False})
    monkeypatch.setitem(flight.PASSES, "learning", (2.0, "noon", 0))
    monkeypatch.setitem(flight.PASSES, "localization", (4.0, "evening", 1))
    for module in (segmentation, flight):
        monkeypatch.setattr(module, "preset_world", lambda seed: build_world(replace(CONFIG, seed=int(seed))))


def _check_depth_on_surface(world, camera, pose, depth_mm: np.ndarray, mask: np.ndarray) -> None:
    rows, cols = np.nonzero(depth_mm > 0)
    pick = np.arange(0, rows.size, max(1, rows.size // 1500))
    rows, cols = rows[pick], cols[pick]
    points = pose[:3, 3] + (depth_mm[rows, cols, None] / 1000.0) * _undistorted_rays(camera, pose, rows, cols)
    # Millimetre depth: half a millimetre along a ray of length up to |(x, y, 1)| ~ 1.3.
    assert surface_distance(world, points).max() < 1e-3
    assert np.all(depth_mm[mask == C.SKY] == 0)


def test_segmentation_with_structures(tiny, tmp_path):
    out = generate("segmentation", tmp_path / "s", seed=0, structures=True)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["generator"]["options"] == {"structures": True} and spec["world"]["structures"] is True
    assert spec["structures"]["pole_class"] == "building"
    world = build_world(replace(CONFIG, seed=0, structures=True))
    camera = read_camera_yaml(out / "camera.yaml")
    seen_solid = 0
    for split in ("train", "val", "test"):
        images = sorted((out / "images" / split).glob("*.png"))
        for image, pose in zip(images, read_tum(out / "poses" / f"{split}.txt").matrices()):
            assert not inside_solid(world, pose[None, :3, 3], 0.999)[0]
            mask = cv2.imread(str(out / "masks" / split / image.name), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(out / "depth" / split / image.name), cv2.IMREAD_UNCHANGED)
            _check_depth_on_surface(world, camera, pose, depth, mask)
            seen_solid += int(np.isin(mask, (C.BUILDING, C.TREE, C.CAR)).sum())
            for line in (out / "labels" / split / f"{image.stem}.txt").read_text().splitlines():
                cls, cx, cy, w, h = (float(v) for v in line.split())
                assert 0 <= cls < len(spec["box_names"]) and 0 < w <= 1 and 0 < h <= 1
    assert seen_solid > 0
    assert vloc_data(["validate", str(out / "dataset.yaml")]) == 0
    # Asking again with the option returns the same folder; without it, the folder is refused.
    assert generate("segmentation", out, seed=0, structures=True) == out
    with pytest.raises(CommandError, match="not empty"):
        generate("segmentation", out, seed=0)


def test_flight_with_structures_writes_depth_masks_and_flies_clear(tiny, tmp_path):
    out = generate("flight", tmp_path / "f", seed=0, structures=True, tilt_deg=60.0)
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["generator"]["options"] == {"structures": True, "tilt_deg": 60.0}
    assert spec["depth_scale"] == 1000 and spec["tilt_deg"] == 60.0
    world = build_world(replace(CONFIG, seed=0, structures=True))
    camera = read_camera_yaml(out / "camera.yaml")
    for name in ("loop", "figure8", "s_shape"):
        altitude = spec["trajectories"][name]["altitude_m"]
        assert altitude >= flight.ALTITUDE_M
        for pass_name in ("learning", "localization"):
            folder = out / name / pass_name
            trajectory = read_tum(folder / "poses.txt")
            assert np.allclose(trajectory.positions[:, 2], altitude, atol=1e-4)
            assert not inside_solid(world, trajectory.positions, flight.CLEARANCE_M - 1e-6).any()
            for image, pose in list(zip(sorted((folder / "images").glob("*.png")), trajectory.matrices()))[:3]:
                mask = cv2.imread(str(folder / "masks" / image.name), cv2.IMREAD_UNCHANGED)
                depth = cv2.imread(str(folder / "depth" / image.name), cv2.IMREAD_UNCHANGED)
                assert mask.dtype == np.uint8 and depth.dtype == np.uint16
                assert mask.shape == depth.shape == (camera.image_height, camera.image_width)
                _check_depth_on_surface(world, camera, pose, depth, mask)


def test_options_are_refused_where_they_do_not_apply(tmp_path, capsys):
    assert vloc_data(["generate", "pairs", "--structures", "--out", str(tmp_path / "p")]) == 2
    assert "--structures applies" in capsys.readouterr().err
    assert vloc_data(["generate", "segmentation", "--tilt", "60", "--out", str(tmp_path / "s")]) == 2
    assert vloc_data(["generate", "flight", "--tilt", "5", "--out", str(tmp_path / "f")]) == 2
    assert not any(tmp_path.iterdir())


def test_solid_labels_box_the_standing_objects(world, camera):
    solids = world.structures
    cars = [i for i in np.flatnonzero(solids.class_id == C.CAR)]
    obj = world.static_objects[int(solids.object_index[cars[0]])]
    pose = camera_pose((obj.x - 5.0, obj.y - 5.0, 6.0), 45.0, 50.0)
    view = render(world, camera, pose, dynamic_objects=[])
    labels = [label for label in solid_object_labels(world, camera, view) if label.instance == obj.index]
    assert len(labels) == 1 and labels[0].visible_fraction > 0.9
    x0, y0, x1, y1 = labels[0].box
    parts = np.flatnonzero(solids.object_index == obj.index)
    corners = _project(camera, pose, solids.corners()[parts].reshape(-1, 3))
    assert corners[:, 0].min() >= x0 - 1.0 and corners[:, 0].max() <= x1 + 1.0
    assert corners[:, 1].min() >= y0 - 1.0 and corners[:, 1].max() <= y1 + 1.0
    rows, cols = np.nonzero(np.isin(view.solid, parts))
    assert cols.min() >= x0 - 1 and cols.max() <= x1 + 1 and rows.min() >= y0 - 1 and rows.max() <= y1 + 1
