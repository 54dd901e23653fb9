"""Mitsuba reference renders: the scene dict builds, renders, and follows the contract's camera.

Small and fast: scalar_rgb, a few straight fibres, 32x32 pixels, low spp.
"""

import numpy as np
import pytest

mi = pytest.importorskip("mitsuba")

from afhfit.groom.strands import Groom  # noqa: E402
from afhfit.reference import BLOND_HAIR, mitsuba_scene_dict, relative_rmse, render_reference  # noqa: E402
from afhfit.scene import scene_from_dict  # noqa: E402

SIZE = 32
HALF_WIDTH = 5.0 * np.tan(np.radians(15.0))  # camera at distance 5, horizontal fov 30 degrees


@pytest.fixture(autouse=True)
def curve_files_in_tmp(tmp_path, monkeypatch):
    """Keep the tests' curve files out of the shared cache."""
    import afhfit.reference.mitsuba

    monkeypatch.setattr(afhfit.reference.mitsuba, "CURVE_CACHE", tmp_path / "curves")


def make_scene(direction=(0.0, -0.2, -1.0)):
    return scene_from_dict({
        "camera": {"origin": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30.0,
                   "width": SIZE, "height": SIZE},
        "light": [{"name": "front", "direction": list(direction), "irradiance": [2.0, 2.0, 2.0]}],
    })


def fibres(*segments, diameter=0.05) -> Groom:
    """A groom of straight two-point fibres, each given as (start, end)."""
    points = np.array([p for segment in segments for p in segment], dtype=np.float32)
    return Groom(points, np.full(len(points), diameter, np.float32), np.arange(0, len(points) + 1, 2))


def render(groom, spp=64, seed=0):
    scene = make_scene()
    return render_reference(scene, groom, scene.lights[0], bsdf=BLOND_HAIR, spp=spp, max_depth=8,
                            seed=seed, variant="scalar_rgb")


def film_coordinate(world: float) -> float:
    """Film position (pixels from the left or top edge) of a point at ``world`` units right/up of the target."""
    return (world / HALF_WIDTH + 1.0) * SIZE / 2.0


def centroid(weights: np.ndarray) -> float:
    return float(np.sum(weights * (np.arange(len(weights)) + 0.5)) / np.sum(weights))


def test_scene_dict_matches_the_scene(tmp_path):
    scene = make_scene()
    curves = tmp_path / "c.txt"
    curves.write_text("0 -2 0 0.02\n0 -1 0 0.02\n0 1 0 0.02\n0 2 0 0.02\n")  # a B-spline needs 4 points
    d = mitsuba_scene_dict(scene, None, scene.lights[0], bsdf={"eumelanin": 0.3}, spp=4,
                           max_depth=12, seed=3, width=16, height=8, curves=[curves])
    assert d["sensor"]["fov_axis"] == "x" and d["sensor"]["fov"] == 30.0
    assert (d["sensor"]["film"]["width"], d["sensor"]["film"]["height"]) == (16, 8)
    assert d["sensor"]["film"]["pixel_format"] == "rgba"
    assert d["integrator"] == {"type": "path", "max_depth": 12, "hide_emitters": True}
    assert d["hair_00000"]["type"] == "bsplinecurve" and d["hair_bsdf"]["type"] == "hair"
    assert d["hair_00000"]["bsdf"] == {"type": "ref", "id": "hair_bsdf"}
    np.testing.assert_allclose(d["light"]["direction"], scene.lights[0].direction)
    assert mi.load_dict(d) is not None


def test_vertical_fibre_on_the_right_appears_at_the_predicted_column():
    x = 0.5
    image = render(fibres([(x, -1.0, 0.0), (x, 1.0, 0.0)]))
    assert image.shape == (SIZE, SIZE, 4) and image.dtype == np.float32
    coverage = image[:, :, 3].sum(axis=0)  # per column
    assert centroid(coverage) == pytest.approx(film_coordinate(x), abs=0.5)
    assert centroid(coverage) > SIZE / 2  # +x is on the right


def test_horizontal_fibre_above_appears_in_the_top_half_rows():
    y = 0.6
    image = render(fibres([(-1.0, y, 0.0), (1.0, y, 0.0)]))
    coverage = image[:, :, 3].sum(axis=1)  # per row; row 0 is the top of the image
    assert centroid(coverage) == pytest.approx(film_coordinate(-y), abs=0.5)
    assert centroid(coverage) < SIZE / 2


