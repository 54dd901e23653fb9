"""Self-shadowing: for every fragment, the number of fibres between it and a directional light.

A light-space grid counts them. With ``w`` the light's travel direction and (U, V) across it,
a point has grid coordinates (p . U, p . V) / h in cells and (p . w - z_0) / dz in depth bins
(depth grows away from the light). Every segment deposits its projected fibre area

    d * l * sin(angle to the light) / h^2

(the expected number of times a ray through the cell's column crosses it) into the cells its
projected axis crosses, each with its exact length l sin(angle) there, in the depth bin of the
crossing's middle. A cumulative sum along depth gives, per column, the fibres in front of
every bin boundary; a point's count interpolates it bilinearly across the light between column
centres and linearly inside its depth bin.

The same columns give the fibres *behind* a point, away from the light: the column's total
less the count in front (Dual Scattering's backscattering comes from that volume, which in a sparse
groom is a fibre or two, not the semi-infinite stack of the model).

The fragment's own fibre must not count. Modelled as a straight line through the fragment, its
share of the lookup is computed as the grid holds it (d/h per cell of projected length crossed,
in the bin of the crossing's middle, read with the same bilinear and in-bin weights) and
subtracted; the count is clamped at zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numba
import numpy as np

from ..groom.strands import Groom
from .padding import padded_rows, size_class

OWN_EXTENT = 4.0  # the own fibre is straight for this many cell sizes of length either side


def light_frame(direction: np.ndarray) -> np.ndarray:
    """Rows (U, V, w): an orthonormal frame whose third axis is the light's travel direction
    (or any direction: (..., 3) gives (..., 3, 3), a frame per row)."""
    w = np.asarray(direction, np.float64)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    helper = np.where(np.abs(w[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    u = np.cross(helper, w)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return np.stack([u, np.cross(w, u), w], axis=-2)


@dataclass(frozen=True)
class GridLayout:
    """Light space: rows (U, V, w) of ``frame``, the grid's corner ``origin`` (light-space
    coordinates), cells of ``cell`` world units across the light and bins of ``bin`` along it."""

    frame: np.ndarray
    origin: np.ndarray
    cell: float
    bin: float
    shape: tuple[int, int, int]

    def grid_coordinates(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (3, N) float32 rows of continuous (cells, cells, bins)."""
        return _rotate(points, self.frame, self.origin, np.array([self.cell, self.cell, self.bin]))


