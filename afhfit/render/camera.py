"""World -> pixel projection of Mitsuba 3's ``perspective`` sensor (CONTRACT.md, camera conventions).

Mitsuba builds the camera frame with ``look_at(origin, target, up)``::

    forward = normalise(target - origin)
    left    = normalise(cross(up, forward))
    up'     = cross(forward, left)

and maps a camera-space point (l, u, z) = ((p - origin) . left, . up', . forward) to the film by
``perspective(fov_x)`` followed by ``scale(-1/2, -aspect/2) translate(-1, -1/aspect)``. In pixels
(film coordinates, row 0 at the top, pixel (col, row) covering [col, col+1) x [row, row+1))::

    x = W/2 - f l / z,    y = H/2 - f u / z,    f = W / (2 tan(fov_x / 2))

so a point on the camera's right (negative ``left``) lands on the right of the image.
"""

from __future__ import annotations

import numpy as np

from ..scene import Camera

NEAR_CLIP = 1e-2  # Mitsuba's default near_clip: nothing closer to the camera is seen


def camera_frame(camera: Camera) -> np.ndarray:
    """The rows (left, up', forward) of Mitsuba's ``look_at`` frame, (3, 3) float64."""
    forward = _unit(np.asarray(camera.target, np.float64) - np.asarray(camera.origin, np.float64))
    left = _unit(np.cross(np.asarray(camera.up, np.float64), forward))
    return np.stack([left, np.cross(forward, left), forward])


def focal_length(camera: Camera) -> float:
    """Pixels per unit of l/z: ``f = W / (2 tan(fov_x / 2))``."""
    return camera.width / (2.0 * np.tan(np.radians(camera.fov) / 2.0))


def to_camera_space(camera: Camera, points: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> camera coordinates (l, u, z): left, up and depth along the view."""
    offset = np.asarray(points, np.float64) - np.asarray(camera.origin, np.float64)
    return np.einsum("...j,kj->...k", offset, camera_frame(camera))  # einsum: no BLAS threads to wait for


def project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (..., 3) -> film coordinates ``x`` (column), ``y`` (row) in pixels and depth ``z``.

    Only meaningful where ``z > NEAR_CLIP``; callers drop the rest.
    """
    q = to_camera_space(camera, points)
    z = q[..., 2]
    f = focal_length(camera)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = camera.width / 2.0 - f * q[..., 0] / z
        y = camera.height / 2.0 - f * q[..., 1] / z
    return x, y, z


def ray_directions(camera: Camera, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Unit world directions (N, 3) of the camera rays through film positions ``x``, ``y``
    (pixels): the inverse of :func:`project`, l / z = (W/2 - x) / f, u / z = (H/2 - y) / f."""
    f = focal_length(camera)
    local = np.stack([(camera.width / 2.0 - x) / f, (camera.height / 2.0 - y) / f, np.ones(len(x))], axis=1)
    return _unit(local @ camera_frame(camera))


def direction_to_camera(camera: Camera, points: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) from each point toward the camera origin (omega_r of the shading)."""
    return _unit(np.asarray(camera.origin, np.float64) - np.asarray(points, np.float64))


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(norm, np.finfo(np.float64).tiny)
