"""USD ``BasisCurves`` grooms: read linear or cubic curves into polylines, write linear ones.

Cubic curves (bezier, bspline, catmullRom; nonperiodic or pinned) are evaluated into polylines with
a fixed number of samples per span. ``widths`` are diameters, as USD defines them, with any of the
primvar interpolations; 'vertex' widths follow the curve's basis like the points do.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from afhfit.errors import InputError
from afhfit.groom.common import groom_from_counts, validate_groom, write_atomically
from afhfit.groom.strands import Groom

SAMPLES_PER_SPAN = 4  # polyline points per cubic span (plus the curve's end point)

# Power-basis matrices: a span's value at t is [t^3, t^2, t, 1] @ M @ (its 4 control values).
BASIS_MATRICES = {
    "bezier": np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 3, 0, 0], [1, 0, 0, 0]], float),
    "bspline": np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]], float) / 6,
    "catmullRom": np.array([[-1, 3, -3, 1], [2, -5, 4, -1], [-1, 0, 1, 0], [0, 2, 0, 0]], float) / 2,
}
VERTEX_STEP = {"bezier": 3, "bspline": 1, "catmullRom": 1}  # control points between span starts
LINEAR_MATRIX = np.array([[-1, 1], [1, 0]], float)  # [t, 1] @ M @ (v0, v1): for 'varying' values


@dataclass(frozen=True)
class CurveLayout:
    """How a cubic curve set is cut into spans: basis, wrap, and vertex count per curve."""

    basis: str
    pinned: bool
    counts: np.ndarray  # (C,) authored control points per curve

    @property
    def adds_phantom_points(self) -> bool:
        """Pinned bspline and catmullRom curves are extended by one mirrored point at each end."""
        return self.pinned and self.basis != "bezier"

    def spans(self) -> np.ndarray:
        """Number of cubic spans of each curve."""
        n = self.counts + 2 if self.adds_phantom_points else self.counts
        return (n - 4) // VERTEX_STEP[self.basis] + 1

    def varying_counts(self) -> np.ndarray:
        """Values per curve of a 'varying' primvar: one per span end."""
        return self.spans() + 1


def read_usd(path: str | os.PathLike, prim_path: str | None = None,
             samples_per_span: int = SAMPLES_PER_SPAN) -> Groom:
    """Read the BasisCurves prim at ``prim_path`` (default: the first one) into a validated Groom."""
    stage = _open_stage(path)
    curves = _find_curves(stage, prim_path, str(path))
    where = f"{path} (prim {curves.GetPath()})"
    time = _read_time(stage)
    points = _array(curves.GetPointsAttr(), time, np.float64).reshape(-1, 3)
    counts = _array(curves.GetCurveVertexCountsAttr(), time, np.int64)
    widths = _array(curves.GetWidthsAttr(), time, np.float64)
    _check_topology(points, counts, widths, where)
    points, widths = _to_world(curves, time, points, widths)
    curve_type = str(curves.GetTypeAttr().Get())
    wrap = str(curves.GetWrapAttr().Get())
    if wrap == "periodic":
        raise InputError(f"{where}: periodic (closed) curves are not supported; hair strands are open")
    interpolation = str(curves.GetWidthsInterpolation())
    if curve_type == "linear":
        groom = _linear_groom(points, counts, widths, interpolation, where)
    elif curve_type == "cubic":
        layout = CurveLayout(str(curves.GetBasisAttr().Get()), wrap == "pinned", counts)
        groom = _cubic_groom(points, widths, interpolation, layout, samples_per_span, where)
    else:
        raise InputError(f"{where}: curve type {curve_type!r} is not supported (linear or cubic)")
    return validate_groom(groom, where)


def _open_stage(path: str | os.PathLike):
    """The USD stage of ``path``; a file USD cannot read raises InputError."""
    from pxr import Usd

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as e:  # pxr raises Tf.ErrorException, whose text spans several lines
        raise InputError(f"{path}: USD cannot open it: {_usd_error_message(str(e))}") from None
    if stage is None:
        raise InputError(f"{path}: USD cannot open it")
    return stage


def _usd_error_message(text: str) -> str:
    """The first error's own words from a Tf.ErrorException's text, on one line.

    That text lists errors as "Error in 'FUNCTION' at line N in file F : 'MESSAGE'"; the first
    MESSAGE is the cause (a parse error with its line), the later ones its consequences.
    """
    messages = re.findall(r" : '(.*?)'\s*(?=\n\s*Error in|$)", text.strip(), flags=re.S)
    message = messages[0] if messages else text
    message = re.sub(r"pxrInternal_v\w+?__pxrReserved__::", "", message)
    return " ".join(message.split()) or "unknown error"


def _find_curves(stage, prim_path: str | None, where: str):
    """The BasisCurves at ``prim_path``, or the first one in the stage when it is None."""
    from pxr import Sdf, UsdGeom

    if prim_path is None:
        for prim in stage.Traverse():
            if prim.IsA(UsdGeom.BasisCurves):
                return UsdGeom.BasisCurves(prim)
        raise InputError(f"{where}: no BasisCurves prim in the stage")
    if not Sdf.Path.IsValidPathString(prim_path) or not Sdf.Path(prim_path).IsAbsolutePath():
        raise InputError(f"{where}: prim {prim_path!r} is not an absolute USD prim path")
    prim = stage.GetPrimAtPath(prim_path)
    if not prim.IsValid():
        raise InputError(f"{where}: no prim at {prim_path}")
    if not prim.IsA(UsdGeom.BasisCurves):
        raise InputError(f"{where}: prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, "
                         "not BasisCurves")
    return UsdGeom.BasisCurves(prim)


def _read_time(stage):
    """The time to read at: the stage's start if it has an authored range, else the first sample."""
    from pxr import Usd

    if stage.HasAuthoredTimeCodeRange():
        return Usd.TimeCode(stage.GetStartTimeCode())
    return Usd.TimeCode.EarliestTime()  # falls back to the default value when nothing is animated