def test_alpha_is_coverage_and_zero_off_the_hair():
    diameter = 0.05
    image = render(fibres([(0.0, -1.0, 0.0), (0.0, 1.0, 0.0)], diameter=diameter), spp=128)
    alpha = image[:, :, 3]
    pixel = 2.0 * HALF_WIDTH / SIZE
    row = alpha[SIZE // 2]  # a row the fibre crosses: total coverage = its width in pixels
    assert row.sum() == pytest.approx(diameter / pixel, rel=0.2)
    off = np.abs(np.arange(SIZE) + 0.5 - SIZE / 2) > 2
    assert np.all(alpha[:, off] == 0.0)
    assert np.all(image[:, off, :3] == 0.0)  # hidden emitter, black background
    assert image[..., :3].max() > 0.0  # the lit fibre is not black


def test_renders_with_different_seeds_differ_only_by_noise():
    groom = fibres(*[((x, -1.0, 0.0), (x, 1.0, 0.0)) for x in np.linspace(-0.6, 0.6, 7)], diameter=0.25)
    a, b = render(groom, seed=1), render(groom, seed=2)
    assert not np.array_equal(a, b)
    assert 0.0 < relative_rmse(a, b) < 0.5


def project(point, origin, target, up, fov, width, height):
    """(col, row) film position of ``point`` by the contract's pinhole camera, computed here by hand."""
    forward = (target - origin) / np.linalg.norm(target - origin)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    v = point - origin
    tan_half = np.tan(np.radians(fov) / 2.0)
    x = np.dot(v, right) / np.dot(v, forward) / tan_half  # -1..1 across the width
    y = np.dot(v, true_up) / np.dot(v, forward) / (tan_half * height / width)
    return (x + 1.0) * width / 2.0, (1.0 - y) * height / 2.0


def test_blob_seen_by_an_oblique_camera_lands_where_the_contract_projects_it():
    origin, target, up = np.array([3.0, 1.5, 4.0]), np.array([0.2, -0.1, 0.0]), np.array([0.0, 1.0, 0.0])
    width, height, fov = 40, 24, 35.0
    point = np.array([0.5, 0.4, -0.3])
    scene = scene_from_dict({
        "camera": {"origin": origin.tolist(), "target": target.tolist(), "up": up.tolist(), "fov": fov,
                   "width": width, "height": height},
        "light": [{"name": "key", "direction": [-1.0, -1.0, -1.0]}],
    })
    blob = fibres((point - [0.0, 0.02, 0.0], point + [0.0, 0.02, 0.0]), diameter=0.08)
    alpha = render_reference(scene, blob, scene.lights[0], bsdf=BLOND_HAIR, spp=64, max_depth=4,
                             variant="scalar_rgb")[:, :, 3]
    assert alpha.shape == (height, width)
    col, row = project(point, origin, target, up, fov, width, height)
    assert centroid(alpha.sum(axis=0)) == pytest.approx(col, abs=0.5)
    assert centroid(alpha.sum(axis=1)) == pytest.approx(row, abs=0.5)


def test_variant_choice_and_bad_settings_are_clear_errors():
    from afhfit.errors import InputError
    from afhfit.reference import select_variant

    assert select_variant("scalar_rgb") == "scalar_rgb" and mi.variant() == "scalar_rgb"
    with pytest.raises(InputError, match="not available"):
        select_variant("no_such_variant")
    scene = make_scene()
    with pytest.raises(InputError, match="spp"):
        mitsuba_scene_dict(scene, None, scene.lights[0], bsdf={}, spp=0, max_depth=8, seed=0, curves=["x.txt"])


def test_relative_rmse_is_zero_for_equal_images_and_scale_free():
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(0.1, 1.0, (8, 8, 3)), np.ones((8, 8, 1))], axis=-1)
    b = a.copy()
    b[..., :3] *= 1.1
    assert relative_rmse(a, a) == 0.0
    scaled = a.copy()
    scaled[..., :3] *= 3.0
    scaled_b = b.copy()
    scaled_b[..., :3] *= 3.0
    assert relative_rmse(a, b) == pytest.approx(relative_rmse(scaled, scaled_b))
    with pytest.raises(ValueError, match="alpha"):
        relative_rmse(a * 0.0, b * 0.0)


