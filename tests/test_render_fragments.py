"""Fragments from camera rays: coverage of sub-pixel fibres, occlusion by round surfaces, the
seen parts of the width, dropping."""

import numpy as np
import pytest

from afhfit.groom.strands import Groom
from afhfit.render.camera import focal_length, project, ray_directions
from afhfit.render.fragments import SAMPLES_PER_ANTIALIAS, TILE, hair_tiles, visible_fragments
from afhfit.render.prepare import seen_share
from afhfit.scene import Camera
from afhfit.shading.base import WIDTH_PARTS

DISTANCE = 5.0


def camera(size=64, fov=30.0, distance=DISTANCE):
    return Camera(np.array([0, 0, distance]), np.zeros(3), np.array([0, 1.0, 0]), fov, size, size)


def fibres(*segments, diameter=0.01) -> Groom:
    """Straight two-point fibres given as (start, end) world points; one strand each."""
    points = np.array([p for segment in segments for p in segment], dtype=np.float32)
    diameters = np.repeat(np.broadcast_to(np.atleast_1d(diameter), len(segments)), 2).astype(np.float32)
    return Groom(points, diameters, np.arange(0, len(points) + 1, 2))


def world_at(cam, col, row, depth):
    """The world point at film position (col, row) and camera depth ``depth`` (camera on +z)."""
    f = focal_length(cam)
    return np.array([(col - cam.width / 2) * depth / f, (cam.height / 2 - row) * depth / f, DISTANCE - depth])


def capped_length(start, end, diameter):
    """Length with the round end caps counted in (half a disc of radius r at each end has the
    area of the fibre's width 2r times pi r / 4)."""
    return np.linalg.norm(np.asarray(end) - np.asarray(start)) + np.pi / 4 * diameter


def silhouette_width(cam, diameter, point):
    """Film width of a fibre parallel to the film through ``point``: d f sqrt(z^2 + u^2) / z^2,
    u the offset across the fibre (the tangent lines from the eye to its circular section)."""
    z = DISTANCE - point[2]
    return diameter * focal_length(cam) * np.sqrt(z**2 + point[1] ** 2) / z**2


def test_ray_directions_invert_the_projection():
    cam = Camera(np.array([0.4, 0.3, 5.0]), np.zeros(3), np.array([0.05, 1.0, 0.0]), 32.0, 64, 48)
    x, y = np.random.default_rng(0).uniform(0, 64, 50), np.random.default_rng(1).uniform(0, 48, 50)
    points = cam.origin + 3.0 * ray_directions(cam, x, y)
    px, py, _ = project(cam, points)
    np.testing.assert_allclose(px, x, atol=1e-9)
    np.testing.assert_allclose(py, y, atol=1e-9)


@pytest.mark.parametrize("antialias", [1, 2])
def test_thin_fibre_coverage_integrates_to_its_projected_area(antialias):
    """The rays' coverage is the projected area to the sampling's error (a fibre a quarter pixel
    wide over 24 pixels meets about 370 of the rays at 8 x 8 a pixel, 1500 at 16 x 16)."""
    cam = camera()
    start, end = np.array([-0.5, 0.1, 0.0]), np.array([0.5, 0.1, 0.0])
    frags = visible_fragments(cam, fibres((start, end)), antialias, min_weight=1e-6)
    length_px = capped_length(start, end, 0.01) * focal_length(cam) / DISTANCE
    area = length_px * silhouette_width(cam, 0.01, start)
    assert silhouette_width(cam, 0.01, start) < 0.5  # sub-pixel: covers pixels fractionally
    assert frags.alpha.sum() == pytest.approx(area, rel=0.03 / antialias)
    assert frags.weight.sum() == pytest.approx(frags.alpha.sum(), rel=1e-6)
    assert frags.alpha.max() < 1.0


def test_wide_fibre_covers_whole_pixels_and_keeps_its_area():
    cam = camera()
    start, end = world_at(cam, 10, 32, DISTANCE), world_at(cam, 50, 32, DISTANCE)
    diameter = 4.0 * DISTANCE / focal_length(cam)  # about 4 pixels wide
    frags = visible_fragments(cam, fibres((start, end), diameter=diameter), 2, min_weight=1e-6)
    width = silhouette_width(cam, diameter, start)
    length_px = capped_length(start, end, diameter) * focal_length(cam) / DISTANCE
    assert frags.alpha.sum() == pytest.approx(length_px * width, rel=2e-3)
    np.testing.assert_array_equal(frags.alpha[31:33, 12:48], 1.0)  # the middle rows: covered