def _array(attribute, time, dtype) -> np.ndarray:
    """An attribute's value as a numpy array; empty when it has no value."""
    value = attribute.Get(time)
    if value is None:
        return np.zeros(0, dtype=dtype)
    return np.array(value, dtype=dtype)


def _check_topology(points: np.ndarray, counts: np.ndarray, widths: np.ndarray, where: str) -> None:
    """Points, vertex counts and widths are present and agree."""
    if len(counts) == 0 or len(points) == 0:
        raise InputError(f"{where}: empty groom ({len(counts)} curves, {len(points)} points)")
    if np.any(counts < 0):
        raise InputError(f"{where}: curve {int(np.argmax(counts < 0))} has a negative vertex count")
    if counts.sum() != len(points):
        raise InputError(
            f"{where}: curveVertexCounts add up to {counts.sum()} points, but there are {len(points)}"
        )
    if len(widths) == 0:
        raise InputError(f"{where}: no widths; the fibre diameters are needed")


def _to_world(curves, time, points: np.ndarray, widths: np.ndarray):
    """Points in world space; widths scaled by the transform's mean scale factor."""
    from pxr import UsdGeom

    matrix = np.array(UsdGeom.Xformable(curves.GetPrim()).ComputeLocalToWorldTransform(time))
    if np.array_equal(matrix, np.eye(4)):
        return points, widths
    # USD matrices act on row vectors: p' = [p, 1] @ M
    world = points @ matrix[:3, :3] + matrix[3, :3]
    scale = abs(np.linalg.det(matrix[:3, :3])) ** (1.0 / 3.0)
    return world, widths * scale


def _linear_groom(points, counts, widths, interpolation, where) -> Groom:
    """Linear curves are polylines already; widths are spread to one per point."""
    per_point = {"constant": 1, "uniform": len(counts), "vertex": len(points),
                 "varying": len(points), "faceVarying": len(points)}
    interpolation = _widths_interpolation(widths, interpolation, per_point, where)
    if interpolation == "constant":
        diameters = np.full(len(points), widths[0])
    elif interpolation == "uniform":
        diameters = np.repeat(widths, counts)
    else:
        diameters = widths
    return groom_from_counts(points, diameters, counts)


