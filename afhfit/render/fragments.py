"""Visibility of sub-pixel fibres: rasterise, composite front to back, merge into weighted fragments.

Every polyline segment is drawn as the ribbon of its silhouette (the fibre's projected width
across its projected axis). On a grid of ``antialias`` x ``antialias`` cells per pixel a fibre
covers a cell by

    alpha = min(1, projected area of the fibre inside the cell / cell area),

the fibres in one cell are composited front to back by depth, and a fibre is hidden where the
fibres in front of it cover it, not where they would on average:

    weight_k = alpha_k * |M_k minus (M_1 u ... u M_{k-1})| / |M_k|,

with M_k the cell's MASK_SIDE x MASK_SIDE sub-samples the fibre's ribbon covers (an A-buffer's
coverage mask, Carpenter 1984; a fibre that covers none of them is seen through the share of the
cell's sub-samples left uncovered). The areas stay exact; the masks only say where in the cell a
fibre lies. Compositing by areas alone, weight_k = alpha_k prod_{j<k} (1 - alpha_j), takes the
fibres of a cell as lying at random within it, and a layer of fibres side by side then lets
through what it covers: on the 100k-strand wig at 2 x 2 cells per pixel, the weight it gave the
fibres the front light's shadow rays find lit was 54% (58% at 4 x 4 cells, 62% at 8 x 8: it
converges as 1 / antialias), where Mitsuba's camera rays meet lit fibres 64.5% of the time.

A fragment is one strand in one pixel: its weight is the mean of its cells' weights, its
position, tangent and diameter their weighted means. A pixel's alpha (coverage) is the sum of its
fragments' weights. Fragments lighter than ``min_weight`` are dropped and accounted for in the
stats.

The areas are exact. A ribbon is walked along its major film axis a (x or y, whichever it spans
more of), one column of cells at a time; between a and a + da its minor-axis edges bot(a) and
top(a) are linear, and its area in the cell of minor rows [r, r + 1] is

    integral of |[bot(a), top(a)] n [r, r + 1]| da = integral of G(top(a) - r) - G(bot(a) - r) da,

with G(u) = clip(u, 0, 1), whose integral along a linear path is a difference of its
antiderivative H(u) = G(u)^2 / 2 + max(0, u - 1). The ribbon's ends are cut across the major
axis, so the segments of a polyline meet without gaps; a strand's two ends are lengthened by the
area of Mitsuba's round caps.

Dense hair hides most of itself. Segments are rasterised front to back in chunks; before a chunk,
the transmittance of every cell through the fibres entirely in front of the chunk is known, and
cells (and whole segments, through a dilated maximum) that can only be covered where it is below
``CULL * min_weight`` are culled. Their weight, at most area * transmittance, is summed into
an upper bound reported with the stats; the visible result is the same.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..errors import InputError
from ..groom.strands import Groom
from ..scene import Camera
from .camera import NEAR_CLIP, focal_length, to_camera_space

CHUNKS = 256  # the segments are rasterised in this many chunks, front to back ...
MIN_CELLS_PER_CHUNK = 200_000  # ... of at least this many (estimated) cells
OPAQUE = 1.0 - 1e-9  # alpha clamp so that log(1 - alpha) stays finite
# Cell weights below NEGLIGIBLE * min_weight are dropped before merging into fragments: a fragment
# gathers one entry per cell of its pixel (two where a joint of its strand lies in the cell), so
# one built from such entries alone would weigh less than min_weight and be dropped anyway.
NEGLIGIBLE = 0.5
CULL = 0.05  # cells where the transmittance in front is below CULL * min_weight are not rasterised
CULL_RADIUS = 2  # pixels: the dilation of the transmittance map for the segment and column tests
MASK_SIDE = 4  # coverage-mask sub-samples per cell and axis (bits of a uint16, row-major in film y, x)


@dataclass(frozen=True)
class Fragments:
    """Weighted fragments of a view and its coverage; arrays of length F unless noted."""

    pixel: np.ndarray  # int32, row * width + col, ascending
    weight: np.ndarray  # float32, compositing weight (fraction of the pixel)
    tangent: np.ndarray  # (F, 3) float32, unit, world, root to tip
    position: np.ndarray  # (F, 3) float32, world, on the fibre axis
    diameter: np.ndarray  # float32, scene units
    strand_id: np.ndarray  # int32
    alpha: np.ndarray  # (H, W) float32, coverage before dropping light fragments
    stats: dict
    seen_across: np.ndarray | None = None  # (WIDTH_PARTS, F) bool, which parts of the width the camera sees (prepare.py)


def _take(record, which):
    """The same dataclass with every array field indexed by ``which``."""
    return type(record)(**{f.name: getattr(record, f.name)[which] for f in fields(record)})


@dataclass(frozen=True)
class Strips:
    """Segments on the film in cell units, as ribbons.

    Arrays are (G,) except ``ends``: (8, G) float32 rows x, y, dx, dy (start, start -> end),
    width at start, width at end, 1/z at start, 1/z at end (1/z varies linearly on the film).
    """

    ends: np.ndarray
    strand: np.ndarray  # int32
    segment: np.ndarray  # int32, index into Groom.segments()

    @property
    def length(self) -> np.ndarray:
        return np.hypot(self.ends[2], self.ends[3])

    @property
    def nearest_depth(self) -> np.ndarray:
        return 1.0 / np.maximum(self.ends[6], self.ends[7])

    def area(self) -> np.ndarray:
        """Cells covered: mean width times length."""
        return 0.5 * (self.ends[4] + self.ends[5]) * self.length

    def box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Film bounding box (x_lo, y_lo, x_hi, y_hi) of the strip, its width included."""
        x, y, dx, dy, w0, w1 = self.ends[:6]
        margin = 0.5 * np.maximum(w0, w1)
        return (np.minimum(x, x + dx) - margin, np.minimum(y, y + dy) - margin,
                np.maximum(x, x + dx) + margin, np.maximum(y, y + dy) + margin)

    def take(self, which) -> Strips:
        return Strips(self.ends[:, which], self.strand[which], self.segment[which])


