"""Reference images path-traced by Mitsuba 3 with its ``hair`` BSDF (Chiang et al. 2016).

The scene is the afhfit scene exactly (CONTRACT.md): Mitsuba's ``perspective`` sensor with
``to_world = look_at(origin, target, up)`` and ``fov_axis = "x"``, one ``directional`` emitter per
image, the groom as a ``bsplinecurve`` shape along the groom's polylines. Mitsuba is imported
inside the functions: it is an optional dependency.

Why not ``linearcurve``, the polyline itself: Mitsuba 3.9.1's ``linearcurve`` leaves ``dp_du``
unset, so the shading frame is built from the normal alone and its y axis, which the ``hair``
BSDF takes for the fibre's axis, is the fibre's only where the hit is on the fibre's centre line
and the fibre happens to lie in a plane with the frame's helper axis (measured: a fibre tilted
0.3 rad gives a frame 6 degrees off at h = 0.7; a horizontal fibre's frame is perpendicular to
it). ``bsplinecurve`` sets ``dp_du`` along the curve. Its control points are chosen so that the
uniform cubic B-spline follows the polyline (:func:`polyline_bspline`): each segment is cut into
POLYLINE_PIECES, and the B-spline passes through every cut (:func:`interpolating_bspline`), so it
is straight along the segments but for the rounded joints. A B-spline through the groom's points
alone bows away from the chords by a fibre's diameter (on the 100k wig: median 0.0029, 90th
percentile 0.0055, diameter 0.004), outward on a convex head; the references then showed a
different groom, its silhouette lit by a back light a pixel further out (afhfit's direct light
under the `back` light 1.27x Mitsuba's, 0.96x against the polyline's own curves).

Why the groom is cut into shapes of at most MAX_SPANS_PER_SHAPE spans: in one large
``bsplinecurve`` Mitsuba 3.9.1 shades some hits near the end of a strand with the frame of another
strand (the fibre axis its ``hair`` BSDF takes is then anywhere), more often the more spans the
shape holds: aimed at the last 2 diameters of 20,000 strands of the wig, 15% of the hits with all
of them in one shape, 0.5% with 625 strands a shape, 0.1% with 62 (the same ray, with its strand
alone in a shape, is shaded right). As one shape, the 100k wig's references had 1.3% of their
camera hits (9.7% of those in the strands' last spans) more than 25 degrees off the fibre, and the
direct light of the ``back`` lights was 3.3% brighter than in 128 shapes (sparkles along the
hair's lower edge: 4% of that light came from within 2 diameters of a tip); the other lights moved
0.7% or less. 2**16 spans is 116 shapes for the wig.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError

# Mitsuba hair BSDF parameters (pigment concentrations, roughness) of the two reference sets.
# Eumelanin ~0.3 reads blond, ~1.3 brown (d'Eon et al. 2011 coefficients, MODEL-NOTES.md).
BLOND_HAIR = {
    "type": "hair",
    "eumelanin": 0.3,
    "pheomelanin": 0.05,
    "longitudinal_roughness": 0.25,
    "azimuthal_roughness": 0.3,
    "scale_tilt": 2.0,
    "int_ior": 1.55,
}
BROWN_HAIR = {**BLOND_HAIR, "eumelanin": 1.3, "pheomelanin": 0.2}

# Tried in this order; llvm needs libLLVM >= 16 (.ci/install-mitsuba-llvm), scalar needs nothing.
VARIANTS = ("llvm_ad_rgb", "scalar_rgb")

CURVE_SHAPE = "bsplinecurve"  # not linearcurve: see the module docstring
POLYLINE_PIECES = 4  # B-spline knots per polyline segment: the curve within ~0.1 diameter of it
MAX_SPANS_PER_SHAPE = 2**16  # B-spline spans in one shape (and one strand more): module docstring
GUARD_SIZE = 1e-5  # scene units: length and diameter of the strand that ends each curve file
# Where curve files are cached, one per groom (named by a hash of its arrays).
CURVE_CACHE = Path(tempfile.gettempdir()) / "afhfit-mitsuba-curves"


def find_libllvm() -> str | None:
    """The newest libLLVM >= 16 in the usual system places, or None."""
    patterns = [
        "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
        "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
        "/usr/lib/llvm-*/lib/libLLVM*.so*",
        "/usr/lib64/libLLVM*.so*",
        "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
        "/usr/local/opt/llvm/lib/libLLVM.dylib",
    ]
    found = []
    for pattern in patterns:
        for path in glob.glob(pattern):
            match = re.search(r"(?:LLVM-|LLVM\.so\.|llvm-)(\d+)", path)
            version = int(match.group(1)) if match else 16  # unversioned (Homebrew): assume new
            if version >= 16:
                found.append((version, path))
    return max(found)[1] if found else None


def select_variant(preferred: str | None = None) -> str:
    """Set and return a Mitsuba variant: ``preferred``, else llvm_ad_rgb if it runs, else scalar_rgb.

    ``AFHFIT_MITSUBA_VARIANT`` in the environment overrides the automatic choice.
    """
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        # Dr.Jit reads this once, when its LLVM backend first starts; point it at a new enough LLVM.
        libllvm = find_libllvm()
        if libllvm is not None:
            os.environ["DRJIT_LIBLLVM_PATH"] = libllvm
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError:
        raise InputError("Mitsuba 3 is not installed: pip install 'afhfit[reference]'") from None

    preferred = preferred or os.environ.get("AFHFIT_MITSUBA_VARIANT")
    candidates = (preferred,) if preferred else VARIANTS
    for variant in candidates:
        if variant not in mi.variants():
            continue
        if variant.startswith("llvm_") and not dr.has_backend(dr.JitBackend.LLVM):
            continue
        mi.set_variant(variant)
        return variant
    raise InputError(f"Mitsuba variant(s) {', '.join(candidates)} not available (have: {', '.join(mi.variants())})")


def groom_digest(groom) -> str:
    """A short hash of the groom's arrays: the same groom always maps to the same curve file."""
    h = hashlib.sha1()
    for array in (groom.points, groom.diameters, groom.offsets):
        a = np.ascontiguousarray(array)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def interpolating_bspline(groom):
    """Control points of uniform cubic B-splines through every point of each strand, as a Groom
    (n + 2 control points for a strand of n points; the diameters interpolated alike).

    A uniform cubic B-spline is at its knots (c_{i-1} + 4 c_i + c_{i+1}) / 6. Requiring that to be
    p_i at the n points, with the ends c_{-1} = 2 c_0 - c_1 and c_n = 2 c_{n-1} - c_{n-2} (so that
    the curve starts at p_0 and ends at p_{n-1}, where the end rows reduce to c_0 = p_0 and
    c_{n-1} = p_{n-1}), is one tridiagonal system per strand, solved for all strands at once: the
    rows at strand ends couple nothing across strands.
    """
    from scipy.linalg import solve_banded

    from ..groom.strands import Groom

    n = groom.n_points
    ends = np.zeros(n, bool)
    ends[groom.offsets[:-1]] = True
    ends[groom.offsets[1:] - 1] = True
    bands = np.zeros((3, n))
    bands[1] = np.where(ends, 1.0, 4.0 / 6.0)
    bands[0, 1:] = np.where(ends[:-1], 0.0, 1.0 / 6.0)  # above the diagonal: row i, column i + 1
    bands[2, :-1] = np.where(ends[1:], 0.0, 1.0 / 6.0)  # below: row i + 1, column i
    values = np.column_stack([groom.points.astype(np.float64), groom.diameters.astype(np.float64)])
    control = solve_banded((1, 1), bands, values)
    first, last = groom.offsets[:-1], groom.offsets[1:] - 1
    before = 2.0 * control[first] - control[first + 1]
    after = 2.0 * control[last] - control[last - 1]
    counts = np.diff(groom.offsets) + 2
    offsets = np.concatenate([[0], np.cumsum(counts)])
    out = np.empty((offsets[-1], 4))
    out[offsets[:-1]] = before
    out[offsets[1:] - 1] = after
    inner = np.ones(offsets[-1], bool)
    inner[offsets[:-1]] = inner[offsets[1:] - 1] = False
    out[inner] = control
    return Groom(out[:, :3].astype(np.float32), np.maximum(out[:, 3], 0.0).astype(np.float32), offsets)


