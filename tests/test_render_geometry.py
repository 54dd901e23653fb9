"""Shading angles: Marschner's theta_i, theta_r, phi for known directions; no NaN when degenerate."""

import numpy as np
import pytest

from afhfit.render.geometry import shading_geometry

UP = np.array([[0.0, 1.0, 0.0]])  # the fibre's tangent


def angles(to_light, to_camera, tangent=UP):
    to_light = np.asarray(to_light, float) / np.linalg.norm(to_light)
    to_camera = np.asarray(to_camera, float) / np.linalg.norm(to_camera)
    geom = shading_geometry(tangent, to_camera[None], to_light[None], np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1, int))
    return float(geom.theta_i[0, 0]), float(geom.theta_r[0, 0]), float(geom.phi[0, 0])


def test_view_back_toward_the_light_has_phi_zero():
    assert angles([0, 0, 1], [0, 0, 1]) == pytest.approx((0.0, 0.0, 0.0))


def test_straight_through_the_fibre_has_phi_pi():
    assert angles([0, 0, 1], [0, 0, -1]) == pytest.approx((0.0, 0.0, np.pi))
    assert angles([1, 0, 0], [-1, 0, 0])[2] == pytest.approx(np.pi)  # pi, never -pi


def test_inclinations_are_from_the_normal_plane():
    s, c = np.sin(np.radians(30)), np.cos(np.radians(30))
    theta_i, theta_r, phi = angles([0, s, c], [0, -np.sin(0.2), np.cos(0.2)])
    assert theta_i == pytest.approx(np.radians(30))
    assert theta_r == pytest.approx(-0.2)
    assert phi == pytest.approx(0.0, abs=1e-6)  # same azimuth


def test_azimuth_turns_right_handed_about_the_tangent():
    # a right-handed quarter turn about +y takes +z (toward the light) to +x (toward the camera)
    assert angles([0, 0, 1], [1, 0, 0])[2] == pytest.approx(np.pi / 2)
    assert angles([0, 0, 1], [-1, 0, 0])[2] == pytest.approx(-np.pi / 2)
    assert angles([0, 0, 1], [1, 0, 0], tangent=-UP)[2] == pytest.approx(-np.pi / 2)


def test_direction_along_the_tangent_is_finite():
    theta_i, theta_r, phi = angles([0, 1, 0], [0, 0, 1])
    assert theta_i == pytest.approx(np.pi / 2)
    assert np.isfinite([theta_i, theta_r, phi]).all()


def test_shapes_per_fragment_and_light():
    rng = np.random.default_rng(0)
    t = rng.normal(size=(7, 3))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    w = rng.normal(size=(7, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    lights = np.eye(3)
    geom = shading_geometry(t, w, lights, np.ones((7, 3)), np.full((7, 3), 2.0), np.arange(7))
    assert geom.theta_i.shape == geom.phi.shape == geom.hair_count.shape == geom.hairs_behind.shape == (7, 3)
    assert geom.theta_r.shape == geom.strand_random.shape == (7, 1)
    assert geom.theta_i.dtype == np.float32
    assert np.all((geom.strand_random >= 0) & (geom.strand_random < 1))
