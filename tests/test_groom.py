"""Groom files (HAIR, USD, Mitsuba text), validation, and the procedural wig."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from afhfit.errors import InputError
from afhfit.groom import Groom, load_groom, save_groom, validate_groom
from afhfit.groom import procedural
from afhfit.groom.common import groom_from_counts, write_atomically
from afhfit.groom.hair import read_hair
from afhfit.groom.mitsuba import read_mitsuba_curves
from afhfit.groom.procedural import wig
from afhfit.groom.usd import CurveLayout, read_usd
from afhfit.scene import GroomSettings

HAIR_HEADER = struct.Struct("<4sIIIIfffff88s")  # as Cem Yuksel documents it, written out again


def small_groom(seed: int = 0, n_strands: int = 7) -> Groom:
    """Random strands of different point counts (2 to 9) and per-point diameters."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(2, 10, size=n_strands)
    points = rng.normal(size=(counts.sum(), 3)).astype(np.float32)
    diameters = rng.uniform(0.001, 0.01, size=counts.sum()).astype(np.float32)
    return groom_from_counts(points, diameters, counts)


def assert_same_groom(a: Groom, b: Groom) -> None:
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.diameters, b.diameters)
    assert b.points.dtype == np.float32 and b.diameters.dtype == np.float32
    assert b.offsets.dtype == np.int64


def load_path(path, **settings) -> Groom:
    return load_groom(GroomSettings(path=str(path), **settings))


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".hair", ".usda", ".usdc", ".usd", ".txt"])
def test_round_trip(tmp_path, suffix):
    groom = small_groom()
    path = tmp_path / f"groom{suffix}"
    save_groom(groom, path)
    assert_same_groom(groom, load_path(path))
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "groom.hair"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with write_atomically(path) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["groom.hair"]


def test_writing_an_invalid_groom_creates_no_file(tmp_path):
    groom = small_groom()
    groom.points[3, 1] = np.nan
    for suffix in (".hair", ".usda", ".txt"):
        with pytest.raises(InputError, match="not finite"):
            save_groom(groom, tmp_path / f"bad{suffix}")
    assert list(tmp_path.iterdir()) == []


def test_unknown_extension(tmp_path):
    with pytest.raises(InputError, match=r"unknown groom format '\.obj'"):
        save_groom(small_groom(), tmp_path / "groom.obj")
    (tmp_path / "groom.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match=r"groom\.obj: unknown groom format"):
        load_path(tmp_path / "groom.obj")


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"nothere\.hair: groom file not found"):
        load_path(tmp_path / "nothere.hair")


# ---------------------------------------------------------------- HAIR


def hair_bytes(n_strands, n_points, flags, arrays=b"", default_segments=0, thickness=0.0,
               signature=b"HAIR") -> bytes:
    return HAIR_HEADER.pack(signature, n_strands, n_points, flags, default_segments, thickness,
                            0.0, 1.0, 1.0, 1.0, b"test") + arrays


def test_hair_defaults_and_skipped_arrays(tmp_path):
    # no segments array (default 2 segments), no thickness array (default 0.01), but
    # transparency and colour arrays that must be skipped
    points = np.arange(18, dtype="<f4").reshape(6, 3) ** 1.5
    transparency = np.zeros(6, "<f4").tobytes()
    colour = np.ones((6, 3), "<f4").tobytes()
    data = hair_bytes(2, 6, 0b11010, points.tobytes() + transparency + colour,
                      default_segments=2, thickness=0.01)
    path = tmp_path / "defaults.hair"
    path.write_bytes(data)
    groom = read_hair(path)
    np.testing.assert_array_equal(groom.offsets, [0, 3, 6])
    np.testing.assert_array_equal(groom.points, points)
    np.testing.assert_array_equal(groom.diameters, np.full(6, 0.01, np.float32))


def valid_hair_arrays(points=None):
    segments = np.array([2, 1], "<u2")
    if points is None:
        points = np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 0, 0], [1, 1, 0]], "<f4")
    thickness = np.full(5, 0.004, "<f4")
    return segments.tobytes() + points.tobytes() + thickness.tobytes()