def _rotate(points: np.ndarray, frame: np.ndarray, origin: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Rows ((p . frame_k) - origin_k) / scale_k of (N, 3) points, as (3, N) float32 (float64 sums)."""
    x, y, z = (np.asarray(points[:, k], np.float64) for k in range(3))
    return np.stack([((x * f[0] + y * f[1] + z * f[2]) - o) / s for f, o, s in zip(frame, origin, scale)]).astype(np.float32)


def grid_layout(groom: Groom, direction: np.ndarray, resolution: int) -> GridLayout:
    """The groom's light-space bounding box in ``resolution`` cells across its larger side and
    ``resolution`` depth bins."""
    frame = light_frame(direction)
    local = _rotate(groom.points, frame, np.zeros(3), np.ones(3))
    margin = float(groom.diameters.max())
    lo, hi = local.min(axis=1) - margin, local.max(axis=1) + margin
    cell = max(hi[0] - lo[0], hi[1] - lo[1]) / resolution
    # a spare cell across the light: floor(coordinate) of every point is a valid index
    shape = (int((hi[0] - lo[0]) / cell) + 1, int((hi[1] - lo[1]) / cell) + 1, resolution)
    return GridLayout(frame, lo, cell, max(hi[2] - lo[2], 1e-12) / resolution, shape)


@dataclass(frozen=True)
class ShadowGrid:
    """``in_front[k, u, v]``: the fibres deposited in the depth bins before bin k of column (u, v)
    (k = 0 .. n_z); bin k itself holds in_front[k + 1] - in_front[k]. Columns beyond the
    layout's (n_u, n_v) are zero padding up to the resolution + 1 that bounds them, so that the
    grids of all lights share one shape (one compiled lookup). Depth is the slowest axis: a
    fibre moves across the light much more than along it, so its deposits stay close in memory."""

    layout: GridLayout
    in_front: np.ndarray  # (n_z + 1, n_z + 1, n_z + 1) float32, [:, :n_u, :n_v] used


def segment_starts(groom: Groom) -> np.ndarray:
    """The index of the first point of each of ``groom.segments()`` (every point but strand ends)."""
    is_start = np.ones(groom.n_points, bool)
    is_start[groom.offsets[1:] - 1] = False
    return np.flatnonzero(is_start)


def build_grid(groom: Groom, layout: GridLayout) -> ShadowGrid:
    """Deposit the projected areas of every segment of the groom."""
    points = layout.grid_coordinates(groom.points)
    first = segment_starts(groom)
    g0, g1 = points[:, first], points[:, first + 1]
    d0, d1 = groom.diameters[first], groom.diameters[first + 1]
    ends = np.vstack([g0, g1 - g0, d0[None], (d1 - d0)[None]]).astype(np.float32)  # u, v, k, du, dv, dk, d, dd
    n_u, n_v, n_z = layout.shape
    density = np.zeros(n_z * n_u * n_v, np.float32)
    deposit_lines(ends, layout.cell, n_u, n_v, n_z, density)
    in_front = np.zeros((n_z + 1, n_z + 1, n_z + 1), np.float32)  # n_u, n_v <= n_z + 1 (grid_layout)
    np.cumsum(density.reshape(n_z, n_u, n_v), axis=0, out=in_front[1:, :n_u, :n_v])
    return ShadowGrid(layout, in_front)


@numba.njit(cache=True, nogil=True)
def deposit_lines(ends, cell, n_u, n_v, n_z, density):
    """Add each segment's d * (projected length) / h^2 to the flat (k, u, v) float32 ``density``
    of the cells its projected axis crosses (rows of ``ends`` as in :func:`build_grid`), in the
    depth bin of each crossing's middle.

    The axis is walked along its major grid axis a, one column at a time; in a column it spans at
    most two cells of the minor axis b (|db/da| <= 1), split where b crosses the cell edge.
    Compiled (numba, without the GIL: the lights' grids build on threads side by side): the
    same walk in numpy took 1.3-2.8 s a light on the 100k wig, this 0.4 s.
    """
    for s in range(ends.shape[1]):
        u, v, k, du, dv, dk, d, dd = ends[:, s]
        steep = abs(dv) > abs(du)
        a, b, da, db = (v, u, dv, du) if steep else (u, v, du, dv)
        flipped = da < 0
        if flipped:  # walk from the end of lower a
            a, b, da, db = a + da, b + db, -da, -db
        slope = db / da if da > 0 else 0.0
        # along x = a - a_start the segment parameter is tau = tau0 + tau1 x, so the depth bin and
        # the diameter are linear in x too
        tau0, tau1 = (1.0, -1.0 / max(da, 1e-12)) if flipped else (0.0, 1.0 / max(da, 1e-12))
        k0, k1, d0, d1 = k + tau0 * dk, tau1 * dk, d + tau0 * dd, tau1 * dd
        minor_count = n_u if steep else n_v
        per_x = math.sqrt(1.0 + slope * slope) / cell  # cells of length per unit x
        rising = slope >= 0
        for col in range(math.floor(a), math.floor(a + da) + 1):
            x_lo, x_hi = max(col - a, 0.0), min(col + 1 - a, da)
            row = math.floor(b + slope * (x_lo if rising else x_hi))  # the lower of the two ends' rows
            # where b crosses row + 1: rising, [x_lo, x_split] lies in row, then row + 1; falling, the reverse
            x_split = min(max((row + 1 - b) / (max(slope, 1e-30) if rising else min(slope, -1e-30)), x_lo), x_hi)
            beyond = min(row + 1, minor_count - 1)  # an empty part may name the row past the edge
            for start, end, minor in ((x_lo, x_split, row if rising else beyond), (x_split, x_hi, beyond if rising else row)):
                middle = 0.5 * (start + end)
                column = minor * n_v + col if steep else col * n_v + minor
                depth_bin = min(math.floor(k0 + k1 * middle), n_z - 1)
                density[depth_bin * n_u * n_v + column] += (d0 + d1 * middle) * (end - start) * per_x


def shadow_grid(groom: Groom, direction: np.ndarray, resolution: int) -> ShadowGrid:
    """The grid of the light travelling along ``direction``."""
    return build_grid(groom, grid_layout(groom, direction, resolution))


def hair_counts(groom: Groom, direction: np.ndarray, resolution: int, position: np.ndarray,
                tangent: np.ndarray, diameter: np.ndarray, grid: ShadowGrid | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fibres between each point and the light travelling along ``direction``, and behind it (away
    from the light), each point's own fibre (through it with ``tangent`` and ``diameter``)
    excluded; two (F,) float32, >= 0. ``grid``: that light's :func:`shadow_grid` of the whole
    groom, if already built."""
    grid = grid if grid is not None else shadow_grid(groom, direction, resolution)
    return look_up_counts(grid, grid.layout.grid_coordinates(position).T, tangent, diameter)


def look_up_counts(grid: ShadowGrid, g: np.ndarray, tangent: np.ndarray, diameter: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The grid's counts in front of and behind grid coordinates ``g`` (F, 3), less the own
    fibre's share, clamped at 0.

    in front = sum over the 4 columns c around g of bilinear weight_c ((1 - f) in_front_c[k]
    + f in_front_c[k + 1] - own_c), with k the bin holding g and f its fraction in it; behind =
    the same sum of (in_front_c[n_z] - (1 - f) in_front_c[k] - f in_front_c[k + 1] - own'_c), the
    column's total less what is in front. The own fibre is the straight line g + s t_cells (s:
    world length, |s| <= OWN_EXTENT h), which the grid holds as it holds every fibre: d / h per cell
    of projected length (sin(angle to the light) per unit s) crossed in a column, in the bin of the
    crossing's middle. So own_c = d / h * sin / h * (s_out - s_in) * w, with [s_in, s_out] the
    line's stretch inside column c and w = 1, f or 0 as the bin of its middle is before, equal to
    or after k (own'_c: 1 - w).
    """
    layout = grid.layout
    t_light = _rotate(tangent, layout.frame, np.zeros(3), np.ones(3)).T
    count, rows = len(g), size_class(len(g))
    counts = _look_up(jnp.asarray(grid.in_front), padded_rows(g, rows), padded_rows(t_light, rows), padded_rows(diameter, rows),
                      jnp.asarray([layout.cell, layout.cell, layout.bin], jnp.float32), jnp.asarray(layout.shape, jnp.int32))
    in_front, behind = np.asarray(counts)[:, :count]
    return in_front, behind


@jax.jit
def _look_up(in_front, g, t_light, diameter, scale, shape):
    """:func:`look_up_counts` with XLA (fused, on every core); ``scale`` = (cell, cell, bin),
    ``shape`` = the layout's (n_u, n_v, n_z)."""
    n_u, n_v, n_z = shape[0], shape[1], shape[2]
    cell = scale[0]
    k = jnp.clip(jnp.floor(g[:, 2]), 0, n_z - 1)
    in_bin = jnp.clip(g[:, 2] - k, 0.0, 1.0)
    t_cells = t_light / scale  # grid units per world length
    reach = OWN_EXTENT * cell
    own_scale = jnp.hypot(t_light[:, 0], t_light[:, 1]) / cell * diameter / cell
    corner_u, corner_v = jnp.floor(g[:, 0] - 0.5), jnp.floor(g[:, 1] - 0.5)
    frac_u, frac_v = g[:, 0] - 0.5 - corner_u, g[:, 1] - 0.5 - corner_v
    columns_u = [_interval_where(g[:, 0], t_cells[:, 0], corner_u + a, corner_u + a + 1.0) for a in (0, 1)]
    columns_v = [_interval_where(g[:, 1], t_cells[:, 1], corner_v + b, corner_v + b + 1.0) for b in (0, 1)]
    ki = k.astype(jnp.int32)
    count = jnp.zeros(g.shape[0], jnp.float32)
    behind = jnp.zeros(g.shape[0], jnp.float32)
    for a in (0, 1):
        for b in (0, 1):
            cu, cv = corner_u + a, corner_v + b
            weight = (frac_u if a else 1 - frac_u) * (frac_v if b else 1 - frac_v)
            inside = (cu >= 0) & (cu < n_u) & (cv >= 0) & (cv < n_v)
            iu, iv = jnp.where(inside, cu, 0).astype(jnp.int32), jnp.where(inside, cv, 0).astype(jnp.int32)
            looked_up = (1.0 - in_bin) * in_front[ki, iu, iv] + in_bin * in_front[ki + 1, iu, iv]
            s_in = jnp.clip(jnp.maximum(columns_u[a][0], columns_v[b][0]), -reach, reach)
            s_out = jnp.clip(jnp.minimum(columns_u[a][1], columns_v[b][1]), s_in, reach)  # empty: s_out = s_in
            middle_bin = jnp.floor(g[:, 2] + 0.5 * (s_in + s_out) * t_cells[:, 2])
            share = jnp.where(middle_bin < k, 1.0, jnp.where(middle_bin == k, in_bin, 0.0))
            own = own_scale * (s_out - s_in) * share
            own_behind = own_scale * (s_out - s_in) * (1.0 - share)
            count += jnp.where(inside, weight * (looked_up - own), 0.0)
            behind += jnp.where(inside, weight * (in_front[n_z, iu, iv] - looked_up - own_behind), 0.0)
    return jnp.maximum(jnp.stack([count, behind]), 0.0)


def _interval_where(x0, rate, lo, hi):
    """The interval of s where lo <= x0 + rate s < hi, as (enter, leave); empty if enter >= leave."""
    moving = rate != 0
    safe_rate = jnp.where(moving, rate, 1.0)
    a, b = (lo - x0) / safe_rate, (hi - x0) / safe_rate
    still_inside = (x0 >= lo) & (x0 < hi)
    enter = jnp.where(moving, jnp.minimum(a, b), jnp.where(still_inside, -jnp.inf, jnp.inf))
    leave = jnp.where(moving, jnp.maximum(a, b), jnp.where(still_inside, jnp.inf, -jnp.inf))
    return enter, leave