def polyline_bspline(groom, pieces: int = POLYLINE_PIECES):
    """Control points of uniform cubic B-splines that follow each strand's polyline: every segment
    cut into ``pieces`` (the diameters alike), the B-spline through every cut."""
    from ..groom.strands import Groom
    from ..render.shadows import segment_starts

    counts = np.diff(groom.offsets)
    start = segment_starts(groom)
    u = (np.arange(pieces) / pieces)[None, :, None]
    values = np.column_stack([groom.points, groom.diameters]).astype(np.float64)
    cuts = ((1 - u) * values[start][:, None] + u * values[start + 1][:, None]).reshape(-1, 4)
    # per strand: its segments' cuts, then its last point
    strand_of_cut = np.repeat(np.repeat(np.arange(groom.n_strands), counts - 1), pieces)
    order = np.argsort(np.concatenate([strand_of_cut, np.arange(groom.n_strands)]), kind="stable")
    points = np.concatenate([cuts, values[groom.offsets[1:] - 1]])[order]
    offsets = np.concatenate([[0], np.cumsum((counts - 1) * pieces + 1)])
    return interpolating_bspline(Groom(points[:, :3].astype(np.float32), points[:, 3].astype(np.float32), offsets))


def curve_files(groom, directory: Path | None = None) -> tuple[Path, ...]:
    """The groom as Mitsuba ``bsplinecurve`` text files that follow its polyline
    (:func:`polyline_bspline`), each of whole consecutive strands and at most MAX_SPANS_PER_SHAPE
    spans (plus one strand's), written once per groom and then reused."""
    from ..groom.mitsuba import write_mitsuba_curves

    directory = Path(directory) if directory is not None else CURVE_CACHE
    folder = directory / f"polyline{POLYLINE_PIECES}-bspline-{groom_digest(groom)}-shapes{MAX_SPANS_PER_SHAPE}-guarded"
    folder.mkdir(parents=True, exist_ok=True)
    spans = (np.diff(groom.offsets) - 1) * POLYLINE_PIECES
    shape_of_strand = (np.cumsum(spans) - spans) // MAX_SPANS_PER_SHAPE
    firsts = np.concatenate([[0], np.flatnonzero(np.diff(shape_of_strand)) + 1, [groom.n_strands]])
    paths = []
    for k, (first, end) in enumerate(zip(firsts[:-1], firsts[1:])):
        path = folder / f"{k:05d}.txt"
        if not path.exists():
            write_mitsuba_curves(with_guard_strand(polyline_bspline(groom.strand_range(first, end))), path)  # atomic
        paths.append(path)
    return tuple(paths)