def silhouette_width(q: np.ndarray, axis: np.ndarray, diameter: np.ndarray, focal: float) -> np.ndarray:
    """Projected width (pixels of focal length ``focal``) of a fibre at camera-space point ``q``.

    ``q`` and ``axis`` are (3, G) rows (l, u, z). The silhouette is offset by b = unit(axis x q)
    (perpendicular to the axis and the view ray). With J the Jacobian of the film position,
    J v = -(f/z) P v, P v = v_xy - q_xy v_z / z, the width across the projected axis is
    d |J axis x J b| / |J axis|, and since the projected area of a parallelogram (a, b) at q is
    f^2 |q . (a x b)| / z^3 this reduces to

        width = d f |axis x q| / (z^2 |P axis|)        (= d f / z on the optical axis).
    """
    l, u, z = q
    al, au, az = axis
    cross_norm = np.sqrt((au * z - az * u) ** 2 + (az * l - al * z) ** 2 + (al * u - au * l) ** 2)
    projected = np.hypot(al - l * az / z, au - u * az / z)
    return diameter * focal * cross_norm / (z * z * np.maximum(projected, 1e-30))


def capped_segments(groom: Groom):
    """``groom.segments()`` (float32) with each strand's ends pushed out by pi/8 of the diameter.

    Mitsuba's linear curves end in round caps; half a disc of radius r has the area of the
    fibre's width 2 r times pi r / 4, so the end segments grow by that much.
    """
    p0, p1, d0, d1, strand = groom.segments()
    first = np.ones(len(strand), bool)
    first[1:] = strand[1:] != strand[:-1]
    last = np.ones(len(strand), bool)
    last[:-1] = strand[1:] != strand[:-1]
    axis = (p1 - p0).astype(np.float32)
    axis /= np.maximum(np.sqrt(np.einsum("gk,gk->g", axis, axis)), np.float32(1e-30))[:, None]
    p0 = p0 - (np.float32(np.pi / 8) * d0 * first)[:, None] * axis
    p1 = p1 + (np.float32(np.pi / 8) * d1 * last)[:, None] * axis
    return p0.astype(np.float32), p1.astype(np.float32), d0, d1, strand


