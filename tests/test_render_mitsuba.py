"""The renderer's visibility against Mitsuba 3 (scalar_rgb): same film positions, same silhouettes.

Small and quick: a 64 x 48 film, a handful of fibres one to three pixels wide at several depths
and angles, 256 samples per pixel of which only the alpha (coverage) is compared.
"""

import numpy as np
import pytest

pytest.importorskip("mitsuba")

from afhfit.groom.strands import Groom  # noqa: E402
from afhfit.reference import BLOND_HAIR, render_reference  # noqa: E402
from afhfit.render.camera import project  # noqa: E402
from afhfit.render.fragments import visible_fragments  # noqa: E402
from afhfit.scene import scene_from_dict  # noqa: E402

FIBRES = [  # (start, end, diameter)
    ((-1.1, 0.55, 0.2), (1.0, 0.45, -0.1), 0.04),
    ((-0.55, -0.9, -0.6), (-0.45, 0.8, 0.3), 0.05),
    ((0.2, -0.8, 0.4), (1.0, 0.1, -0.5), 0.03),
    ((0.3, -0.3, 0.9), (0.75, -0.45, 0.9), 0.06),
]


def make_scene():
    return scene_from_dict({
        "camera": {"origin": [0.4, 0.3, 5.0], "target": [0.0, 0.0, 0.0], "up": [0.05, 1.0, 0.0], "fov": 32.0,
                   "width": 64, "height": 48},
        "light": [{"name": "key", "direction": [0.2, -0.3, -1.0]}],
    })


def make_groom() -> Groom:
    """Each fibre as a polyline of 8 points (Mitsuba joins linear curves at their control points)."""
    t = np.linspace(0, 1, 8)[:, None]
    points = np.concatenate([np.array(a) + t * (np.array(b) - np.array(a)) for a, b, _ in FIBRES])
    diameters = np.repeat([d for _, _, d in FIBRES], 8)
    return Groom(points.astype(np.float32), diameters.astype(np.float32), np.arange(0, len(points) + 1, 8))


@pytest.fixture(scope="module")
def alphas():
    scene, groom = make_scene(), make_groom()
    ours = visible_fragments(scene.camera, groom, antialias=4, min_weight=1e-4).alpha
    theirs = render_reference(scene, groom, scene.lights[0], bsdf=BLOND_HAIR, spp=1024, max_depth=2,
                              variant="scalar_rgb")[:, :, 3]
    return scene, ours, theirs


def fibre_mask(scene, index, radius=3.0):
    """Pixels whose centre is within ``radius`` pixels of fibre ``index``'s projected axis."""
    start, end, _ = FIBRES[index]
    x, y, _ = project(scene.camera, np.array([start, end], float))
    cols, rows = np.meshgrid(np.arange(scene.camera.width) + 0.5, np.arange(scene.camera.height) + 0.5)
    d = np.array([x[1] - x[0], y[1] - y[0]])
    t = np.clip(((cols - x[0]) * d[0] + (rows - y[0]) * d[1]) / (d @ d), 0, 1)
    return np.hypot(cols - x[0] - t * d[0], rows - y[0] - t * d[1]) < radius


def centroid(alpha, mask):
    rows, cols = np.nonzero(mask)
    w = alpha[rows, cols]
    return np.array([np.sum(w * (cols + 0.5)), np.sum(w * (rows + 0.5))]) / w.sum()


def test_projected_positions_agree_within_half_a_pixel(alphas):
    scene, ours, theirs = alphas
    # the fibres' middles are where both renders put them (each fibre's pixels apart from the others')
    for index in (0, 1, 2):
        mask = fibre_mask(scene, index)
        for other in set(range(len(FIBRES))) - {index}:
            mask &= ~fibre_mask(scene, other, radius=4.0)
        assert np.linalg.norm(centroid(ours, mask) - centroid(theirs, mask)) < 0.5


def test_silhouettes_overlap(alphas):
    _, ours, theirs = alphas
    a, b = ours > 0.5, theirs > 0.5
    iou = np.count_nonzero(a & b) / np.count_nonzero(a | b)
    assert iou >= 0.95, iou
    assert ours.sum() == pytest.approx(theirs.sum(), rel=0.05)  # the same total coverage