def shading_axes_near_the_tips(groom, rays: int, seed: int = 0):
    """|cos| of the angle between the fibre axis Mitsuba's hair BSDF is given (the shading frame's
    t) and the strand's last segment, at hits within two diameters of the tips of ``rays`` strands
    of ``groom`` (rendered as the references are: reference.mitsuba.curve_files)."""
    from afhfit.reference import select_variant
    from afhfit.reference.mitsuba import curve_files

    select_variant("scalar_rgb")
    scene = mi.load_dict({"type": "scene", **{
        f"s{k}": {"type": "bsplinecurve", "filename": str(path)} for k, path in enumerate(curve_files(groom))}})
    rng = np.random.default_rng(seed)
    strands = rng.choice(groom.n_strands, rays, replace=False)
    tip, before = groom.points[groom.offsets[strands + 1] - 1], groom.points[groom.offsets[strands + 1] - 2]
    axis = (tip - before) / np.linalg.norm(tip - before, axis=1, keepdims=True)
    diameter = groom.diameters[groom.offsets[strands + 1] - 1]
    target = tip - axis * (rng.uniform(0.2, 2.0, rays) * diameter)[:, None]
    side = np.cross(axis, rng.normal(size=(rays, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    cosines = []
    for k in range(rays):  # from 0.7 diameters beside the axis, toward it: the strand's own surface
        origin = target[k] + 0.7 * diameter[k] * side[k]
        si = scene.ray_intersect(mi.Ray3f(mi.Point3f(*map(float, origin)), mi.Vector3f(*map(float, -side[k]))))
        if si.is_valid() and si.t < 0.3 * diameter[k]:
            cosines.append(abs(float(np.dot(np.array(si.sh_frame.t).ravel(), axis[k]))))
    return np.array(cosines)


def test_the_references_shade_strand_ends_along_their_own_fibre():
    """Mitsuba 3.9.1 gives some hits near a strand's end the frame of another strand, the more
    often the larger the shape (module docstring of reference.mitsuba): 15% of them on 20,000
    strands of the wig in one shape. Cut into shapes of MAX_SPANS_PER_SHAPE spans, hardly any."""
    from afhfit.groom import load_groom
    from afhfit.scene import GroomSettings

    groom = load_groom(GroomSettings(path="procedural:wig", strands=20_000, seed=0))
    cosines = shading_axes_near_the_tips(groom, rays=400)
    assert len(cosines) > 300
    assert np.mean(cosines < 0.9) <= 0.01, f"{np.mean(cosines < 0.9):.1%} of the hits near the tips shaded off their fibre"


def test_curve_files_hold_every_strand_once_in_bounded_shapes(monkeypatch):
    import afhfit.reference.mitsuba as reference
    from afhfit.groom.mitsuba import read_mitsuba_curves

    monkeypatch.setattr(reference, "MAX_SPANS_PER_SHAPE", 40)
    rng = np.random.default_rng(1)
    counts = rng.integers(2, 9, 30)
    points = np.cumsum(rng.normal(size=(counts.sum(), 3)), axis=0).astype(np.float32)
    groom = Groom(points, np.full(len(points), 0.01, np.float32), np.concatenate([[0], np.cumsum(counts)]))
    paths = reference.curve_files(groom)
    spans = (counts - 1) * reference.POLYLINE_PIECES
    assert len(paths) > 1
    first = 0
    for path in paths:
        shape = read_mitsuba_curves(path)
        end = first + shape.n_strands - 1  # the last strand of each file is the guard
        assert spans[first:end - 1].sum() < reference.MAX_SPANS_PER_SHAPE  # all but its last strand fit
        expected = reference.polyline_bspline(groom.strand_range(first, end))
        np.testing.assert_allclose(shape.points[:len(expected.points)], expected.points, rtol=1e-6, atol=1e-6)
        guard = shape.points[len(expected.points):]
        assert len(guard) == 4 and np.ptp(guard, axis=0).max() < 1e-5 * (1 + np.abs(guard).max()) and shape.diameters[-1] < 1e-4
        first = end
    assert first == groom.n_strands
