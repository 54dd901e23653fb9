"""Projection: Mitsuba 3's perspective sensor (CONTRACT.md), by hand and against Mitsuba itself."""

import numpy as np
import pytest

from afhfit.render.camera import direction_to_camera, project
from afhfit.scene import Camera


def camera(width=100, height=100, fov=90.0, origin=(0, 0, 5), target=(0, 0, 0), up=(0, 1, 0)):
    return Camera(np.array(origin, float), np.array(target, float), np.array(up, float), fov, width, height)


def test_hand_computed_pixels():
    # fov 90 horizontal: f = W / 2 = 50 px per unit of l/z; the target is 5 units away
    cam = camera()
    x, y, z = project(cam, np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-2, -1, 0], [0, 0, -5]], float))
    np.testing.assert_allclose(x, [50, 60, 50, 30, 50])  # +x on the right
    np.testing.assert_allclose(y, [50, 50, 40, 60, 50])  # +y up: smaller rows, row 0 at the top
    np.testing.assert_allclose(z, [5, 5, 5, 5, 10])


def test_non_square_film_keeps_the_horizontal_fov():
    cam = camera(width=200, height=100)  # f = 100 px
    x, y, _ = project(cam, np.array([[1.0, 1.0, 0.0]]))
    np.testing.assert_allclose([x[0], y[0]], [120.0, 30.0])


def test_look_at_frame_from_the_side():
    # from +x looking at the origin, up +y: the camera's right is -z
    cam = camera(origin=(5, 0, 0))
    x, y, _ = project(cam, np.array([[0, 0, -1.0], [0, 1.0, 0]]))
    np.testing.assert_allclose([x[0], y[1]], [60.0, 40.0])


def test_direction_to_camera_is_unit_and_points_at_the_origin():
    cam = camera(origin=(1, 2, 3))
    points = np.array([[0, 0, 0], [1, 2, 1], [4, 6, 3.0]])
    w = direction_to_camera(cam, points)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0)
    np.testing.assert_allclose(w[1], [0, 0, 1.0])
    np.testing.assert_allclose(w[2], [-0.6, -0.8, 0.0])


def test_projection_matches_mitsuba_sensor_rays():
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    cam = camera(width=48, height=32, fov=35.0, origin=(0.7, 1.2, 6.0), target=(0.1, -0.3, 0.2), up=(0.1, 1.0, 0.0))
    sensor = mi.load_dict({
        "type": "perspective", "fov": cam.fov, "fov_axis": "x",
        "to_world": mi.ScalarTransform4f().look_at(origin=cam.origin.tolist(), target=cam.target.tolist(), up=cam.up.tolist()),
        "film": {"type": "hdrfilm", "width": cam.width, "height": cam.height},
    })
    film = np.random.default_rng(0).uniform(0, 1, (20, 2))
    points = []
    for u, v in film:
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
        points.append(np.array(ray.o) + 3.0 * np.array(ray.d))
    x, y, _ = project(cam, np.array(points))
    np.testing.assert_allclose(x, film[:, 0] * cam.width, atol=1e-3)
    np.testing.assert_allclose(y, film[:, 1] * cam.height, atol=1e-3)