@pytest.mark.parametrize(
    "data, message",
    [
        (hair_bytes(2, 5, 0b111, valid_hair_arrays(), signature=b"HAIX"), "not a HAIR file"),
        (b"HAIR\x02\x00", "shorter than the 128-byte HAIR header"),
        (hair_bytes(2, 5, 0b111, valid_hair_arrays()[:-3]), "truncated"),
        (hair_bytes(2, 5, 0b111, valid_hair_arrays() + b"\0" * 4), "trailing bytes"),
        (hair_bytes(2, 6, 0b111, valid_hair_arrays() + b"\0" * 16), "add up to 5 points.*says 6"),
        (hair_bytes(0, 0, 0b111), "empty groom"),
        (hair_bytes(2, 5, 0b101, np.array([2, 1], "<u2").tobytes() + b"\0" * 20), "no points array"),
        (hair_bytes(2, 5, 0b011, valid_hair_arrays()[:64]), "default thickness 0"),
        (hair_bytes(2, 5, 0b111, valid_hair_arrays(
            np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 0, 0], [1, np.nan, 0]], "<f4"))),
         "strand 1 point 1 is not finite"),
        (hair_bytes(2, 5, 0b111, valid_hair_arrays(
            np.array([[0, 0, 0], [0, 1, 0], [0, 2, 0], [1, 0, 0], [1, 0, 0]], "<f4"))),
         "strand 1 has zero length"),
        (hair_bytes(2, 5, 0b111, np.array([3, 0], "<u2").tobytes() + valid_hair_arrays()[4:]),
         r"strand 1 has 1 point\(s\)"),
    ],
    ids=["signature", "short header", "truncated", "trailing", "point count", "empty",
         "no points", "no thickness", "nan", "zero length", "one point"],
)
def test_bad_hair_file(tmp_path, data, message):
    path = tmp_path / "groom.hair"
    path.write_bytes(data)
    with pytest.raises(InputError, match=message) as error:
        load_path(path)
    assert str(error.value).startswith(str(path) + ": ")
    assert "\n" not in str(error.value)


# ---------------------------------------------------------------- Mitsuba text


def test_mitsuba_text_layout(tmp_path):
    path = tmp_path / "curves.txt"
    path.write_text("0 0 0 0.5\n1 0 0 0.5\n\n  \n0 1 0 1\n0 2 0 2\n0 3 0 3\n")
    groom = read_mitsuba_curves(path)
    np.testing.assert_array_equal(groom.offsets, [0, 2, 5])
    np.testing.assert_array_equal(groom.diameters, [1, 1, 2, 4, 6])  # radius -> diameter
    np.testing.assert_array_equal(groom.points[4], [0, 3, 0])


def test_mitsuba_text_is_written_as_mitsuba_documents_it(tmp_path):
    groom = groom_from_counts([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 2, 0]], [0.5, 0.5, 1, 1], [2, 2])
    path = tmp_path / "curves.txt"
    save_groom(groom, path)
    assert path.read_text() == "0 0 0 0.25\n1 0 0 0.25\n\n0 1 0 0.5\n0 2 0 0.5\n"


@pytest.mark.parametrize(
    "text, message",
    [
        ("0 0 0 1\n1 0 0\n", r"line 2: expected 'x y z radius'"),
        ("0 0 0 1\n\n1 0 0 1\n0 0 x 1\n", r"line 4: expected 'x y z radius', got '0 0 x 1'"),
        ("\n \n", "empty groom"),
        ("0 0 0 1\n1 0 0 1\n\n2 0 0 1\n", r"strand 1 has 1 point\(s\)"),
        ("0 0 0 1\nnan 0 0 1\n", "strand 0 point 1 is not finite"),
        ("0 0 0 1\n1 0 0 -1\n", "diameter -2; diameters must be positive"),
        ("1 1 1 1\n1 1 1 1\n", "strand 0 has zero length"),
    ],
    ids=["three numbers", "not a number", "empty", "one point", "nan", "negative radius", "zero length"],
)
def test_bad_mitsuba_text(tmp_path, text, message):
    path = tmp_path / "curves.txt"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as error:
        load_path(path)
    assert str(error.value).startswith(str(path) + ": ")