def with_guard_strand(control):
    """``control`` (B-spline control points as a Groom) and one more strand of negligible size
    beyond its last point. Shading a strand's end, Mitsuba 3.9.1 reads control points past it (the
    wrong frames in the module docstring); past a file's last strand that read crashed its llvm
    render (in the second 64-spp pass of a 256 x 256 image over the wig's 116 shapes)."""
    from ..groom.common import groom_from_counts

    last = control.points[-1]
    step = max(GUARD_SIZE, 16.0 * float(np.spacing(np.abs(last).max())))  # distinct points in float32 far out too
    guard = last + np.arange(4, dtype=np.float32)[:, None] * np.float32([step, 0.0, 0.0])
    return groom_from_counts(np.concatenate([control.points, guard]), np.concatenate([control.diameters, np.full(4, GUARD_SIZE, np.float32)]),
                             np.append(np.diff(control.offsets), 4))


def rgb_spectrum(value) -> dict:
    return {"type": "rgb", "value": [float(v) for v in value]}


def mitsuba_scene_dict(
    scene,
    groom,
    light,
    *,
    bsdf: dict,
    spp: int,
    max_depth: int,
    seed: int,
    width: int | None = None,
    height: int | None = None,
    curves=None,
    sampler: str = "independent",
) -> dict:
    """A Mitsuba 3 scene dictionary for ``scene``'s camera, ``groom`` and one directional ``light``.

    ``bsdf`` is a Mitsuba BSDF dictionary (``type`` defaults to ``"hair"``); ``width``/``height``
    override the camera's resolution (the field of view stays horizontal). ``curves``: existing
    ``bsplinecurve`` files of ``groom`` (:func:`curve_files`, one shape each, sharing the BSDF
    ``hair_bsdf``); by default they are written to a cache. ``sampler`` is
    a Mitsuba sampler plugin name. A variant is selected (:func:`select_variant`) if none is set.
    """
    import mitsuba as mi

    if mi.variant() is None:
        select_variant()
    camera = scene.camera
    width = int(width or camera.width)
    height = int(height or camera.height)
    if spp < 1 or max_depth < 1:
        raise InputError(f"spp and max_depth must be >= 1, got spp={spp}, max_depth={max_depth}")
    to_world = mi.ScalarTransform4f().look_at(
        origin=[float(v) for v in camera.origin],
        target=[float(v) for v in camera.target],
        up=[float(v) for v in camera.up],
    )
    return {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(max_depth), "hide_emitters": True},
        "sensor": {
            "type": "perspective",
            "to_world": to_world,
            "fov": float(camera.fov),
            "fov_axis": "x",
            "sampler": {"type": sampler, "sample_count": int(spp), "seed": int(seed)},
            "film": {
                "type": "hdrfilm",
                "width": width,
                "height": height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgba",
                "component_format": "float32",
            },
        },
        "light": {
            "type": "directional",
            "direction": [float(v) for v in light.direction],
            "irradiance": rgb_spectrum(light.irradiance),
        },
        "hair_bsdf": {"type": "hair", **bsdf},
        **{
            f"hair_{k:05d}": {"type": CURVE_SHAPE, "filename": str(path), "bsdf": {"type": "ref", "id": "hair_bsdf"}}
            for k, path in enumerate(curve_files(groom) if curves is None else curves)
        },
    }


