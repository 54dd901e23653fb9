"""Shadow rays against the fibres: analytic cases, and agreement with Mitsuba's own intersector."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from afhfit.groom.strands import Groom
from afhfit.render.shadow_rays import (FibreScene, blockers_across_width, first_blockers, inclination_per_turn2, nearest_on_axis, ray_starts,
                                      width_rays)
from afhfit.render.shadows import segment_starts
from afhfit.shading.base import WIDTH_PARTS
from test_render_shadows import LIGHT, points_on, strands, wavy_groom

DIAMETER = 0.01


def own_segments(groom: Groom, position: np.ndarray, strand_id: np.ndarray) -> np.ndarray:
    """The segment of its strand (its first point's index) nearest each point ``position`` (the
    renderer has it from the camera's rays: Fragments.segment)."""
    start, end = groom.offsets[strand_id], groom.offsets[strand_id + 1] - 1  # a strand's segments: [start, end)
    p = position.astype(np.float64)
    best, nearest = np.full(len(p), np.inf), start.copy()
    for k in range(int(np.max(end - start))):
        a = np.minimum(start + k, end - 1)
        distance = np.sum((nearest_on_axis(groom, p, a)[0] - p) ** 2, axis=1)
        closer = (distance < best) & (start + k < end)
        best, nearest = np.where(closer, distance, best), np.where(closer, a, nearest)
    return nearest


def lit_directly(fibres, direction, starts) -> np.ndarray:
    """Whether each ray of ``starts`` toward the light leaves the groom unblocked."""
    return first_blockers(fibres, direction, starts) < 0


def lit_across_width(fibres, direction, rays, parts=None) -> np.ndarray:
    """(WIDTH_PARTS, F): whether the light reaches each part asked for (False where not asked)."""
    blockers = blockers_across_width(fibres, direction, rays, parts)
    return (blockers < 0) if parts is None else (blockers < 0) & parts


def crossing_pair(offset: float) -> tuple[Groom, np.ndarray, np.ndarray]:
    """Fibre 0 along x through the origin; fibre 1 along z, 0.2 toward the light from the origin
    and ``offset`` (in fibre radii) aside from the light's line through it. Returns the groom, a
    point on fibre 0 at the origin and its tangent."""
    w = LIGHT
    aside = np.cross(w, [0.0, 0.0, 1.0])
    aside /= np.linalg.norm(aside)
    centre = -0.2 * w + offset * 0.5 * DIAMETER * aside
    along_x = np.linspace(-0.5, 0.5, 5)[:, None] * [1.0, 0.0, 0.0]
    along_z = centre + np.linspace(-0.5, 0.5, 5)[:, None] * [0.0, 0.0, 1.0]
    return strands(np.stack([along_x, along_z]), DIAMETER), np.zeros((1, 3))


@pytest.mark.parametrize("offset, lit", [(0.0, False), (0.8, False), (1.2, True), (-1.2, True), (3.0, True)])
def test_a_fibre_in_front_blocks_the_light_within_its_radius(offset, lit):
    groom, point = crossing_pair(offset)
    result = lit_directly(FibreScene(groom), LIGHT, ray_starts(groom, point, own_segments(groom, point, np.zeros(1, np.int64))))
    assert bool(result[0]) == lit


@pytest.mark.parametrize("degrees_from_light", [90.0, 30.0, 5.0, 1.0])
def test_a_lone_fibre_never_shadows_itself(degrees_from_light):
    """Even with the light nearly along the fibre, and at its bends. (Exactly along it, a ray
    that a round fibre would keep inside itself runs through its edge-on bands further along
    the strand and meets them: the one case the bands do not model.)"""
    w = LIGHT
    across = np.cross(w, [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    angle = np.radians(degrees_from_light)
    direction = np.cos(angle) * w + np.sin(angle) * across
    s = np.linspace(-0.5, 0.5, 9)[:, None]
    bent = s * direction + 0.05 * s**2 * np.cross(direction, across)  # gently curved
    groom = strands(bent[None], DIAMETER)
    points, _, ids = points_on(groom, 50, np.random.default_rng(0))
    assert lit_directly(FibreScene(groom), LIGHT, ray_starts(groom, points, own_segments(groom, points, ids))).all()


def halves(h_below_0, h_above_0) -> list:
    """A value per part of the width, from h = -1 to 1: the first for the parts of h < 0."""
    return [h_below_0] * (WIDTH_PARTS // 2) + [h_above_0] * (WIDTH_PARTS // 2)


@pytest.mark.parametrize("aside, lit", [(-1.0, halves(True, False)), (1.0, halves(False, True)), (3.0, halves(True, True))])
def test_a_fibre_shadowing_half_the_width_darkens_that_half(aside, lit):
    """Fibre 0 along x, seen from +z, lit from +z; a parallel fibre 0.2 toward the light, its
    axis ``aside`` radii along y, covers y in [aside - 1, aside + 1] radii of fibre 0's width. The
    camera's h runs along t x (toward the camera) = -y: y < 0 is the h > 0 half."""
    r = 0.5 * DIAMETER
    x = np.linspace(-0.5, 0.5, 5)[:, None] * [1.0, 0.0, 0.0]
    groom = strands(np.stack([x, x + [0.0, aside * r, 0.2]]), DIAMETER)
    point, tangent = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    rays = width_rays(groom, point, tangent, np.array([DIAMETER]), own_segments(groom, point, np.zeros(1, np.int64)), np.array([[0.0, 0.0, 1.0]]))
    result = lit_across_width(FibreScene(groom), np.array([0.0, 0.0, -1.0]), rays)
    assert result.shape == (WIDTH_PARTS, 1)
    np.testing.assert_array_equal(result[:, 0], lit)


@pytest.mark.parametrize("angle", [0.0, 0.5, 1.2, np.pi / 2])
def test_inclination_per_turn2_is_that_of_the_fibre_in_the_way(angle):
    """Fibre 0 along x, lit from +z through fibre 1, 0.2 above it at ``angle`` to it across the
    whole width: every part is blocked by fibre 1, and inclination_per_turn2 is sin^2(angle) (the
    light crosses both fibres squarely); without fibre 1 nothing is blocked and it is 0."""
    t = np.linspace(-0.5, 0.5, 5)[:, None]
    below = t * [1.0, 0.0, 0.0]
    above = t * [np.cos(angle), np.sin(angle), 0.0] + [0.0, 0.0, 0.2]
    point, tangent = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    for fibres_drawn, blocked in ((np.stack([below, above]), True), (below[None], False)):
        groom = strands(fibres_drawn, DIAMETER)
        rays = width_rays(groom, point, tangent, np.array([DIAMETER]), own_segments(groom, point, np.zeros(1, np.int64)),
                          np.array([[0.0, 0.0, 1.0]]))
        blockers = blockers_across_width(FibreScene(groom), np.array([0.0, 0.0, -1.0]), rays)
        assert np.all((blockers >= 0) == blocked)
        if blocked:
            assert np.all(np.searchsorted(groom.offsets, blockers, side="right") - 1 == 1)  # fibre 1's segments
        value = inclination_per_turn2(groom, tangent, np.array([0.0, 0.0, 1.0]), blockers, np.ones((1, WIDTH_PARTS), np.float32))
        np.testing.assert_allclose(value, [np.sin(angle) ** 2 if blocked else 0.0], atol=1e-6)


def _turned(t, b, w, turn):
    """The inclination (radians) of the light w rotated by ``turn`` about the unit axis b to the unit axis t."""
    rotated = w * np.cos(turn) + np.cross(b, w) * np.sin(turn) + b * (b @ w) * (1.0 - np.cos(turn))
    return np.arcsin(np.clip(rotated @ t, -1.0, 1.0))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_inclination_per_turn2_is_the_squared_slope_of_a_turn(seed):
    """Against finite differences of a real rotation: the light w turned by +-1e-4 rad about the
    blocker's axis b (Rodrigues), its inclination to t differenced; the formula's bound
    1 - (w . b)^2 holds everywhere. One blocked part per case: a single segment as blocker."""
    rng = np.random.default_rng(seed)
    t, b, w = (v / np.linalg.norm(v) for v in rng.normal(size=(3, 3)))
    h = 1e-4
    slope = (_turned(t, b, w, h) - _turned(t, b, w, -h)) / (2 * h)
    groom = strands(np.stack([np.stack([np.zeros(3), b])]), DIAMETER)
    blockers = np.full((WIDTH_PARTS, 1), -1, np.int64)
    blockers[0] = 0
    share = np.zeros((1, WIDTH_PARTS), np.float32)
    share[0, 0] = 1.0
    value = inclination_per_turn2(groom, t[None].astype(np.float32), w, blockers, share)[0]
    assert value <= 1.0 - (w @ b) ** 2 + 1e-5
    if abs(w @ t) < 0.95:  # away from the pole, where theta is smooth in the turn
        np.testing.assert_allclose(value, slope**2, rtol=1e-3, atol=1e-5)


def test_only_the_parts_asked_for_are_cast():
    """blockers_across_width(..., parts) casts the parts asked for, as the whole cast finds them,
    and reads the others unblocked (prepare.py asks for the parts the camera sees, and reads them unlit)."""
    r = 0.5 * DIAMETER
    x = np.linspace(-0.5, 0.5, 5)[:, None] * [1.0, 0.0, 0.0]
    groom = strands(np.stack([x, x + [0.0, -r, 0.2], x + [0.0, 8 * r, 0.0]]), DIAMETER)
    point, tangent = np.array([[0.0, 0.0, 0.0], [0.0, 8 * r, 0.0]]), np.array([[1.0, 0.0, 0.0]] * 2)
    segment, to_camera = own_segments(groom, point, np.array([0, 2])), np.array([[0.0, 0.0, 1.0]] * 2)
    rays = width_rays(groom, point, tangent, np.full(2, DIAMETER), segment, to_camera)
    fibres, light = FibreScene(groom), np.array([0.0, 0.0, -1.0])
    whole = lit_across_width(fibres, light, rays)
    parts = np.random.default_rng(1).random(whole.shape) < 0.5
    asked = width_rays(groom, point, tangent, np.full(2, DIAMETER), segment, to_camera, parts)
    assert len(asked.origin) == parts.sum()
    np.testing.assert_array_equal(lit_across_width(fibres, light, asked, parts), whole & parts)
    assert whole[:, 1].all() and not whole[:, 0].all()  # the second fibre lies in no shadow, the first in half


def overlapping_pair(height: float) -> tuple[Groom, np.ndarray]:
    """Fibre 0 along x through the origin, fibre 1 parallel to it ``height`` radii above (+z):
    for height < 2 the two cross into each other. Returns the groom and the top of fibre 0's
    surface, (0, 0, r), which lies inside fibre 1 for 0 < height < 2."""
    r = 0.5 * DIAMETER
    x = np.linspace(-0.5, 0.5, 5)[:, None] * [1.0, 0.0, 0.0]
    return strands(np.stack([x, x + [0.0, 0.0, height * r]]), DIAMETER), np.array([[0.0, 0.0, r]])


@pytest.mark.parametrize("height, lit", [(1.5, True), (0.5, True), (2.5, False), (-1.5, True)])
def test_a_fibre_the_ray_starts_inside_does_not_block_it(height, lit):
    """Light from +z onto the top of fibre 0. A fibre containing that point (1.5 or 0.5 radii
    above, its axis ahead of or behind the point) is not met from inside, as Mitsuba's round
    fibres are not; one whose body lies wholly above the point (2.5) blocks the ray."""
    groom, point = overlapping_pair(height)
    result = lit_directly(FibreScene(groom), np.array([0.0, 0.0, -1.0]), ray_starts(groom, point, own_segments(groom, point, np.zeros(1, np.int64))))
    assert bool(result[0]) == lit


def test_a_fibre_around_the_ray_start_is_not_met_in_mitsuba_either(tmp_path):
    """The premise of the test above, in Mitsuba's own intersector: a ray that starts inside
    a round fibre and leaves it meets nothing; one that starts outside and passes through it
    meets it."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    from afhfit.groom.mitsuba import write_mitsuba_curves

    groom, point = overlapping_pair(1.5)
    write_mitsuba_curves(Groom(groom.points[5:], groom.diameters[5:], np.array([0, 5])), tmp_path / "fibre.txt")  # fibre 1 alone
    scene = mi.load_dict({"type": "scene", "hair": {"type": "linearcurve", "filename": str(tmp_path / "fibre.txt")}})
    up = mi.Vector3f(0.0, 0.0, 1.0)
    assert not scene.ray_test(mi.Ray3f(mi.Point3f(*map(float, point[0])), up))  # from inside (0.5 r from its axis)
    assert scene.ray_test(mi.Ray3f(mi.Point3f(*map(float, -point[0])), up))  # from below it: through it


def test_agrees_with_mitsubas_intersector(tmp_path):
    """The same rays, cast by Mitsuba against its round ``linearcurve`` fibres (the path tracer's
    own shadow test; a ray starting inside a fibre does not meet its wall): the bands facing the
    light must give the same answer wherever the ray does not graze a fibre's edge."""
    mi = pytest.importorskip("mitsuba")
    mi.set_variant("scalar_rgb")
    from afhfit.groom.mitsuba import write_mitsuba_curves

    groom = wavy_groom(n_strands=400, diameter=0.02)
    rng = np.random.default_rng(1)
    points, _, ids = points_on(groom, 1500, rng)
    ours = lit_directly(FibreScene(groom), LIGHT, ray_starts(groom, points, own_segments(groom, points, ids)))
    # the polyline itself, as the bands are (reference.mitsuba.curve_file is a B-spline's control points)
    write_mitsuba_curves(groom, tmp_path / "fibres.txt")
    scene = mi.load_dict({"type": "scene", "hair": {"type": "linearcurve", "filename": str(tmp_path / "fibres.txt")}})
    theirs = np.array([not scene.ray_test(mi.Ray3f(mi.Point3f(*map(float, p)), mi.Vector3f(*map(float, -LIGHT))))
                       for p in points])
    assert 0.2 < theirs.mean() < 0.8  # the test says something: both outcomes are common
    assert np.mean(ours == theirs) > 0.995, (ours.mean(), theirs.mean())  # all 1500 agree (the ribbons: 99.4%)


def test_first_hits_are_the_nearest_band_a_ray_crosses():
    """FibreScene.first_hits (Embree's flat curves through ctypes, 16-ray packets) against a
    direct computation: a ray meets a segment where it passes within the radius of its axis, seen
    along the ray, at the depth of that axis point; the first hit is the nearest of those ahead.
    Rays start anywhere, also within a radius or two of a fibre (Embree's own curves would step
    over those: FibreScene starts each ray behind its origin)."""
    rng = np.random.default_rng(2)
    start = rng.uniform(-1, 1, (300, 1, 3))
    groom = strands(start + np.linspace(0, 1, 3)[None, :, None] * rng.normal(0, 0.3, (300, 1, 3)), 0.02)
    near = groom.points[rng.integers(0, groom.n_points, 500)] + rng.normal(0, 0.01, (500, 3))  # beside a fibre
    origin = np.concatenate([rng.uniform(-1.2, 1.2, (1500, 3)), near])
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    segment, distance = FibreScene(groom).first_hits(origin, direction)

    first = segment_starts(groom)
    p0, p1 = groom.points[first].astype(np.float64), groom.points[first + 1].astype(np.float64)
    across = lambda v: v - (v @ direction)[..., None] * direction  # noqa: E731  (the plane across the ray)
    a, b = across(p0)[None] - across(origin)[:, None], across(p1 - p0)[None]  # (rays, segments, 3)
    s = np.clip(-np.sum(a * b, -1) / np.maximum(np.sum(b * b, -1), 1e-30), 0, 1)
    miss = np.linalg.norm(a + s[..., None] * b, axis=-1)
    depth = (p0 + s[..., None] * (p1 - p0) - origin[:, None]) @ direction
    radius = 0.5 * 0.02
    hit = (miss < radius) & (depth > 0)
    nearest = np.where(hit, depth, np.inf).min(axis=1)
    # no ray grazing a band's edge or meeting two bands at nearly the same depth: those may go either way
    clear_cut = ~np.any((np.abs(miss - radius) < 1e-4) & (depth > 0), axis=1)
    second = np.sort(np.where(hit, depth, np.inf), axis=1)[:, 1]
    clear_cut &= second - np.where(np.isfinite(nearest), nearest, 0.0) > 1e-3
    assert clear_cut.mean() > 0.95 and 0.2 < np.isfinite(nearest).mean() < 0.9  # both outcomes common
    expected = np.where(np.isfinite(nearest), first[np.argmin(np.where(hit, depth, np.inf), axis=1)], -1)
    np.testing.assert_array_equal(segment[clear_cut], expected[clear_cut])
    met = clear_cut & (segment >= 0)
    np.testing.assert_allclose(distance[met], nearest[met], atol=2e-3)  # within the band's bend (a radius)


def test_a_strand_shadows_its_own_far_part():
    """A strand folded back over itself: the far part, 0.2 toward the light, is in the way."""
    w = LIGHT
    across = np.cross(w, [0.0, 1.0, 0.0])
    across /= np.linalg.norm(across)
    s = np.linspace(-0.5, 0.5, 6)[:, None]
    near, far = s * across, -0.2 * w + s[::-1] * across  # one strand: out along `near`, back along `far`
    groom = strands(np.concatenate([near, far])[None], DIAMETER)
    point = 0.1 * across[None]
    segment = own_segments(groom, point, np.zeros(1, np.int64))
    assert not lit_directly(FibreScene(groom), LIGHT, ray_starts(groom, point, segment))[0]


def test_casting_beyond_the_own_band_first_gives_the_whole_rays_answer():
    """lit_directly casts the stretch past the ray's own band first and the stretch before it only
    where the first is clear; on a dense groom, from points on the side of each fibre facing away
    from the light (so that every ray crosses its own band: the case the split is for), that is
    the answer of one cast along the whole ray."""
    from afhfit.render.shadow_rays import cast_past_own_fibres, own_band_distance, seen_surface

    groom = wavy_groom(n_strands=300, diameter=0.02)
    axis_points, tangent, ids = points_on(groom, 2000, np.random.default_rng(5))
    away_from_light = np.broadcast_to(LIGHT, axis_points.shape)
    points = seen_surface(axis_points, tangent, np.full(len(ids), 0.02), away_from_light, h=0.3)
    segment = own_segments(groom, points, ids)
    fibres = FibreScene(groom)
    whole = cast_past_own_fibres(fibres, points, -LIGHT, segment)
    assert 0.2 < np.mean(whole < 0) < 0.8  # both outcomes common
    starts = ray_starts(groom, points, segment)
    found = first_blockers(fibres, LIGHT, starts)
    np.testing.assert_array_equal(found < 0, whole < 0)
    assert np.mean(found[whole >= 0] == whole[whole >= 0]) > 0.95  # the same fibre, but where one in the own band's stretch came first
    assert np.mean(own_band_distance(starts, -LIGHT) > 0) > 0.99  # every ray crossed its own fibre