def test_mitsuba_reads_the_written_curves(tmp_path):
    mi = pytest.importorskip("mitsuba")
    try:
        mi.set_variant("scalar_rgb")
    except (AttributeError, ImportError):
        pytest.skip("mitsuba has no scalar_rgb variant")
    groom = small_groom(seed=3)
    path = tmp_path / "curves.txt"
    save_groom(groom, path)
    shape = mi.load_dict({"type": "linearcurve", "filename": str(path)})
    params = mi.traverse(shape)
    control = np.array(params["control_points"]).reshape(-1, 4)
    np.testing.assert_allclose(control[:, :3], groom.points, rtol=1e-6)
    np.testing.assert_allclose(control[:, 3], groom.diameters / 2, rtol=1e-6)
    assert len(params["segment_indices"]) == groom.n_points - groom.n_strands


# ---------------------------------------------------------------- USD


def write_curves(path, points, counts, widths=None, interpolation=None, curve_type="cubic",
                 basis="bezier", wrap="nonperiodic", prim_path="/groom/hair", transform=None):
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    curves = UsdGeom.BasisCurves.Define(stage, prim_path)
    curves.CreateTypeAttr(curve_type)
    curves.CreateBasisAttr(basis)
    curves.CreateWrapAttr(wrap)
    curves.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in points])
    curves.CreateCurveVertexCountsAttr([int(c) for c in counts])
    if widths is not None:
        curves.CreateWidthsAttr([float(w) for w in widths])
    if interpolation is not None:
        curves.SetWidthsInterpolation(interpolation)
    if transform is not None:
        curves.AddTransformOp().Set(Gf.Matrix4d(*transform))
    stage.GetRootLayer().Save()
    return path


def bezier_at(p, t):
    """A cubic Bezier span by de Casteljau's construction (independent of the basis matrices)."""
    a, b, c = (1 - t) * p[0] + t * p[1], (1 - t) * p[1] + t * p[2], (1 - t) * p[2] + t * p[3]
    d, e = (1 - t) * a + t * b, (1 - t) * b + t * c
    return (1 - t) * d + t * e


CONTROL = np.array([[0, 0, 0], [1, 2, 0], [3, 2, 1], [4, 0, 1], [5, -1, 2], [7, 0, 2], [8, 1, 0]],
                   dtype=np.float64)


def test_usd_bezier_is_evaluated(tmp_path):
    widths = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    path = write_curves(tmp_path / "bezier.usda", CONTROL, [7], widths, "vertex")
    groom = read_usd(path)
    assert groom.n_points == 2 * 4 + 1  # two spans, four samples each, and the end
    for span, first in enumerate((0, 3)):
        for k, t in enumerate((0.0, 0.25, 0.5, 0.75)):
            row = 4 * span + k
            np.testing.assert_allclose(groom.points[row], bezier_at(CONTROL[first:first + 4], t),
                                       rtol=1e-6, atol=1e-6)
            width = bezier_at(np.array(widths[first:first + 4])[:, None], t)[0]
            np.testing.assert_allclose(groom.diameters[row], width, rtol=1e-6)
    np.testing.assert_allclose(groom.points[-1], CONTROL[-1], atol=1e-6)
    # by hand: the middle of the first span is (P0 + 3 P1 + 3 P2 + P3) / 8
    np.testing.assert_allclose(groom.points[2], [2.0, 1.5, 0.5], rtol=1e-6)


def test_usd_bspline_and_catmull_rom(tmp_path):
    p = CONTROL[:5]
    bspline = read_usd(write_curves(tmp_path / "b.usda", p, [5], [0.1], "constant", basis="bspline"))
    assert bspline.n_points == 2 * 4 + 1
    np.testing.assert_allclose(bspline.points[0], (p[0] + 4 * p[1] + p[2]) / 6, atol=1e-6)
    np.testing.assert_allclose(bspline.points[4], (p[1] + 4 * p[2] + p[3]) / 6, atol=1e-6)
    np.testing.assert_allclose(bspline.points[-1], (p[2] + 4 * p[3] + p[4]) / 6, atol=1e-6)

    catmull = read_usd(write_curves(tmp_path / "c.usda", p, [5], [0.1], "constant", basis="catmullRom"))
    np.testing.assert_allclose(catmull.points[[0, 4, 8]], p[1:4], atol=1e-6)  # through the inner points
    np.testing.assert_allclose(catmull.points[2], (-p[0] + 9 * p[1] + 9 * p[2] - p[3]) / 16, atol=1e-6)


