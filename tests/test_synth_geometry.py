"""The synthetic renderer's geometry, checked against OpenCV as the independent reference."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from vloc_runtime.formats import read_camera_yaml, write_camera_yaml
from vloc_runtime.geometry import camera_to_world_to_rvec_tvec

from vloc_train.data.synth import classes as C
from vloc_train.data.synth.camera import camera_pose, default_camera
from vloc_train.data.synth.labels import marker_labels
from vloc_train.data.synth.render import render
from vloc_train.data.synth.world import WorldConfig, WorldObject, build_world

TILTS = (90.0, 60.0, 45.0)


@pytest.fixture(scope="module")
def world():
    return build_world(WorldConfig(seed=3, extent_m=40.0, resolution_m=0.04))


@pytest.fixture(scope="module")
def camera(tmp_path_factory):
    # Round trip through the YAML file: what users get is what the renderer used.
    path = tmp_path_factory.mktemp("cam") / "camera.yaml"
    write_camera_yaml(path, default_camera(320, 240))
    return read_camera_yaml(path)


def _pose_looking_at(x: float, y: float, altitude: float, yaw: float, tilt: float, roll: float = 0.0) -> np.ndarray:
    back = altitude / math.tan(math.radians(tilt)) if tilt < 89.999 else 0.0
    return camera_pose((x - back * math.cos(math.radians(yaw)), y - back * math.sin(math.radians(yaw)), altitude),
                       yaw, tilt, roll)


@pytest.mark.parametrize("tilt", TILTS)
def test_rendered_ground_points_project_back_onto_their_pixels(world, camera, tilt):
    pose = _pose_looking_at(20.0, 20.0, 7.0, 30.0, tilt, roll=4.0)
    view = render(world, camera, pose)
    rows, cols = np.mgrid[0:camera.image_height:17, 0:camera.image_width:23]
    rows, cols = rows.ravel(), cols.ravel()
    keep = view.hit[rows, cols]
    points = np.column_stack([view.ground_x[rows, cols], view.ground_y[rows, cols], np.zeros(rows.size)])[keep]
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    projected, _ = cv2.projectPoints(points, rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    error = np.hypot(projected[:, 0, 0] - cols[keep], projected[:, 0, 1] - rows[keep])
    assert keep.sum() > 100
    assert error.max() < 0.5, f"max reprojection error {error.max():.4f} px"
    assert error.max() < 0.01  # in fact the inversion is exact to numerical precision


@pytest.mark.parametrize("tilt", TILTS)
def test_world_point_lands_on_rendered_marker_corner(world, camera, tilt):
    """A marker corner projected by OpenCV sits where the rendered marker mask has its corner."""
    marker = world.markers[5]
    pose = _pose_looking_at(marker.x, marker.y, 3.5, 75.0, tilt, roll=-3.0)
    view = render(world, camera, pose, dynamic_objects=[])
    rvec, tvec = camera_to_world_to_rvec_tvec(pose)
    corners, _ = cv2.projectPoints(marker.corners_world(), rvec, tvec, camera.camera_matrix,
                                   camera.distortion_coefficients)
    corners = corners.reshape(-1, 2)
    # The rendered marker pixels fill the projected outline: compare with a rasterised polygon
    # of densely projected edge points (distortion bends the edges).
    edge = []
    for a, b in zip(marker.corners_world(), np.roll(marker.corners_world(), -1, axis=0)):
        for t in np.linspace(0, 1, 30, endpoint=False):
            edge.append(a + (b - a) * t)
    outline, _ = cv2.projectPoints(np.asarray(edge), rvec, tvec, camera.camera_matrix, camera.distortion_coefficients)
    reference = np.zeros(view.classes.shape, np.uint8)
    cv2.fillPoly(reference, [np.round(outline.reshape(-1, 2) * 256).astype(np.int32)], 1, cv2.LINE_8, shift=8)
    rendered = view.classes == C.MARKER
    # Only this marker: restrict to a neighbourhood of its outline.
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 3
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 4
    rendered_local = rendered[max(y0, 0):y1, max(x0, 0):x1]
    reference_local = reference[max(y0, 0):y1, max(x0, 0):x1].astype(bool)
    disagreement = rendered_local ^ reference_local
    assert reference_local.sum() > 200
    # Disagreement only on the boundary: no mismatch deep inside or far outside the outline.
    eroded = cv2.erode(reference_local.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    dilated = cv2.dilate(reference_local.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert not np.any(disagreement & eroded)
    assert not np.any(disagreement & ~dilated)
    # Sharper: each mismatched pixel centre is within a pixel of OpenCV's projected outline.
    contour = outline.reshape(-1, 1, 2).astype(np.float32)
    rows, cols = np.nonzero(disagreement)
    distances = [abs(cv2.pointPolygonTest(contour, (float(c + max(x0, 0)), float(r + max(y0, 0))), True))
                 for r, c in zip(rows, cols)]
    assert max(distances, default=0.0) <= 1.0


@pytest.mark.parametrize("tilt", TILTS)
def test_depth_is_the_ray_plane_distance_along_the_optical_axis(world, camera, tilt):
    pose = _pose_looking_at(18.0, 22.0, 9.0, 200.0, tilt)
    view = render(world, camera, pose)
    rows, cols = np.mgrid[0:camera.image_height:13, 0:camera.image_width:19]
    pixels = np.column_stack([cols.ravel(), rows.ravel()]).astype(np.float64)
    # Independent: OpenCV's own iterative undistortion, then the ray/plane intersection.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    normalised = cv2.undistortPoints(pixels.reshape(-1, 1, 2), camera.camera_matrix, camera.distortion_coefficients,
                                     criteria=criteria).reshape(-1, 2)
    rays_camera = np.column_stack([normalised, np.ones(len(normalised))])
    rays_world = rays_camera @ pose[:3, :3].T
    expected = -pose[2, 3] / rays_world[:, 2]
    got = view.depth[rows.ravel(), cols.ravel()]
    assert np.all(rays_world[:, 2] < 0)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)
    # And the depth is the camera-z coordinate of the ground point.
    ground = np.column_stack([view.ground_x[rows.ravel(), cols.ravel()], view.ground_y[rows.ravel(), cols.ravel()],
                              np.zeros(len(got))])
    z_camera = (ground - pose[:3, 3]) @ pose[:3, 2]
    np.testing.assert_allclose(got, z_camera, rtol=1e-5, atol=1e-4)


def test_sky_where_rays_miss_the_ground(world, camera):
    pose = camera_pose((20.0, 5.0, 6.0), 90.0, 10.0)
    view = render(world, camera, pose)
    assert view.classes[0].tolist() == [C.SKY] * camera.image_width
    assert np.all(view.depth[view.classes == C.SKY] == 0)
    assert np.all(view.depth[view.classes != C.SKY] > 0)
    assert (view.classes[-1] != C.SKY).all()


def test_masks_agree_with_the_class_map_and_objects(world, camera):
    pose = _pose_looking_at(12.0, 26.0, 8.0, 10.0, 90.0)
    person = WorldObject(C.PERSON, 12.0, 26.0, 30.0, 1.5, 1.0, "ellipse", (0, 0, 255), 0)
    view = render(world, camera, pose, dynamic_objects=[person])
    inside_person = person.contains(view.ground_x, view.ground_y)
    assert np.all(view.classes[inside_person] == C.PERSON)
    body = view.image[inside_person].astype(int)
    assert np.median(body[:, 2]) > np.median(body[:, 0]) + 100  # drawn in its (red) clothes colour
    col, row = world.to_px(view.ground_x, view.ground_y)
    lookup = world.class_map[np.clip(np.round(row), 0, world.size_px - 1).astype(int),
                             np.clip(np.round(col), 0, world.size_px - 1).astype(int)]
    ground = ~inside_person & (view.classes != C.MARKER)
    agreement = np.mean(view.classes[ground] == lookup[ground])
    assert agreement > 0.995
    # Colours follow classes: grass pixels are green, road pixels are grey.
    image = view.image.astype(int)
    grass, road = view.classes == C.GRASS, view.classes == C.ROAD
    if grass.sum() > 100:
        assert image[grass][:, 1].mean() > image[grass][:, 2].mean() + 10
    if road.sum() > 100:
        assert abs(image[road][:, 1].mean() - image[road][:, 2].mean()) < 15


def test_marker_pixels_lie_inside_their_marker(world, camera):
    marker = world.markers[2]
    view = render(world, camera, _pose_looking_at(marker.x, marker.y, 3.0, 0.0, 60.0), dynamic_objects=[])
    pixels = view.classes == C.MARKER
    half = max(m.size_m for m in world.markers) / 2 + 0.05
    near_some_marker = np.zeros(pixels.shape, bool)
    for m in world.markers:
        near_some_marker |= (np.abs(view.ground_x - m.x) <= half) & (np.abs(view.ground_y - m.y) <= half)
    assert pixels.sum() > 100
    assert np.all(near_some_marker[pixels])


def test_orb_matches_features_between_overlapping_renders(world, camera):
    first = render(world, camera, camera_pose((15.0, 14.0, 6.0), 0.0, 90.0), dynamic_objects=[])
    second = render(world, camera, camera_pose((15.6, 14.3, 6.1), 8.0, 88.0), dynamic_objects=[])
    orb = cv2.ORB_create(nfeatures=1500)
    keys_a, desc_a = orb.detectAndCompute(cv2.cvtColor(first.image, cv2.COLOR_BGR2GRAY), None)
    keys_b, desc_b = orb.detectAndCompute(cv2.cvtColor(second.image, cv2.COLOR_BGR2GRAY), None)
    assert len(keys_a) > 300 and len(keys_b) > 300
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(desc_a, desc_b)
    points_a = np.float32([keys_a[m.queryIdx].pt for m in matches])
    points_b = np.float32([keys_b[m.trainIdx].pt for m in matches])
    _, inliers = cv2.findHomography(points_a, points_b, cv2.RANSAC, 3.0)
    assert inliers is not None and int(inliers.sum()) >= 60
    # The inliers are true correspondences: the ground points behind them agree.
    inlier_a = points_a[inliers.ravel() == 1]
    inlier_b = points_b[inliers.ravel() == 1]
    ga = np.column_stack([first.ground_x[inlier_a[:, 1].round().astype(int), inlier_a[:, 0].round().astype(int)],
                          first.ground_y[inlier_a[:, 1].round().astype(int), inlier_a[:, 0].round().astype(int)]])
    gb = np.column_stack([second.ground_x[inlier_b[:, 1].round().astype(int), inlier_b[:, 0].round().astype(int)],
                          second.ground_y[inlier_b[:, 1].round().astype(int), inlier_b[:, 0].round().astype(int)]])
    assert np.median(np.linalg.norm(ga - gb, axis=1)) < 0.1


def test_covered_or_cut_markers_are_unlabelled(world, camera):
    marker = max(world.markers, key=lambda m: m.size_m)
    pose = _pose_looking_at(marker.x, marker.y, 4.0, 0.0, 90.0)
    clear = render(world, camera, pose, dynamic_objects=[])
    assert marker.id in [label.class_id for label in marker_labels(world, camera, clear)]
    yaw = math.radians(marker.yaw_deg)
    # A "person" lying over half the marker (shifted along the marker's own x axis).
    cover_half = WorldObject(C.PERSON, marker.x + 0.25 * marker.size_m * math.cos(yaw),
                             marker.y + 0.25 * marker.size_m * math.sin(yaw), marker.yaw_deg,
                             marker.size_m * 0.5, marker.size_m * 1.3, "rect", (0, 0, 200), 0)
    covered = render(world, camera, pose, dynamic_objects=[cover_half])
    assert marker.id not in [label.class_id for label in marker_labels(world, camera, covered)]
    cover_corner = WorldObject(C.PERSON, marker.x, marker.y, marker.yaw_deg, marker.size_m * 0.25,
                               marker.size_m * 0.25, "ellipse", (0, 0, 200), 0)
    dotted = render(world, camera, pose, dynamic_objects=[cover_corner])
    assert marker.id in [label.class_id for label in marker_labels(world, camera, dotted)]


def test_markers_cut_by_the_image_border_are_unlabelled_past_one_third(world, camera):
    marker = max(world.markers, key=lambda m: m.size_m)
    image_rect = np.array([[0, 0], [camera.image_width - 1, 0], [camera.image_width - 1, camera.image_height - 1],
                           [0, camera.image_height - 1]], np.float32)
    seen = {True: 0, False: 0}
    for offset in np.linspace(0.0, 4.2, 36):
        pose = _pose_looking_at(marker.x + offset, marker.y, 3.0, 90.0, 90.0)
        view = render(world, camera, pose, dynamic_objects=[])
        rvec, tvec = camera_to_world_to_rvec_tvec(pose)
        quad, _ = cv2.projectPoints(marker.corners_world(), rvec, tvec, camera.camera_matrix,
                                    camera.distortion_coefficients)
        quad = quad.reshape(-1, 2).astype(np.float32)
        inside_area, _ = cv2.intersectConvexConvex(quad, image_rect)
        fraction = inside_area / cv2.contourArea(quad)
        if abs(fraction - 2 / 3) < 0.08:
            continue  # too close to the threshold for a straight-edged reference
        labelled = marker.id in [label.class_id for label in marker_labels(world, camera, view)]
        assert labelled == (fraction > 2 / 3), (offset, fraction)
        seen[labelled] += 1
    assert seen[True] >= 3 and seen[False] >= 3