def _widths_interpolation(widths, declared: str, expected_sizes: dict[str, int], where) -> str:
    """The interpolation the widths follow: the declared one when their number fits it.

    Some exporters leave the interpolation at its 'vertex' fallback while writing one width for
    the whole prim or one per curve; the number of values then says which was meant.
    """
    if declared not in expected_sizes:
        raise InputError(f"{where}: widths interpolation {declared!r} is not supported")
    if len(widths) == expected_sizes[declared]:
        return declared
    for name in ("constant", "uniform", "vertex", "varying"):
        if len(widths) == expected_sizes[name]:
            return name
    raise InputError(
        f"{where}: {len(widths)} widths, but {declared!r} interpolation needs "
        f"{expected_sizes[declared]}"
    )


def _check_cubic_counts(layout: CurveLayout, where: str) -> None:
    """Every curve has a vertex count that its basis and wrap can cut into whole spans."""
    if layout.basis not in BASIS_MATRICES:
        raise InputError(f"{where}: cubic basis {layout.basis!r} is not supported "
                         f"(supported: {', '.join(BASIS_MATRICES)})")
    n = layout.counts
    if layout.adds_phantom_points:
        bad, need = n < 2, "at least 2"
    elif layout.basis == "bezier":
        bad, need = (n < 4) | ((n - 4) % 3 != 0), "4 + 3k"
    else:
        bad, need = n < 4, "at least 4"
    if np.any(bad):
        c = int(np.argmax(bad))
        wrap = "pinned" if layout.pinned else "nonperiodic"
        raise InputError(f"{where}: curve {c} has {n[c]} vertices; a {wrap} cubic {layout.basis} "
                         f"curve needs {need}")


def _cubic_groom(points, widths, interpolation, layout: CurveLayout, samples: int, where) -> Groom:
    """Evaluate cubic curves into polylines of ``samples`` points per span, with their widths."""
    _check_cubic_counts(layout, where)
    expected = {"constant": 1, "uniform": len(layout.counts), "vertex": len(points),
                "varying": int(layout.varying_counts().sum()),
                "faceVarying": int(layout.varying_counts().sum())}
    interpolation = _widths_interpolation(widths, interpolation, expected, where)
    spans = layout.spans()
    if interpolation == "vertex":  # widths follow the basis, like the points
        values = np.concatenate([points, widths[:, None]], axis=1)
        evaluated = evaluate_cubic_curves(values, layout, samples)
        polyline, diameters = evaluated[:, :3], evaluated[:, 3]
    else:
        polyline = evaluate_cubic_curves(points, layout, samples)
        diameters = _span_widths(widths, interpolation, spans, samples)
    return groom_from_counts(polyline, diameters, spans * samples + 1)


def _span_widths(widths, interpolation, spans, samples) -> np.ndarray:
    """Widths at the polyline points for 'constant', 'uniform' and 'varying' interpolation."""
    out_counts = spans * samples + 1
    if interpolation == "constant":
        return np.full(out_counts.sum(), widths[0])
    if interpolation == "uniform":
        return np.repeat(widths, out_counts)
    # varying: one value per span end, linear across each span
    t = np.arange(samples) / samples
    span_weights = np.stack([t, np.ones_like(t)], axis=1) @ LINEAR_MATRIX
    return _evaluate_spans(widths[:, None], spans + 1, spans, span_weights, np.array([0.0, 1.0]), 1)[:, 0]