def test_usd_pinned_curves_reach_their_end_points(tmp_path):
    p = CONTROL[:4]
    for basis in ("bspline", "catmullRom"):
        groom = read_usd(write_curves(tmp_path / f"{basis}.usda", p, [4], [0.1], "constant",
                                      basis=basis, wrap="pinned"))
        assert groom.n_points == 3 * 4 + 1  # pinned: n - 1 spans
        np.testing.assert_allclose(groom.points[[0, -1]], p[[0, -1]], atol=1e-6)


@pytest.mark.parametrize("basis, wrap, counts", [
    ("bezier", "nonperiodic", [4, 7, 10]), ("bspline", "nonperiodic", [4, 5, 9]),
    ("catmullRom", "pinned", [2, 3, 6]), ("bezier", "pinned", [4, 7]),
])
def test_usd_span_counts_agree_with_usd(tmp_path, basis, wrap, counts):
    from pxr import Usd, UsdGeom

    points = np.random.default_rng(0).normal(size=(sum(counts), 3))
    path = write_curves(tmp_path / "spans.usda", points, counts, [0.1], "constant", basis=basis, wrap=wrap)
    stage = Usd.Stage.Open(str(path))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/groom/hair"))
    usd_spans = list(curves.ComputeSegmentCounts(Usd.TimeCode.Default()))
    layout = CurveLayout(basis, wrap == "pinned", np.array(counts))
    assert list(layout.spans()) == usd_spans
    assert list(np.diff(read_usd(path).offsets)) == [4 * s + 1 for s in usd_spans]


def test_usd_width_interpolations(tmp_path):
    p = CONTROL
    cubic = dict(points=np.concatenate([p[:4], p]), counts=[4, 7])  # bezier curves of 1 and 2 spans
    uniform = read_usd(write_curves(tmp_path / "u.usda", widths=[1.0, 2.0], interpolation="uniform", **cubic))
    np.testing.assert_array_equal(uniform.diameters, [1.0] * 5 + [2.0] * 9)
    varying = read_usd(write_curves(tmp_path / "v.usda", widths=[1, 2, 3, 5, 7],
                                    interpolation="varying", **cubic))
    np.testing.assert_allclose(varying.diameters[:5], [1, 1.25, 1.5, 1.75, 2])  # linear across a span
    np.testing.assert_allclose(varying.diameters[5:], [3, 3.5, 4, 4.5, 5, 5.5, 6, 6.5, 7])
    linear = read_usd(write_curves(tmp_path / "l.usda", p[:3], [3], [0.5, 0.6, 0.7], "varying",
                                   curve_type="linear"))
    np.testing.assert_allclose(linear.diameters, [0.5, 0.6, 0.7])
    np.testing.assert_array_equal(linear.points, p[:3])


def test_usd_single_width_with_vertex_fallback_is_constant(tmp_path):
    groom = read_usd(write_curves(tmp_path / "w.usda", CONTROL[:3], [3], [0.2], curve_type="linear"))
    np.testing.assert_allclose(groom.diameters, [0.2] * 3)