def film_strips(camera: Camera, segments: tuple, antialias: int) -> Strips:
    """Segments ``(p0, p1, d0, d1, strand)`` as strips in cell units, those in front of the camera
    and on the film."""
    p0, p1, d0, d1, strand = segments
    q0, q1 = to_camera_space(camera, p0), to_camera_space(camera, p1)
    index = np.flatnonzero((q0[:, 2] > NEAR_CLIP) & (q1[:, 2] > NEAR_CLIP))
    q0, q1 = np.ascontiguousarray(q0[index].T), np.ascontiguousarray(q1[index].T)  # rows l, u, z
    focal = focal_length(camera) * antialias
    x0 = camera.width * antialias / 2.0 - focal * q0[0] / q0[2]
    y0 = camera.height * antialias / 2.0 - focal * q0[1] / q0[2]
    x1 = camera.width * antialias / 2.0 - focal * q1[0] / q1[2]
    y1 = camera.height * antialias / 2.0 - focal * q1[1] / q1[2]
    axis = q1 - q0
    ends = np.empty((8, len(index)), np.float32)
    ends[0], ends[1], ends[2], ends[3] = x0, y0, x1 - x0, y1 - y0
    ends[4] = silhouette_width(q0, axis, d0[index], focal)
    ends[5] = silhouette_width(q1, axis, d1[index], focal)
    ends[6], ends[7] = 1.0 / q0[2], 1.0 / q1[2]
    strips = Strips(ends, strand[index], index.astype(np.int32))
    x_lo, y_lo, x_hi, y_hi = strips.box()
    on_film = (x_hi >= 0) & (y_hi >= 0) & (x_lo <= camera.width * antialias) & (y_lo <= camera.height * antialias)
    return strips.take(np.flatnonzero(on_film))


@dataclass(frozen=True)
class Ribbons:
    """Strips in (major, minor) film axes, oriented so that the major coordinate grows.

    Start (``a``, ``b``), ``span`` da >= 0, ``slope`` db/da in [-1, 1], minor half-thickness at
    both ends ``half`` (2, G) (the perpendicular half-width stretched by sqrt(1 + slope^2));
    ``steep``: the major axis is y; ``flipped``: start and end were swapped.
    """

    a: np.ndarray
    b: np.ndarray
    span: np.ndarray
    slope: np.ndarray
    half: np.ndarray
    steep: np.ndarray
    flipped: np.ndarray


def ribbons(strips: Strips) -> Ribbons:
    """The strips in their major and minor axes (:class:`Ribbons`)."""
    x, y, dx, dy, w0, w1 = strips.ends[:6]
    steep = np.abs(dy) > np.abs(dx)
    a, b = np.where(steep, y, x), np.where(steep, x, y)
    da, db = np.where(steep, dy, dx), np.where(steep, dx, dy)
    flipped = da < 0
    slope = np.where(da != 0, db / np.where(da != 0, da, 1), 0).astype(np.float32)
    stretch = 0.5 * np.sqrt(1 + slope * slope)
    return Ribbons(
        a=np.where(flipped, a + da, a), b=np.where(flipped, b + db, b), span=np.abs(da), slope=slope,
        half=np.stack([np.where(flipped, w1, w0), np.where(flipped, w0, w1)]) * stretch,
        steep=steep, flipped=flipped,
    )


def cells_estimate(strips: Strips) -> np.ndarray:
    """An upper bound of the cells each strip touches: columns times rows per column."""
    r = ribbons(strips)
    rows = np.ceil(np.abs(r.slope) + 2 * r.half.max(axis=0)) + 2
    return ((np.floor(r.a + r.span) - np.floor(r.a) + 1) * rows).astype(np.int64)


def _mean_clip(u0: np.ndarray, u1: np.ndarray) -> np.ndarray:
    """Mean of G(u) = clip(u, 0, 1) along the straight path u0 -> u1: (H(u1) - H(u0)) / (u1 - u0)."""
    g0, g1 = np.clip(u0, 0, 1), np.clip(u1, 0, 1)
    h0 = 0.5 * g0 * g0 + np.maximum(u0 - 1, 0)
    h1 = 0.5 * g1 * g1 + np.maximum(u1 - 1, 0)
    step = u1 - u0
    moving = np.abs(step) > 1e-4
    return np.where(moving, (h1 - h0) / np.where(moving, step, 1), np.clip(0.5 * (u0 + u1), 0, 1))