def evaluate_cubic_curves(values: np.ndarray, layout: CurveLayout, samples: int) -> np.ndarray:
    """Sample cubic curves of per-vertex ``values`` (V, C) at ``samples`` points per span.

    Each curve becomes ``spans * samples + 1`` rows: its spans at t = 0, 1/samples, ...,
    then the end of its last span.
    """
    counts = layout.counts
    if layout.adds_phantom_points:
        values, counts = _add_phantom_points(values, counts)
    matrix = BASIS_MATRICES[layout.basis]
    t = np.arange(samples) / samples
    span_weights = np.stack([t**3, t**2, t, np.ones_like(t)], axis=1) @ matrix
    end_weights = np.ones(4) @ matrix  # t = 1
    return _evaluate_spans(values, counts, layout.spans(), span_weights, end_weights,
                           VERTEX_STEP[layout.basis])


def _add_phantom_points(values: np.ndarray, counts: np.ndarray):
    """Extend each curve by 2 v0 - v1 before its start and 2 v[n-1] - v[n-2] after its end.

    This is how USD defines 'pinned' bspline and catmullRom curves: they then reach their end
    points.
    """
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ends = starts + counts - 1
    new_starts = starts + 2 * np.arange(len(counts))
    out = np.empty((len(values) + 2 * len(counts), values.shape[1]), dtype=values.dtype)
    original_rows = np.arange(len(values)) + 1 + 2 * np.repeat(np.arange(len(counts)), counts)
    out[original_rows] = values
    out[new_starts] = 2 * values[starts] - values[starts + 1]
    out[new_starts + counts + 1] = 2 * values[ends] - values[ends - 1]
    return out, counts + 2


def _evaluate_spans(values, counts, spans, span_weights, end_weights, step) -> np.ndarray:
    """Blend each span's control values with ``span_weights`` (K, B), and each curve's end with
    ``end_weights`` (B,), into rows ordered curve by curve.

    Span ``j`` of a curve uses the B control values from index ``step * j`` of that curve.
    """
    n_samples, n_basis = span_weights.shape
    curve_starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    span_offsets = np.concatenate([[0], np.cumsum(spans)])
    curve_of_span = np.repeat(np.arange(len(counts)), spans)
    span_in_curve = np.arange(span_offsets[-1]) - span_offsets[curve_of_span]
    first_control = curve_starts[curve_of_span] + step * span_in_curve
    controls = values[first_control[:, None] + np.arange(n_basis)]  # (spans, B, C)
    sampled = np.einsum("kb,sbc->skc", span_weights, controls)

    last_span = span_offsets[1:] - 1
    curve_ends = np.einsum("b,sbc->sc", end_weights, controls[last_span])

    out_counts = spans * n_samples + 1
    out_starts = np.concatenate([[0], np.cumsum(out_counts)[:-1]])
    out = np.empty((out_counts.sum(), values.shape[1]), dtype=np.float64)
    rows = out_starts[curve_of_span][:, None] + n_samples * span_in_curve[:, None] + np.arange(n_samples)
    out[rows] = sampled
    out[out_starts + out_counts - 1] = curve_ends
    return out


def write_usd(groom: Groom, path: str | os.PathLike, prim_path: str = "/hair") -> None:
    """Write ``groom`` as one linear, nonperiodic BasisCurves prim with 'vertex' widths (diameters).

    The format (usda text or usdc binary) follows the file's extension, '.usd' being usdc.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    validate_groom(groom, str(path))
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    curves = UsdGeom.BasisCurves.Define(stage, prim_path)
    stage.SetDefaultPrim(stage.GetPrimAtPath(Sdf.Path(prim_path).GetPrefixes()[0]))
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
    points = np.ascontiguousarray(groom.points, dtype=np.float32)
    diameters = np.ascontiguousarray(groom.diameters, dtype=np.float32)
    curves.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    curves.CreateCurveVertexCountsAttr(Vt.IntArray.FromNumpy(np.diff(groom.offsets).astype(np.int32)))
    curves.CreateWidthsAttr(Vt.FloatArray.FromNumpy(diameters))
    curves.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    radius = float(diameters.max()) / 2
    lo, hi = points.min(axis=0) - radius, points.max(axis=0) + radius
    curves.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]))
    with write_atomically(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise OSError(f"{path}: USD could not write the file")

