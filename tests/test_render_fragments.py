"""Fragments: fractional coverage of sub-pixel fibres, front-to-back compositing, dropping."""

import numpy as np
import pytest

from afhfit.groom.strands import Groom
from afhfit.render.camera import focal_length
from afhfit.render.fragments import rasterise, sort_order
from afhfit.scene import Camera

DISTANCE = 5.0


def camera(size=64, fov=30.0):
    return Camera(np.array([0, 0, DISTANCE]), np.zeros(3), np.array([0, 1.0, 0]), fov, size, size)


def fibres(*segments, diameter=0.01) -> Groom:
    """Straight two-point fibres given as (start, end) world points; one strand each."""
    points = np.array([p for segment in segments for p in segment], dtype=np.float32)
    diameters = np.broadcast_to(np.repeat(np.atleast_1d(diameter), 2), len(points)).astype(np.float32)
    return Groom(points, diameters, np.arange(0, len(points) + 1, 2))


def world_at(cam, col, row, depth):
    """The world point at film position (col, row) and camera depth ``depth`` (camera on +z)."""
    f = focal_length(cam)
    return np.array([(col - cam.width / 2) * depth / f, (cam.height / 2 - row) * depth / f, DISTANCE - depth])


def capped_length(start, end, diameter):
    """Length with Mitsuba's round end caps counted in: pi/8 of the diameter at each end."""
    return np.linalg.norm(np.asarray(end) - np.asarray(start)) + np.pi / 4 * diameter


def silhouette_width(cam, diameter, point):
    """Film width of a fibre parallel to the film through ``point``: d f sqrt(z^2 + u^2) / z^2,
    u the offset across the fibre (the tangent lines from the eye to its circular section)."""
    z = DISTANCE - point[2]
    return diameter * focal_length(cam) * np.sqrt(z**2 + point[1] ** 2) / z**2


@pytest.mark.parametrize("antialias", [1, 2, 3])
def test_thin_fibre_coverage_integrates_to_its_projected_area(antialias):
    cam = camera()
    start, end = np.array([-0.5, 0.1, 0.0]), np.array([0.5, 0.1, 0.0])
    frags = rasterise(cam, fibres((start, end)), antialias, min_weight=1e-6)
    length_px = capped_length(start, end, 0.01) * focal_length(cam) / DISTANCE
    area = length_px * silhouette_width(cam, 0.01, start)
    assert silhouette_width(cam, 0.01, start) < 0.5  # sub-pixel: covers pixels fractionally
    assert frags.alpha.sum() == pytest.approx(area, rel=1e-5)
    assert frags.weight.sum() == pytest.approx(area, rel=1e-5)
    assert frags.alpha.max() < 1.0


def test_wide_fibre_covers_whole_pixels_and_keeps_its_area():
    cam = camera()
    start, end = world_at(cam, 10, 32, DISTANCE), world_at(cam, 50, 32, DISTANCE)
    diameter = 4.0 * DISTANCE / focal_length(cam)  # about 4 pixels wide
    frags = rasterise(cam, fibres((start, end), diameter=diameter), 2, min_weight=1e-6)
    width = silhouette_width(cam, diameter, start)
    length_px = capped_length(start, end, diameter) * focal_length(cam) / DISTANCE
    assert frags.alpha.sum() == pytest.approx(length_px * width, rel=1e-4)
    np.testing.assert_allclose(frags.alpha[31:33, 12:48], 1.0, atol=1e-6)  # the middle rows: covered


def test_two_crossing_fibres_composite_front_to_back():
    cam = camera()
    col, row = 32, 20
    # back fibre (listed first): vertical through column 32's centre, 6 units from the camera;
    # front fibre: horizontal along row 20's centre, 5 units away, ends on pixel edges. Both half a
    # pixel wide, so that each covers two of the pixel's four columns (rows) of mask sub-samples
    back = (world_at(cam, col + 0.5, 5, 6.0), world_at(cam, col + 0.5, 40, 6.0))
    front = (world_at(cam, 10, row + 0.5, 5.0), world_at(cam, 50, row + 0.5, 5.0))
    d_back, d_front = 0.5 * 6.0 / focal_length(cam), 0.5 * 5.0 / focal_length(cam)
    frags = rasterise(cam, fibres(back, front, diameter=np.array([d_back, d_front])), 1, min_weight=1e-6)
    a_front = silhouette_width(cam, d_front, front[0])  # one pixel of length times the width
    a_back = d_back * focal_length(cam) * np.sqrt(6.0**2 + back[0][0] ** 2) / 6.0**2
    here = frags.pixel == row * cam.width + col
    weight = dict(zip(frags.strand_id[here], frags.weight[here]))
    assert weight[1] == pytest.approx(a_front, rel=1e-4)
    # the front fibre covers half of the back one's sub-samples: its exact area, half seen
    assert weight[0] == pytest.approx(0.5 * a_back, rel=1e-4)
    assert weight[0] == pytest.approx(a_back * (1 - a_front), rel=1e-2)  # the area it hides (to perspective)
    assert frags.alpha[row, col] == pytest.approx(a_front + 0.5 * a_back, rel=1e-4)
    # elsewhere on the back fibre nothing is in front
    other = frags.pixel == (row + 5) * cam.width + col
    assert frags.weight[other].sum() == pytest.approx(a_back, rel=1e-4)