def test_two_crossing_fibres_composite_front_to_back():
    """A vertical fibre 6 units away behind a horizontal one 5 units away, each half a pixel
    wide: in the pixel where they cross, the front one shows its area and the back one its area
    less the square the front one hides."""
    cam = camera()
    col, row = 32, 20
    back = (world_at(cam, col + 0.5, 5, 6.0), world_at(cam, col + 0.5, 40, 6.0))
    front = (world_at(cam, 10, row + 0.5, 5.0), world_at(cam, 50, row + 0.5, 5.0))
    d_back, d_front = 0.5 * 6.0 / focal_length(cam), 0.5 * 5.0 / focal_length(cam)
    frags = visible_fragments(cam, fibres(back, front, diameter=np.array([d_back, d_front])), 2, min_weight=1e-6)
    a_front = silhouette_width(cam, d_front, front[0])  # one pixel of length times the width
    a_back = d_back * focal_length(cam) * np.sqrt(6.0**2 + back[0][0] ** 2) / 6.0**2
    here = frags.pixel == row * cam.width + col
    weight = dict(zip(frags.strand_id[here], frags.weight[here]))
    assert weight[1] == pytest.approx(a_front, abs=0.02)
    assert weight[0] == pytest.approx(a_back * (1 - a_front), abs=0.02)
    assert frags.alpha[row, col] == pytest.approx(a_front + a_back * (1 - a_front), abs=0.02)
    other = frags.pixel == (row + 5) * cam.width + col  # elsewhere on the back fibre nothing is in front
    assert frags.weight[other].sum() == pytest.approx(a_back, abs=0.02)


@pytest.mark.parametrize("behind_offset, hidden", [(0.625, False), (0.375, True)])
def test_a_fibre_beside_another_is_seen_whole_and_one_behind_it_not_at_all(behind_offset, hidden):
    """Fibres a quarter of a pixel wide along one pixel row: the front one over the row's second
    quarter, the back one over the third (side by side) or the second (right behind)."""
    cam = camera()
    row = 20
    front = (world_at(cam, 10, row + 0.375, 5.0), world_at(cam, 50, row + 0.375, 5.0))
    back = (world_at(cam, 10, row + behind_offset, 6.0), world_at(cam, 50, row + behind_offset, 6.0))
    diameters = np.array([0.25 * 5.0, 0.25 * 6.0]) / focal_length(cam)
    frags = visible_fragments(cam, fibres(front, back, diameter=diameters), 2, min_weight=1e-6)
    pixels = (frags.pixel >= row * cam.width + 12) & (frags.pixel < row * cam.width + 48)
    area_back = silhouette_width(cam, diameters[1], back[0]) * 36  # 36 pixels of its length
    seen_back = frags.weight[pixels & (frags.strand_id == 1)].sum()
    if hidden:
        assert seen_back < 0.01 * area_back  # rays grazing the front fibre's edge only
    else:
        assert seen_back == pytest.approx(area_back, rel=0.01)


@pytest.mark.parametrize("height, back_diameter, seen", [(-1.5, 1.0, True), (2.5, 1.0, False), (1.5, 1.0, False), (-0.5, 3.0, False)])
def test_the_camera_sees_the_nearest_surface_not_the_nearest_axis(height, back_diameter, seen):
    """Fibre 0 along x, fibre 1 parallel to it ``height`` radii of fibre 0 nearer the camera
    (far above, +z) and ``back_diameter`` times as thick. A fibre wholly below (-1.5) hides
    nothing; one above (2.5) or crossing into it from above (1.5) hides it; a fibre three times
    as thick whose axis lies *behind* fibre 0's (-0.5) but whose round surface lies in front of
    it hides it too, as Mitsuba's round fibres do (bands at the axes would show fibre 0)."""
    d = 0.05
    x = np.linspace(-0.5, 0.5, 2)[:, None] * [1.0, 0.0, 0.0]
    groom = Groom(np.concatenate([x, x + [0.0, 0.0, height * 0.5 * d]]).astype(np.float32),
                  np.array([d, d, back_diameter * d, back_diameter * d], np.float32), np.array([0, 2, 4]))
    frags = visible_fragments(camera(distance=10.0, fov=10.0), groom, 1, min_weight=1e-6)
    own = frags.weight[frags.strand_id == 0].sum()
    assert (own > 0.5 * frags.alpha.sum()) if seen else (own < 0.01 * frags.alpha.sum())