def pass_seeds(seed: int, passes: int) -> list[int]:
    """Independent 32-bit sampler seeds for each pass of one render with base ``seed``."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(passes, dtype=np.uint32)]


def render_reference(
    scene,
    groom,
    light,
    *,
    bsdf: dict,
    spp: int,
    max_depth: int,
    seed: int = 0,
    width: int | None = None,
    height: int | None = None,
    spp_per_pass: int = 64,
    variant: str | None = None,
    curves=None,
    sampler: str = "independent",
) -> np.ndarray:
    """Path-trace one light: linear RGBA float32 (H, W, 4), A = hair coverage (fraction of samples).

    The samples are taken in passes of at most ``spp_per_pass`` (each with its own seed) and
    averaged, which keeps the memory of a wavefront (llvm) render bounded.
    """
    import mitsuba as mi

    if variant is not None or mi.variant() is None:
        select_variant(variant)
    passes = -(-spp // spp_per_pass)
    counts = [spp // passes + (1 if k < spp % passes else 0) for k in range(passes)]
    mi_scene = mi.load_dict(
        mitsuba_scene_dict(
            scene, groom, light, bsdf=bsdf, spp=spp, max_depth=max_depth, seed=seed,
            width=width, height=height, curves=curves, sampler=sampler,
        )
    )
    total = None
    for count, pass_seed in zip(counts, pass_seeds(seed, passes)):
        image = np.array(mi.render(mi_scene, spp=count, seed=pass_seed), dtype=np.float64)
        total = image * count if total is None else total + image * count
    image = (total / spp).astype(np.float32)
    if image.shape[-1] != 4:
        raise RuntimeError(f"Mitsuba returned {image.shape[-1]} channels, expected RGBA")
    return image


def relative_rmse(a: np.ndarray, b: np.ndarray, alpha_threshold: float = 0.5) -> float:
    """RMSE between two RGBA renders over their RGB, divided by the mean of their RGB.

    Only pixels where both alphas exceed ``alpha_threshold`` count (the hair). Between two
    independent renders of the same light, this is sqrt(2) times each render's own noise.
    """
    mask = (a[..., 3] > alpha_threshold) & (b[..., 3] > alpha_threshold)
    if not mask.any():
        raise ValueError("no pixel has alpha above the threshold in both images")
    x, y = a[mask, :3].astype(np.float64), b[mask, :3].astype(np.float64)
    return float(np.sqrt(np.mean((x - y) ** 2)) / np.mean(0.5 * (x + y)))