@pytest.mark.parametrize("behind_offset, hidden", [(0.625, False), (0.375, True)])
def test_a_fibre_beside_another_is_seen_whole_and_one_behind_it_not_at_all(behind_offset, hidden):
    """Fibres a quarter of a pixel wide along one pixel row: the front one over the row's second
    quarter, the back one over the third (side by side) or the second (right behind). Compositing
    by areas alone would see 3/4 of the back one either way."""
    cam = camera()
    row = 20
    front = (world_at(cam, 10, row + 0.375, 5.0), world_at(cam, 50, row + 0.375, 5.0))
    back = (world_at(cam, 10, row + behind_offset, 6.0), world_at(cam, 50, row + behind_offset, 6.0))
    diameters = np.array([0.25 * 5.0, 0.25 * 6.0]) / focal_length(cam)
    frags = rasterise(cam, fibres(front, back, diameter=diameters), 1, min_weight=1e-6)
    pixels = (frags.pixel >= row * cam.width + 12) & (frags.pixel < row * cam.width + 48)
    area_back = silhouette_width(cam, diameters[1], back[0]) * 36  # 36 pixels of its length
    seen_back = frags.weight[pixels & (frags.strand_id == 1)].sum()
    assert seen_back == pytest.approx(0.0 if hidden else area_back, rel=1e-3, abs=1e-6)


def test_fragment_geometry_is_on_the_fibre():
    cam = camera()
    start, end = np.array([-0.4, -0.3, 0.2]), np.array([0.3, 0.4, -0.5])
    frags = rasterise(cam, fibres((start, end), diameter=0.02), 2, min_weight=1e-4)
    axis = (end - start) / np.linalg.norm(end - start)
    np.testing.assert_allclose(frags.tangent, np.broadcast_to(axis, frags.tangent.shape), atol=1e-5)
    offset = frags.position - start
    along = offset @ axis
    np.testing.assert_allclose(np.linalg.norm(offset - along[:, None] * axis, axis=1), 0.0, atol=1e-5)
    cap = np.pi / 8 * 0.02
    assert np.all((along > -cap - 1e-4) & (along < np.linalg.norm(end - start) + cap + 1e-4))
    np.testing.assert_allclose(frags.diameter, 0.02, rtol=1e-6)


def test_fibres_behind_an_opaque_one_are_dropped_and_accounted_for():
    cam = camera()
    wide = 6.0 * DISTANCE / focal_length(cam)
    front = (world_at(cam, 10, 32, 5.0), world_at(cam, 50, 32, 5.0))
    behind = [(world_at(cam, 20 + k, 31, 6.0), world_at(cam, 20 + k, 33.5, 6.0)) for k in range(5)]
    frags = rasterise(cam, fibres(front, *behind, diameter=[wide] + [0.02] * 5), 2, min_weight=1e-3)
    assert set(frags.strand_id.tolist()) == {0}  # only the front fibre remains
    assert frags.stats["dropped_weight_fraction"] < 1e-6
    np.testing.assert_allclose(frags.alpha[31:33, 12:48], 1.0, atol=1e-6)

def test_a_thick_mat_of_thin_fibres_is_opaque():
    """Ten layers of sub-pixel fibres in random directions over a square: every pixel well inside
    it is covered (transmittance through fibres at random ~ e^-10). The
    sampled masks make a covered cell's weights add up to 1 only on average; capped at 1 where
    they exceed it and left where they fall short, the pixels read 0.97 instead."""
    cam = camera()
    rng = np.random.default_rng(0)
    n = 6000
    middle = rng.uniform(-0.35, 0.35, (n, 2))
    angle = rng.uniform(0.0, np.pi, n)
    half = 0.5 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    depth = rng.uniform(-0.5, 0.5, n)
    starts = np.column_stack([middle - 0.2 * half, depth])
    ends = np.column_stack([middle + 0.2 * half, depth])
    frags = rasterise(cam, fibres(*zip(starts, ends), diameter=np.full(n, 0.004)), 2, min_weight=1e-4)
    inside = frags.alpha[26:38, 26:38]  # film rows and columns of world x, y within 0.25 of the middle
    assert inside.min() > 0.99
    assert inside.mean() == pytest.approx(1.0, abs=2e-3)


def test_light_fragments_are_dropped_but_stay_in_alpha():
    cam = camera()
    thin = (np.array([-0.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]))
    frags = rasterise(cam, fibres(thin, diameter=1e-4), 1, min_weight=1e-2)  # covers ~0.002 per pixel
    assert len(frags.weight) == 0
    assert frags.stats["dropped_fragments"] + frags.stats["negligible_cell_entries"] > 0
    assert frags.stats["dropped_weight_fraction"] == pytest.approx(1.0)
    assert frags.alpha.sum() > 0


def test_nothing_in_view_gives_no_fragments():
    frags = rasterise(camera(), fibres((np.array([0, 0, 9.0]), np.array([0, 1, 9.0]))), 2, 1e-3)
    assert len(frags.weight) == 0 and frags.alpha.sum() == 0


def test_sort_order_is_a_stable_argsort():
    key = np.random.default_rng(0).integers(0, 50, 1000)
    np.testing.assert_array_equal(sort_order(key, 50), np.argsort(key, kind="stable"))