def test_usd_prim_path_and_transform(tmp_path):
    from pxr import Usd, UsdGeom

    path = write_curves(tmp_path / "two.usda", CONTROL[:2], [2], [0.1], "constant", curve_type="linear",
                        transform=[2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 1, 0, 0, 1])
    stage = Usd.Stage.Open(str(path))
    other = UsdGeom.BasisCurves.Define(stage, "/groom/other")
    other.CreateTypeAttr("linear")  # the fallback type is cubic
    other.CreatePointsAttr([(0, 0, 0), (0, 0, 5)])
    other.CreateCurveVertexCountsAttr([2])
    other.CreateWidthsAttr([0.3])
    stage.GetRootLayer().Save()
    first = load_path(path)  # the first BasisCurves, with its transform: scale 2 then move x by 1
    np.testing.assert_allclose(first.points, 2 * CONTROL[:2] + [1, 0, 0])
    np.testing.assert_allclose(first.diameters, [0.2, 0.2])
    chosen = load_path(path, prim="/groom/other")
    np.testing.assert_allclose(chosen.points, [[0, 0, 0], [0, 0, 5]])
    with pytest.raises(InputError, match="no prim at /groom/missing"):
        load_path(path, prim="/groom/missing")
    with pytest.raises(InputError, match="prim /groom is a typeless prim, not BasisCurves"):
        load_path(path, prim="/groom")


def test_usd_written_file_is_linear_basis_curves(tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "out.usda"
    save_groom(small_groom(), path)
    stage = Usd.Stage.Open(str(path))
    curves = UsdGeom.BasisCurves(stage.GetDefaultPrim())
    assert curves.GetTypeAttr().Get() == "linear"
    assert curves.GetWidthsInterpolation() == "vertex"
    assert UsdGeom.GetStageUpAxis(stage) == "Y"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(counts=[6], points=CONTROL[:6]), "curve 0 has 6 vertices; a nonperiodic cubic bezier curve needs 4 \\+ 3k"),
        (dict(counts=[3], points=CONTROL[:3], basis="bspline"), "needs at least 4"),
        (dict(counts=[7], wrap="periodic"), "periodic .* not supported"),
        (dict(counts=[7], basis="hermite"), "cubic basis 'hermite' is not supported"),
        (dict(counts=[7], widths=[1.0, 2.0]), "2 widths, but 'vertex' interpolation needs 7"),
        (dict(counts=[7], widths=None), "no widths"),
        (dict(counts=[4]), "curveVertexCounts add up to 4 points, but there are 7"),
        (dict(counts=[7], points=np.zeros((7, 3))), "strand 0 has zero length"),
        (dict(counts=[7], points=np.where(np.arange(7)[:, None] == 2, np.inf, CONTROL)), "not finite"),
        (dict(counts=[7], widths=[0.0]), "diameter 0; diameters must be positive"),
    ],
    ids=["bezier count", "bspline count", "periodic", "hermite", "width count", "no widths",
         "vertex sum", "zero length", "infinite", "zero width"],
)
def test_bad_usd_curves(tmp_path, kwargs, message):
    arguments = dict(points=CONTROL, widths=[0.1] * 7, interpolation=None)
    arguments.update(kwargs)
    path = write_curves(tmp_path / "bad.usda", **arguments)
    with pytest.raises(InputError, match=message) as error:
        load_path(path)
    assert str(error.value).startswith(f"{path} (prim /groom/hair): ")


def test_unreadable_or_curveless_usd(tmp_path):
    broken = tmp_path / "broken.usda"
    broken.write_text('#usda 1.0\ndef BasisCurves "c" {\n point3f[] points = [(0, 0, 0),\n')
    with pytest.raises(InputError, match=r"broken\.usda: USD cannot open it: .*parse error") as error:
        load_path(broken)
    assert "\n" not in str(error.value)
    empty = tmp_path / "empty.usda"
    empty.write_text('#usda 1.0\ndef Xform "nothing" {}\n')
    with pytest.raises(InputError, match="no BasisCurves prim"):
        load_path(empty)


# ---------------------------------------------------------------- validation


def test_validate_groom_names_the_problem():
    good = small_groom()
    assert validate_groom(good, "here") is good
    thin = groom_from_counts(good.points, np.where(np.arange(good.n_points) == 4, -1.0, good.diameters),
                             np.diff(good.offsets))
    with pytest.raises(InputError, match=r"^here: strand \d+ point \d+ has diameter -1"):
        validate_groom(thin, "here")
    empty = Groom(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(1, np.int64))
    with pytest.raises(InputError, match="^here: empty groom"):
        validate_groom(empty, "here")
    still = groom_from_counts(np.ones((6, 3)), np.ones(6), [2, 2, 2])
    with pytest.raises(InputError, match=r"strand 0 has zero length \(and 2 more strands\)"):
        validate_groom(still, "here")