@dataclass(frozen=True)
class Occlusion:
    """What is known in front of a chunk: per pixel, the largest log transmittance of any cell
    within CULL_RADIUS pixels (``dilated``, (H, W)), and the log threshold below which cells are
    culled."""

    dilated: np.ndarray
    aa: int
    log_cull: float

    def bound(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The dilated log transmittance at film positions (cell units)."""
        height, width = self.dilated.shape
        col = np.clip(np.floor(x / self.aa), 0, width - 1).astype(np.int64)
        row = np.clip(np.floor(y / self.aa), 0, height - 1).astype(np.int64)
        return self.dilated[row, col]


def cover_cells(strips: Strips, occlusion: Occlusion):
    """Every cell a strip's ribbon covers, with the exact area (module docstring), but for the
    columns that lie where ``occlusion`` says the transmittance in front is below its threshold.

    A column's cells are within 1 + half-thickness cells of its middle axis point, so within
    CULL_RADIUS pixels when the half-thickness is at most CULL_RADIUS * aa - 1 cells: the dilated
    map read there bounds the transmittance over the whole column.

    Returns (col, row, area, tau, source, culled): ``tau`` the film parameter of the covered
    part's middle along the original (unflipped) strip, ``source`` the strip's index, ``culled``
    the bound (cells) on the weight of the culled columns.
    """
    r = ribbons(strips)
    first = np.floor(r.a).astype(np.int64)
    n_cols = np.floor(r.a + r.span).astype(np.int64) - first + 1
    s = np.repeat(np.arange(len(n_cols), dtype=np.int32), n_cols)
    col = (first[s] + np.arange(len(s)) - np.repeat(np.cumsum(n_cols) - n_cols, n_cols)).astype(np.float32)
    lo = np.maximum(col, r.a[s])
    hi = np.minimum(col + 1, r.a[s] + r.span[s])
    along_lo, along_hi = lo - r.a[s], hi - r.a[s]  # distance from the start, along the major axis
    fraction = np.float32(1) / np.maximum(r.span[s], np.float32(1e-12))
    half_lo = r.half[0, s] + (r.half[1, s] - r.half[0, s]) * along_lo * fraction
    half_hi = r.half[0, s] + (r.half[1, s] - r.half[0, s]) * along_hi * fraction
    axis_lo, axis_hi = r.b[s] + r.slope[s] * along_lo, r.b[s] + r.slope[s] * along_hi
    major_mid, minor_mid = 0.5 * (lo + hi), 0.5 * (axis_lo + axis_hi)
    steep = r.steep[s]
    bound = occlusion.bound(np.where(steep, minor_mid, major_mid), np.where(steep, major_mid, minor_mid))
    hidden = (bound < occlusion.log_cull) & (np.maximum(half_lo, half_hi) <= CULL_RADIUS * occlusion.aa - 1)
    column_area = (hi - lo) * (half_lo + half_hi)
    culled = float(np.sum(column_area[hidden] * np.exp(bound[hidden]), dtype=np.float64))
    bottom = np.floor(np.minimum(axis_lo - half_lo, axis_hi - half_hi))
    n_rows = (np.floor(np.maximum(axis_lo + half_lo, axis_hi + half_hi)) - bottom + 1).astype(np.int64)
    n_rows[(hi <= lo) | hidden] = 0  # (an end column of a strip ending exactly on a cell edge is empty)
    k = np.repeat(np.arange(len(n_rows), dtype=np.int32), n_rows)
    row = bottom[k] + (np.arange(len(k)) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)).astype(np.float32)
    top_lo, top_hi = axis_lo[k] + half_lo[k] - row, axis_hi[k] + half_hi[k] - row
    bot_lo, bot_hi = axis_lo[k] - half_lo[k] - row, axis_hi[k] - half_hi[k] - row
    area = (hi - lo)[k] * (_mean_clip(top_lo, top_hi) - _mean_clip(bot_lo, bot_hi))
    mask = coverage_mask(col[k], lo[k], hi[k], bot_lo, bot_hi, top_lo, top_hi, steep[k])
    source = s[k]
    tau = (0.5 * (along_lo + along_hi) * fraction)[k]
    tau = np.where(r.flipped[source], 1 - tau, tau)
    major, minor = col[k], row
    return np.where(steep[k], minor, major), np.where(steep[k], major, minor), area, mask, tau, source, culled


def coverage_mask(col, lo, hi, bot_lo, bot_hi, top_lo, top_hi, steep) -> np.ndarray:
    """The MASK_SIDE^2 sub-samples of each cell a ribbon's piece covers, as uint16 bits.

    The piece spans [lo, hi] of the cell column starting at ``col`` along the major axis; its
    minor-axis edges, relative to the cell's row, run linearly from bot_lo / top_lo at lo to
    bot_hi / top_hi at hi. Sub-sample (i, j) sits at (i + 1/2, j + 1/2) / MASK_SIDE of the cell;
    its bit is y * MASK_SIDE + x in film axes (so a steep ribbon's major axis is y).
    """
    mask = np.zeros(len(col), np.uint16)
    span = np.maximum(hi - lo, np.float32(1e-12))
    for i in range(MASK_SIDE):
        u = col + np.float32((i + 0.5) / MASK_SIDE)
        inside = (u >= lo) & (u < hi)
        f = (u - lo) / span
        bot, top = bot_lo + (bot_hi - bot_lo) * f, top_lo + (top_hi - top_lo) * f
        for j in range(MASK_SIDE):
            v = np.float32((j + 0.5) / MASK_SIDE)
            covered = (inside & (bot <= v) & (v < top)).astype(np.uint16)
            mask |= np.where(steep, covered << (i * MASK_SIDE + j), covered << (j * MASK_SIDE + i)).astype(np.uint16)
    return mask


@dataclass(frozen=True)
class CellEntries:
    """One strand's coverage of one cell."""

    cell: np.ndarray  # int64, (row * width + col) * aa^2 + sub_row * aa + sub_col
    depth: np.ndarray  # float32
    area: np.ndarray  # float32, cells
    mask: np.ndarray  # uint16, the sub-samples covered (coverage_mask)
    strand: np.ndarray  # int32
    segment: np.ndarray  # int32, index into Groom.segments()
    t: np.ndarray  # float32, position along that segment, 0 at its start


@dataclass(frozen=True)
class Film:
    """The cell grid: ``antialias`` x ``antialias`` cells per pixel, numbered pixel by pixel."""

    width: int
    height: int
    aa: int

    @property
    def n_cells(self) -> int:
        return self.width * self.height * self.aa * self.aa

    def cells(self, col: np.ndarray, row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell index of integer-valued film cell coordinates, and whether they are on the film."""
        pixel_col, pixel_row = np.floor(col / self.aa), np.floor(row / self.aa)
        inside = (pixel_col >= 0) & (pixel_col < self.width) & (pixel_row >= 0) & (pixel_row < self.height)
        sub = ((row - pixel_row * self.aa) * self.aa + (col - pixel_col * self.aa)).astype(np.int64)
        pixel = np.where(inside, pixel_row * self.width + pixel_col, 0).astype(np.int64)
        return np.where(inside, pixel * (self.aa * self.aa) + sub, 0), inside


def rasterise_strips(strips: Strips, film: Film, log_t_front: np.ndarray, occlusion: Occlusion):
    """Cover the strips' cells, cull the occluded ones, and make cell entries.

    As 1/z is linear on the film, an entry at film parameter tau has depth 1/(1/z(tau)) and lies at
    ``t = tau (1/z1) / (1/z(tau))`` along the 3D segment. Returns the entries and the culled
    weight bound (sum of area * transmittance, in cells).
    """
    col, row, area, mask, tau, source, culled = cover_cells(strips, occlusion)
    cell, inside = film.cells(col, row)
    log_t = log_t_front[cell]
    covered = inside & (area > 0)
    visible = covered & (log_t >= occlusion.log_cull)
    culled += float(np.sum(area[covered & ~visible] * np.exp(log_t[covered & ~visible]), dtype=np.float64))
    keep = np.flatnonzero(visible)
    s, tau = source[keep], tau[keep]
    iz0, iz1 = strips.ends[6, s], strips.ends[7, s]
    inv_depth = iz0 + tau * (iz1 - iz0)
    entries = CellEntries(
        cell=cell[keep], depth=(1.0 / inv_depth).astype(np.float32), area=area[keep].astype(np.float32),
        mask=mask[keep], strand=strips.strand[s], segment=strips.segment[s], t=(tau * iz1 / inv_depth).astype(np.float32),
    )
    return entries, culled


def _run_starts(*keys: np.ndarray) -> np.ndarray:
    """Indices where any of the equally long ``keys`` changes from the previous element (0 included)."""
    n = len(keys[0])
    changed = np.zeros(n, bool)
    if n:
        changed[0] = True
    for key in keys:
        changed[1:] |= key[1:] != key[:-1]
    return np.flatnonzero(changed)


class OcclusionBuffer:
    """Per-cell log transmittance through the entries committed so far (order does not matter).

    ``commit(depth)`` adds every stored entry nearer than ``depth``; since a strand's entries in a
    cell count separately here (1 - a - b <= (1 - a)(1 - b)), the transmittance is never
    underestimated, so culling on it is safe.
    """

    def __init__(self, film: Film):
        self.film = film
        self.log_t = np.zeros(film.n_cells, np.float64)
        self.entries: list[CellEntries] = []
        self._pending: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # cell, log(1 - alpha), depth

    def add(self, entries: CellEntries) -> None:
        self.entries.append(entries)
        log_opacity = np.log1p(-np.minimum(entries.area.astype(np.float64), OPAQUE))
        self._pending.append((entries.cell, log_opacity, entries.depth))

    def commit(self, depth: float) -> None:
        still = []
        for cell, log_opacity, entry_depth in self._pending:
            near = entry_depth < depth
            np.add.at(self.log_t, cell[near], log_opacity[near])
            if not near.all():
                still.append((cell[~near], log_opacity[~near], entry_depth[~near]))
        self._pending = still

    def pixel_maximum(self) -> np.ndarray:
        """Per pixel, the largest log transmittance of its cells, (H, W)."""
        film = self.film
        per_cell = self.log_t.reshape(film.height, film.width, film.aa * film.aa)
        result = per_cell[:, :, 0].copy()
        for k in range(1, film.aa * film.aa):  # (a loop of maxima beats a reduction over a short axis)
            np.maximum(result, per_cell[:, :, k], out=result)
        return result


def max_filter(image: np.ndarray, radius: int) -> np.ndarray:
    """Maximum over the (2 radius + 1)^2 window around each element of a 2D array (the window is
    cut off at the edges); separable, one axis after the other."""
    for axis in (0, 1):
        out = image.copy()
        size = image.shape[axis]
        for shift in range(1, min(radius, size - 1) + 1):
            ahead = [slice(None)] * 2
            behind = [slice(None)] * 2
            ahead[axis], behind[axis] = slice(shift, None), slice(None, size - shift)
            np.maximum(out[tuple(behind)], image[tuple(ahead)], out=out[tuple(behind)])
            np.maximum(out[tuple(ahead)], image[tuple(behind)], out=out[tuple(ahead)])
        image = out
    return image


def occluded_strips(strips: Strips, occlusion: Occlusion) -> tuple[np.ndarray, np.ndarray]:
    """Which strips lie, whole, where the transmittance in front is below the culling threshold.

    With points every r pixels along a strip (ends included), every cell its ribbon covers is
    within r/2 + width/2 pixels of one of them, so for strips at most r pixels wide the
    transmittance dilated by r pixels, read at those points, bounds it under the whole ribbon.
    Returns the mask and that bound (log).
    """
    aa = occlusion.aa
    x, y, dx, dy, w0, w1 = strips.ends[:6]
    n = (np.ceil(strips.length / (CULL_RADIUS * aa)) + 1).astype(np.int64)
    source = np.repeat(np.arange(len(n)), n)
    first = np.repeat(np.cumsum(n) - n, n)
    tau = (np.arange(len(source)) - first) / np.repeat(n - 1, n).astype(np.float32)
    samples = occlusion.bound(x[source] + tau * dx[source], y[source] + tau * dy[source])
    bound = np.maximum.reduceat(samples, np.cumsum(n) - n) if len(n) else np.zeros(0)
    narrow = np.maximum(w0, w1) <= CULL_RADIUS * aa
    return narrow & (bound < occlusion.log_cull), bound


def sort_order(key: np.ndarray, key_bound: int) -> np.ndarray:
    """``argsort(key)`` for non-negative int64 keys below ``key_bound``, ties in index order.

    The index is packed into the low bits so that a plain value sort (much faster than argsort)
    does the work whenever key and index fit in 63 bits together.
    """
    index_bits = max(1, int(len(key) - 1).bit_length())
    if int(key_bound - 1).bit_length() + index_bits <= 63:
        packed = np.sort((key << index_bits) | np.arange(len(key), dtype=np.int64))
        return packed & ((1 << index_bits) - 1)
    return np.argsort(key, kind="stable")


def depth_order(entries: CellEntries, n_cells: int) -> np.ndarray:
    """The order of entries by cell, then depth (quantised to the bits the sort key has left)."""
    n = len(entries.cell)
    depth_bits = min(30, 62 - int(n_cells - 1).bit_length() - max(1, int(n - 1).bit_length()))
    if depth_bits < 8:
        raise InputError(f"too many fibre-cell entries ({n}) for a film of {n_cells} cells")
    lo, hi = float(entries.depth.min()), float(entries.depth.max())
    scale = ((1 << depth_bits) - 1) / max(hi - lo, 1e-30)
    quantised = ((entries.depth.astype(np.float64) - lo) * scale).astype(np.int64)
    return sort_order((entries.cell << depth_bits) | quantised, n_cells << depth_bits)


def composite(cell: np.ndarray, alpha: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Front-to-back weights within each cell: alpha_k times the share of its mask M_k that the
    masks in front leave uncovered (module docstring); entries sorted by cell, then depth."""
    covered_before = masks_in_front(cell, mask)
    mine = np.bitwise_count(mask)
    free = np.where(mine > 0, np.bitwise_count(mask & ~covered_before) / np.maximum(mine, 1),
                    np.bitwise_count(~covered_before) / MASK_SIDE**2)
    weight = alpha * free
    # The areas are exact and the masks sampled, so a cell's weights add up to its coverage only
    # on average: a cell its fibres cover at every sub-sample sums to 1.00 on average, but to
    # between 0.88 and 1.14 (5th-95th percentile). Such a cell is covered (dense hair is opaque), so
    # its weights are scaled to add up to 1; any other cell's are scaled back where they add up to
    # more than 1, so that coverage never exceeds 1. Capping the covered cells alone, as before, left
    # the wig's interior pixels 2.9% transparent (alpha 0.971, where Mitsuba's rays meet hair always).
    starts = _run_starts(cell)
    total = _sum_runs(weight, starts)
    union = np.bitwise_or.reduceat(mask, starts) if len(starts) else mask[:0]
    covered = np.bitwise_count(union) == MASK_SIDE**2
    return weight / _per_entry(np.where(covered, np.maximum(total, 1e-30), np.maximum(total, 1.0)), starts, len(cell))


def masks_in_front(cell: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """For each entry, the union of the masks before it in its cell (entries sorted by cell): a
    segmented prefix OR by doubling (Hillis and Steele), log2 of the longest cell's steps."""
    union = mask.copy()
    shift = 1
    while shift < len(mask):
        same = cell[shift:] == cell[:-shift]
        if not same.any():
            break
        union[shift:] |= np.where(same, union[:-shift], 0).astype(mask.dtype)
        shift *= 2
    before = np.zeros_like(mask)
    same = cell[1:] == cell[:-1]
    before[1:] = np.where(same, union[:-1], 0)
    return before


@dataclass(frozen=True)
class CellWeights:
    """The composited cells: per strand and cell, its weight (fraction of the pixel) and where
    on which segment it is (``source``: index of an entry it was merged from)."""

    pixel: np.ndarray  # int64
    strand: np.ndarray  # int32
    weight: np.ndarray  # float64, pixel units
    source: np.ndarray  # int64


def composite_entries(entries: CellEntries, film: Film) -> CellWeights:
    """Sort the entries by cell and depth, merge a strand's entries adjacent in depth (one fibre
    covers the cell once, without occluding itself), and composite front to back."""
    order = depth_order(entries, film.n_cells) if len(entries.cell) else np.zeros(0, np.int64)
    cell, strand = entries.cell[order], entries.strand[order]
    starts = _run_starts(cell, strand)
    area = _sum_runs(entries.area[order], starts)
    mask = np.bitwise_or.reduceat(entries.mask[order], starts) if len(starts) else entries.mask[:0]
    weight = composite(cell[starts], np.minimum(area, 1.0), mask) / (film.aa * film.aa)
    return CellWeights(cell[starts] // (film.aa * film.aa), strand[starts], weight, order[starts])


def merge_per_strand(cells: CellWeights, entries: CellEntries, n_strands: int, world: tuple) -> dict:
    """One fragment per (pixel, strand): weights add; position, tangent, diameter weight-averaged.

    ``world`` = (p0, p1, d0, d1) of the segments the entries' ``segment`` indexes.
    """
    p0, p1, d0, d1 = world
    order = sort_order(cells.pixel * n_strands + cells.strand, (int(cells.pixel.max(initial=0)) + 1) * n_strands)
    pixel, strand, weight = cells.pixel[order], cells.strand[order], cells.weight[order]
    source = cells.source[order]
    seg, t = entries.segment[source], entries.t[source][:, None]
    table = np.hstack([p0, p1 - p0, d0[:, None], (d1 - d0)[:, None]])[seg]  # one gather of rows
    axis = table[:, 3:6]
    tangent = axis / np.maximum(np.sqrt(np.einsum("fk,fk->f", axis, axis)), 1e-30)[:, None]
    starts = _run_starts(pixel, strand)
    total = _sum_runs(weight, starts)
    share = (weight / _per_entry(total, starts, len(weight)))[:, None].astype(np.float32)
    mean_tangent = _sum_runs(share * tangent, starts)
    norm = np.sqrt(np.einsum("fk,fk->f", mean_tangent, mean_tangent))[:, None]
    # a strand folding back inside one pixel: keep a real tangent rather than a near-zero mean
    mean_tangent = np.where(norm > 1e-3, mean_tangent / np.maximum(norm, 1e-30), tangent[starts])
    return {
        "pixel": pixel[starts].astype(np.int32),
        "weight": total.astype(np.float32),
        "tangent": mean_tangent.astype(np.float32),
        "position": _sum_runs(share * (table[:, :3] + t * axis), starts).astype(np.float32),
        "diameter": _sum_runs(share[:, 0] * (table[:, 6] + t[:, 0] * table[:, 7]), starts).astype(np.float32),
        "strand_id": strand[starts].astype(np.int32),
    }


def _sum_runs(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    return np.add.reduceat(values, starts, axis=0) if len(starts) else values[:0]


def _per_entry(per_run: np.ndarray, starts: np.ndarray, count: int) -> np.ndarray:
    """Each run's value repeated over the run's entries (runs from :func:`_run_starts`)."""
    return np.repeat(per_run, np.diff(np.append(starts, count)), axis=0)


def concatenate_entries(chunks: list[CellEntries]) -> CellEntries:
    return CellEntries(**{f.name: np.concatenate([getattr(c, f.name) for c in chunks]) for f in fields(CellEntries)})


def visible_entries(strips: Strips, film: Film, min_weight: float, progress=None):
    """Rasterise the strips front to back in chunks, culling what the chunks before hide.

    Returns all unculled cell entries and the culled weight bound (in pixels).
    """
    order = np.argsort(strips.nearest_depth, kind="stable")
    strips = strips.take(order)
    cells = cells_estimate(strips)
    chunk_of = (np.cumsum(cells) - cells) // max(MIN_CELLS_PER_CHUNK, int(cells.sum()) // CHUNKS + 1)
    bounds = np.append(np.flatnonzero(np.diff(chunk_of)) + 1, len(cells))
    buffer = OcclusionBuffer(film)
    log_cull = float(np.log(CULL * min_weight))  # a cell's weight is at most the transmittance in front
    culled = 0.0
    start = 0
    for k, end in enumerate(bounds):
        chunk = strips.take(slice(start, end))
        buffer.commit(float(chunk.nearest_depth[0]) if end > start else np.inf)
        occlusion = Occlusion(max_filter(buffer.pixel_maximum(), CULL_RADIUS), film.aa, log_cull)
        hidden, log_t = occluded_strips(chunk, occlusion)
        culled += float(np.sum(chunk.area()[hidden] * np.exp(log_t[hidden]), dtype=np.float64))
        entries, culled_cells = rasterise_strips(chunk.take(np.flatnonzero(~hidden)), film, buffer.log_t, occlusion)
        buffer.add(entries)
        culled += culled_cells
        start = end
        if progress is not None:
            progress((k + 1) / len(bounds))
    return concatenate_entries(buffer.entries), culled / (film.aa * film.aa)


def rasterise(camera: Camera, groom: Groom, antialias: int, min_weight: float, progress=None) -> Fragments:
    """The weighted fragments of ``groom`` seen by ``camera`` (module docstring for the maths).

    ``progress(done_fraction)`` is called after each chunk of segments. The stats: ``fragments``
    kept; ``dropped_fragments`` (lighter than ``min_weight``) and ``negligible_cell_entries``
    (cells dropped before merging) with their total ``dropped_weight`` (pixels);
    ``culled_weight_bound``, at most what the culled cells would have added; and
    ``dropped_weight_fraction`` = (dropped + culled bound) / total coverage, at most what the image
    loses.
    """
    if not 1 <= antialias <= 8:
        raise InputError(f"antialias must be in 1..8, got {antialias}")
    film = Film(camera.width, camera.height, antialias)
    segments = capped_segments(groom)
    strips = film_strips(camera, segments, antialias)
    entries, culled = visible_entries(strips, film, min_weight, progress)
    cells = composite_entries(entries, film)
    alpha = np.bincount(cells.pixel, weights=cells.weight, minlength=camera.width * camera.height)
    kept = cells.weight >= NEGLIGIBLE * min_weight / (antialias * antialias)
    merged = merge_per_strand(_take(cells, kept), entries, groom.n_strands, segments[:4])
    light = merged["weight"] < min_weight
    total = float(alpha.sum())
    dropped = float(merged["weight"][light].sum(dtype=np.float64)) + float(cells.weight[~kept].sum())
    covered = int(np.count_nonzero(alpha > 0))
    fragments = {key: value[~light] for key, value in merged.items()}
    stats = {
        "strips": len(strips.strand),
        "cell_entries": len(entries.cell),
        "fragments": int(len(fragments["weight"])),
        "dropped_fragments": int(np.count_nonzero(light)),
        "negligible_cell_entries": int(np.count_nonzero(~kept)),
        "dropped_weight": dropped,
        "culled_weight_bound": culled,
        "dropped_weight_fraction": (dropped + culled) / total if total > 0 else 0.0,
        "covered_pixels": covered,
        "fragments_per_covered_pixel": len(fragments["weight"]) / covered if covered else 0.0,
    }
    return Fragments(alpha=alpha.reshape(camera.height, camera.width).astype(np.float32), stats=stats, **fragments)