def test_a_fibre_covering_half_the_width_leaves_the_other_half_seen():
    """Fibre 0 along x seen from far above (+z); a fibre 0.2 nearer the camera, one radius toward
    -y, covers fibre 0's y < 0 half, the h > 0 one (h runs along t x (toward the camera) = -y):
    the parts' shares of the seen width lie on the h < 0 half."""
    d = 0.05
    x = np.linspace(-0.5, 0.5, 2)[:, None] * [1.0, 0.0, 0.0]
    groom = Groom(np.concatenate([x, x + [0.0, -0.5 * d, 0.2]]).astype(np.float32), np.full(4, d, np.float32), np.array([0, 2, 4]))
    frags = visible_fragments(camera(distance=10.0, fov=10.0), groom, 1, min_weight=1e-6)
    own = frags.strand_id == 0
    shares = np.average(frags.seen_across[:, own], axis=1, weights=frags.weight[own])
    np.testing.assert_allclose(shares[: WIDTH_PARTS // 2], 2.0 / WIDTH_PARTS, atol=0.02)
    np.testing.assert_allclose(shares[WIDTH_PARTS // 2:], 0.0, atol=0.02)
    np.testing.assert_allclose(frags.seen_across.sum(axis=0), 1.0, rtol=1e-5)
    np.testing.assert_allclose(seen_share(frags.seen_across), WIDTH_PARTS * frags.seen_across.T, rtol=1e-5)
    np.testing.assert_array_equal(seen_share(np.zeros((WIDTH_PARTS, 2), np.float32)), np.ones((2, WIDTH_PARTS)))  # none: alike


def test_a_fibre_seen_whole_is_seen_evenly_across_its_width():
    """h is uniform over a round fibre's projected width: every part holds 1/WIDTH_PARTS."""
    frags = visible_fragments(camera(distance=10.0, fov=10.0), fibres((np.array([-0.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])), diameter=0.05), 1, 1e-6)
    shares = np.average(frags.seen_across, axis=1, weights=frags.weight)
    np.testing.assert_allclose(shares, 1.0 / WIDTH_PARTS, atol=0.01)


def test_fragment_geometry_is_on_the_fibre():
    cam = camera()
    start, end = np.array([-0.4, -0.3, 0.2]), np.array([0.3, 0.4, -0.5])
    frags = visible_fragments(cam, fibres((start, end), diameter=0.02), 2, min_weight=1e-4)
    axis = (end - start) / np.linalg.norm(end - start)
    np.testing.assert_allclose(frags.tangent, np.broadcast_to(axis, frags.tangent.shape), atol=1e-5)
    offset = frags.position - start
    along = offset @ axis
    np.testing.assert_allclose(np.linalg.norm(offset - along[:, None] * axis, axis=1), 0.0, atol=1e-5)
    assert np.all((along > -1e-5) & (along < np.linalg.norm(end - start) + 1e-5))  # caps: their axis point is the end
    np.testing.assert_allclose(frags.diameter, 0.02, rtol=1e-6)
    assert np.all(np.diff(frags.pixel) >= 0)


def test_a_fragments_segment_is_the_one_of_its_strand_under_its_position():
    """On a bent strand of many short segments, each fragment names a segment of its own strand
    whose axis passes through its position (the shadow rays start from it and step over it)."""
    s = np.linspace(0.0, 1.0, 41)[:, None]
    bent = np.hstack([s - 0.5, 0.4 * (s - 0.5) ** 2, 0.3 * s - 0.15]).astype(np.float32)  # 40 segments
    straight = np.array([[-0.5, -0.3, 0.1], [0.5, -0.2, 0.1]], np.float32)
    groom = Groom(np.vstack([bent, straight]), np.full(43, 0.01, np.float32), np.array([0, 41, 43]))
    frags = visible_fragments(camera(), groom, 2, min_weight=1e-4)
    first, last = groom.offsets[frags.strand_id], groom.offsets[frags.strand_id + 1] - 2
    assert np.all((frags.segment >= first) & (frags.segment <= last))
    p0, p1 = groom.points[frags.segment].astype(np.float64), groom.points[frags.segment + 1].astype(np.float64)
    t = np.clip(np.sum((frags.position - p0) * (p1 - p0), axis=1) / np.sum((p1 - p0) ** 2, axis=1), 0.0, 1.0)
    off_axis = np.linalg.norm(frags.position - (p0 + t[:, None] * (p1 - p0)), axis=1)
    assert off_axis.max() < 1e-3  # segments are 0.025 long: any other segment but at a joint lies farther
    assert len(np.unique(frags.segment[frags.strand_id == 0])) > 20  # the bent strand's segments are told apart


def test_fibres_behind_an_opaque_one_are_not_seen():
    cam = camera()
    wide = 6.0 * DISTANCE / focal_length(cam)
    front = (world_at(cam, 10, 32, 5.0), world_at(cam, 50, 32, 5.0))
    behind = [(world_at(cam, 20 + k, 31, 6.0), world_at(cam, 20 + k, 33.5, 6.0)) for k in range(5)]
    frags = visible_fragments(cam, fibres(front, *behind, diameter=[wide] + [0.02] * 5), 2, min_weight=1e-3)
    assert set(frags.strand_id.tolist()) == {0}  # only the front fibre remains
    np.testing.assert_array_equal(frags.alpha[31:33, 12:48], 1.0)


def test_a_thick_mat_of_thin_fibres_is_opaque():
    """Ten layers of sub-pixel fibres in random directions over a square: every pixel well inside
    it is covered (transmittance through fibres at random ~ e^-10)."""
    cam = camera()
    rng = np.random.default_rng(0)
    n = 6000
    middle = rng.uniform(-0.35, 0.35, (n, 2))
    angle = rng.uniform(0.0, np.pi, n)
    half = 0.5 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    depth = rng.uniform(-0.5, 0.5, n)
    starts = np.column_stack([middle - 0.2 * half, depth])
    ends = np.column_stack([middle + 0.2 * half, depth])
    frags = visible_fragments(cam, fibres(*zip(starts, ends), diameter=np.full(n, 0.004)), 2, min_weight=1e-4)
    inside = frags.alpha[26:38, 26:38]  # film rows and columns of world x, y within 0.25 of the middle
    assert inside.min() > 0.99
    np.testing.assert_allclose(frags.weight.sum(), frags.alpha.sum(), rtol=1e-5)


def test_light_fragments_are_dropped_but_stay_in_alpha():
    cam = camera()
    thin = (np.array([-0.5, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]))
    frags = visible_fragments(cam, fibres(thin, diameter=4e-4), 1, min_weight=0.1)  # covers ~0.01 per pixel
    assert len(frags.weight) == 0
    assert frags.stats["dropped_fragments"] > 0
    assert frags.stats["dropped_weight_fraction"] == pytest.approx(1.0)
    assert frags.alpha.sum() > 0


def test_nothing_in_view_gives_no_fragments():
    frags = visible_fragments(camera(), fibres((np.array([0, 0, 9.0]), np.array([0, 1, 9.0]))), 2, 1e-3)
    assert len(frags.weight) == 0 and frags.alpha.sum() == 0


def test_rays_are_cast_only_in_tiles_a_fibre_may_cover():
    """hair_tiles marks every tile a fibre's tube reaches (the coverage outside them is zero) and
    leaves tiles far from any fibre out."""
    cam = camera()
    groom = fibres((np.array([-0.5, 0.1, 0.0]), np.array([0.5, 0.4, 0.0])), (np.array([0.2, -0.6, 0.5]), np.array([0.3, -0.1, -0.5])), diameter=0.05)
    tiles = hair_tiles(cam, groom)
    assert 0 < tiles.mean() < 0.5
    frags = visible_fragments(cam, groom, 1, 1e-6)
    covered_tiles = np.add.reduceat(np.add.reduceat(frags.alpha, np.arange(0, cam.height, TILE), axis=0), np.arange(0, cam.width, TILE), axis=1) > 0
    assert covered_tiles.any() and np.all(tiles[covered_tiles])
    assert frags.stats["camera_rays"] == tiles.sum() * TILE * TILE * SAMPLES_PER_ANTIALIAS**2