# ---------------------------------------------------------------- procedural wig


@pytest.fixture(scope="module")
def small_wig():
    return wig(strands=3000, seed=1)


def test_wig_is_deterministic_for_a_seed(small_wig):
    assert_same_groom(small_wig, wig(strands=3000, seed=1))
    other = wig(strands=3000, seed=2)
    assert not np.array_equal(other.points, small_wig.points)


def test_wig_shape(small_wig):
    g = small_wig
    assert g.n_strands == 3000
    counts = np.diff(g.offsets)
    assert np.all((counts >= 16) & (counts <= 24))
    validate_groom(g, "wig")
    assert np.linalg.norm(g.points, axis=1).min() >= 0.99  # nothing inside the head
    np.testing.assert_allclose(g.diameters, 0.004)
    roots = g.points[g.offsets[:-1]]
    assert roots[:, 1].min() > -0.6 and np.all(np.linalg.norm(roots, axis=1) < 1.05)  # on the scalp
    lengths = np.linalg.norm(g.points[1:] - g.points[:-1], axis=1)
    lengths[g.offsets[1:-1] - 1] = 0  # drop the jumps from one strand to the next
    mean_length = lengths.sum() / g.n_strands
    assert 2.2 < mean_length < 2.8  # the default length, 2.5, up to waves and clumping
    tips = g.points[g.offsets[1:] - 1]
    assert tips[:, 1].min() < -2.0 and np.median(tips[:, 1]) < -1.4  # it falls below the chin


def test_wig_leaves_the_face_uncovered(small_wig):
    p = small_wig.points
    in_front_of_face = (p[:, 2] > 0.8) & (np.abs(p[:, 0]) < 0.35) & (p[:, 1] < 0.4) & (p[:, 1] > -0.8)
    assert not in_front_of_face.any()


def test_wig_settings():
    g = wig(strands=500, guides=20, length=1.0, waviness=0.0, diameter=0.01, seed=4, taper=0.5)
    assert g.n_strands == 500
    tips, roots = g.offsets[1:] - 1, g.offsets[:-1]
    np.testing.assert_allclose(g.diameters[roots], 0.01)
    np.testing.assert_allclose(g.diameters[tips], 0.005, rtol=1e-5)
    assert g.points[:, 1].min() > -1.5  # short hair stays near the head


def test_load_groom_procedural_defaults_and_settings():
    assert_same_groom(load_groom(GroomSettings(path="procedural:wig", strands=400, seed=3)),
                      wig(strands=400, seed=3))
    with pytest.raises(InputError, match=r"procedural:bob: unknown procedural groom \(known: procedural:wig\)"):
        load_groom(GroomSettings(path="procedural:bob"))
    with pytest.raises(InputError, match="procedural:wig: strands must be a positive integer, got 0"):
        load_groom(GroomSettings(path="procedural:wig", strands=0))
    with pytest.raises(InputError, match="procedural:wig: diameter must be a positive number"):
        load_groom(GroomSettings(path="procedural:wig", strands=10, diameter=-1.0))


def test_wig_has_no_python_loop_over_strands():
    """The generator's Python work (function calls in procedural.py) does not grow with the
    strand count: the per-strand work is all in numpy. A deterministic stand-in for a timing."""

    def calls_in_procedural(strands):
        count = 0

        def profile(frame, event, arg):
            nonlocal count
            if event == "call" and frame.f_code.co_filename == procedural.__file__:
                count += 1

        sys.setprofile(profile)
        try:
            wig(strands=strands, guides=40)
        finally:
            sys.setprofile(None)
        return count

    few, many = calls_in_procedural(100), calls_in_procedural(20_000)
    assert many - few <= 4  # at most a few more rejection-sampling batches


def test_wig_default_size_generates():
    g = wig()
    assert g.n_strands == 100_000
    assert g.points.shape == (g.offsets[-1], 3) and g.points.dtype == np.float32
    assert np.isfinite(g.points).all()
