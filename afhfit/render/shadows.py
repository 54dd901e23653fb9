"""Self-shadowing: for every fragment, the number of fibres between it and a directional light.

A light-space grid counts them. With ``w`` the light's travel direction and (U, V) across it,
a point has grid coordinates (p . U, p . V) / h in cells and (p . w - z_0) / dz in depth bins
(depth grows away from the light). Every segment deposits, in pieces at most ``PIECE_LENGTH``
cells long, its projected fibre area

    d * l * sin(angle to the light) / h^2

(the expected number of times a ray through the cell's column crosses it) into the cell and bin
of each piece's centre. A cumulative sum along depth gives, per column, the fibres in front of
every bin boundary; a point's count interpolates it bilinearly across the light between column
centres and linearly inside its depth bin.

The fragment's own fibre must not count. Modelled as a straight line through the fragment, its
share of the lookup is computed exactly (the same deposit density d/h per cell of projected
length, the same bilinear and in-bin weights) and subtracted; the count is clamped at zero.

Only what a lookup reads is deposited: segments lying, whole, deeper than every lookup point
around their columns are left out (they cannot be between any of those points and the light).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..groom.strands import Groom
from .fragments import max_filter

PIECE_LENGTH = 0.5  # cells: each piece's area lands in the one cell holding its centre
OWN_EXTENT = 4.0  # cells of fibre length either side of a fragment modelled as its own straight fibre
PIECES_PER_CHUNK = 4_000_000  # pieces deposited at once
CULL_RADIUS = 4  # cells: dilation of the deepest-lookup map for the segment-level test


def light_frame(direction: np.ndarray) -> np.ndarray:
    """Rows (U, V, w): an orthonormal frame whose third axis is the light's travel direction."""
    w = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, w)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(w, u), w])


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
        """(N, 3) world -> (N, 3) continuous (cells, cells, bins)."""
        local = np.einsum("pj,kj->pk", np.asarray(points, np.float64), self.frame) - self.origin
        return local / np.array([self.cell, self.cell, self.bin])


def grid_layout(groom: Groom, direction: np.ndarray, resolution: int) -> GridLayout:
    """The groom's light-space bounding box in ``resolution`` cells across its larger side and
    ``resolution`` depth bins."""
    frame = light_frame(direction)
    local = np.einsum("pj,kj->pk", groom.points.astype(np.float64), frame)
    margin = float(groom.diameters.max())
    lo, hi = local.min(axis=0) - margin, local.max(axis=0) + margin
    cell = max(hi[0] - lo[0], hi[1] - lo[1]) / resolution
    # a spare cell across the light: floor(coordinate) of every point is a valid index
    shape = (int((hi[0] - lo[0]) / cell) + 1, int((hi[1] - lo[1]) / cell) + 1, resolution)
    return GridLayout(frame, lo, cell, max(hi[2] - lo[2], 1e-12) / resolution, shape)


@dataclass(frozen=True)
class ShadowGrid:
    """``density[u, v, k]``: fibres deposited in depth bin k of column (u, v); ``in_front[u, v, k]``:
    their sum over the bins before k (k = 0 .. n_z)."""

    layout: GridLayout
    density: np.ndarray  # (n_u, n_v, n_z) float32
    in_front: np.ndarray  # (n_u, n_v, n_z + 1) float32


def build_grid(groom: Groom, layout: GridLayout, deepest_needed: np.ndarray | None = None) -> ShadowGrid:
    """Deposit the segments' projected areas. With ``deepest_needed`` (n_u, n_v), the deepest bin
    any lookup reads around each column, segments entirely beyond it are left out."""
    p0, p1, d0, d1, _ = groom.segments()
    g0, g1 = layout.grid_coordinates(p0), layout.grid_coordinates(p1)
    if deepest_needed is not None:
        keep = np.flatnonzero(~beyond_lookups(g0, g1, deepest_needed))
        g0, g1, d0, d1 = g0[keep], g1[keep], d0[keep], d1[keep]
    ends = np.stack([*g0.T, *(g1 - g0).T, d0, d1 - d0]).astype(np.float32)  # u, v, k, du, dv, dk, d, dd
    along = np.maximum(1, np.ceil(np.hypot(ends[3], ends[4]) / PIECE_LENGTH)).astype(np.int64)
    density = np.zeros(int(np.prod(layout.shape)), np.float64)
    chunk_of = (np.cumsum(along) - along) // PIECES_PER_CHUNK
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(chunk_of)) + 1, [len(along)]])
    for start, end in zip(bounds[:-1], bounds[1:]):
        density += deposit_pieces(ends[:, start:end], along[start:end], layout.cell, layout.shape)
    density = density.reshape(layout.shape).astype(np.float32)
    in_front = np.zeros(layout.shape[:2] + (layout.shape[2] + 1,), np.float32)
    np.cumsum(density, axis=2, out=in_front[:, :, 1:])
    return ShadowGrid(layout, density, in_front)


def deepest_lookup_bins(g: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Per column, the deepest depth bin read by a lookup at grid coordinates ``g`` (F, 3)."""
    deepest = np.full(shape[:2], -1, np.int64)
    iu = np.clip(np.floor(g[:, 0]), 0, shape[0] - 1).astype(np.int64)
    iv = np.clip(np.floor(g[:, 1]), 0, shape[1] - 1).astype(np.int64)
    np.maximum.at(deepest, (iu, iv), np.clip(np.floor(g[:, 2]), 0, shape[2] - 1).astype(np.int64))
    return max_filter(deepest, 1)  # the bilinear lookup reads the neighbouring columns too


def beyond_lookups(g0: np.ndarray, g1: np.ndarray, deepest: np.ndarray) -> np.ndarray:
    """Segments whose every piece lies in a bin deeper than any lookup reading its column.

    Points every 2 r cells along a segment are within r cells of each of its points, so the
    deepest-needed map dilated by r, read at those points, bounds it along the whole segment.
    """
    dilated = max_filter(deepest, CULL_RADIUS)
    u0, v0 = g0[:, 0].astype(np.float32), g0[:, 1].astype(np.float32)
    du, dv = (g1[:, 0] - g0[:, 0]).astype(np.float32), (g1[:, 1] - g0[:, 1]).astype(np.float32)
    n = (np.ceil(np.hypot(du, dv) / (2 * CULL_RADIUS)) + 1).astype(np.int64)
    source = np.repeat(np.arange(len(n), dtype=np.int32), n)
    first = np.cumsum(n) - n
    tau = (np.arange(len(source), dtype=np.float32) - np.repeat(first, n)) / np.repeat(n - 1, n).astype(np.float32)
    iu = np.floor(u0[source] + tau * du[source]).astype(np.int64)
    iv = np.floor(v0[source] + tau * dv[source]).astype(np.int64)
    needed = np.maximum.reduceat(dilated[iu, iv], first)
    return np.floor(np.minimum(g0[:, 2], g1[:, 2])) > needed


def deposit_pieces(ends: np.ndarray, along: np.ndarray, cell: float, shape) -> np.ndarray:
    """Cut segments (grid-coordinate rows as in :func:`build_grid`) into ``along`` pieces and bin
    each piece's d * (projected length) / h^2 at its centre."""
    per_piece = np.repeat(np.vstack([ends, (1.0 / along)[None].astype(np.float32)]), along, axis=1)
    u, v, k, du, dv, dk, d, dd, step = per_piece
    first = np.repeat((np.cumsum(along) - along).astype(np.int32), along)
    tau = (np.arange(per_piece.shape[1], dtype=np.int32) - first + np.float32(0.5)) * step
    flat = np.floor(u + tau * du).astype(np.int64) * shape[1] + np.floor(v + tau * dv).astype(np.int64)
    flat = flat * shape[2] + np.minimum(np.floor(k + tau * dk), shape[2] - 1).astype(np.int64)
    # diameter (world) * projected length (cells * h) / h^2 = d * length_cells / h
    count = (d + tau * dd) * np.hypot(du, dv) * step / np.float32(cell)
    return np.bincount(flat, count, int(np.prod(shape)))


def hair_counts(groom: Groom, direction: np.ndarray, resolution: int, position: np.ndarray,
                tangent: np.ndarray, diameter: np.ndarray) -> np.ndarray:
    """Fibres between each point and the light travelling along ``direction``, each point's own
    fibre (through it with ``tangent`` and ``diameter``) excluded; (F,) float32, >= 0."""
    layout = grid_layout(groom, direction, resolution)
    g = layout.grid_coordinates(position)
    grid = build_grid(groom, layout, deepest_lookup_bins(g, layout.shape))
    return look_up_counts(grid, g, tangent, diameter)


def look_up_counts(grid: ShadowGrid, g: np.ndarray, tangent: np.ndarray, diameter: np.ndarray) -> np.ndarray:
    """The grid's count at grid coordinates ``g`` (F, 3) minus the own fibre's share, clamped at 0.

    count = sum over the 4 columns c around g of bilinear weight_c (in_front_c[k] + f density_c[k]
    - (d / h) own_c), with k the bin holding g, f its fraction in it and own_c the cells of
    projected length that the fragment's own fibre, a straight line through it, has in column c,
    each weighted like the lookup (1 in bins before k, f in bin k, 0 after). Along the line
    g(s) = g + s t_cells (s: world length, |s| <= OWN_EXTENT h) the projected length grows by
    sin(angle to the light) per unit s, so own_c = sin / h * (measure of the s in the column's
    square with depth before bin k + f * measure with depth in bin k).
    """
    layout = grid.layout
    n_u, n_v, n_z = layout.shape
    k = np.clip(np.floor(g[:, 2]), 0, n_z - 1)
    in_bin = np.clip(g[:, 2] - k, 0.0, 1.0)
    t_light = np.einsum("fj,kj->fk", np.asarray(tangent, np.float64), layout.frame)
    t_cells = t_light / np.array([layout.cell, layout.cell, layout.bin])  # grid units per world length
    reach = OWN_EXTENT * layout.cell
    # where along the own line its depth is before bin k, and inside bin k
    before = _interval_where(g[:, 2], t_cells[:, 2], -np.inf, k)
    within = _interval_where(g[:, 2], t_cells[:, 2], k, k + 1.0)
    own_scale = np.hypot(t_light[:, 0], t_light[:, 1]) / layout.cell * diameter / layout.cell
    corner_u, corner_v = np.floor(g[:, 0] - 0.5), np.floor(g[:, 1] - 0.5)
    frac_u, frac_v = g[:, 0] - 0.5 - corner_u, g[:, 1] - 0.5 - corner_v
    columns_u = [_interval_where(g[:, 0], t_cells[:, 0], corner_u + a, corner_u + a + 1.0) for a in (0, 1)]
    columns_v = [_interval_where(g[:, 1], t_cells[:, 1], corner_v + b, corner_v + b + 1.0) for b in (0, 1)]
    ki = k.astype(np.int64)
    count = np.zeros(len(g))
    for a in (0, 1):
        for b in (0, 1):
            cu, cv = corner_u + a, corner_v + b
            weight = (frac_u if a else 1 - frac_u) * (frac_v if b else 1 - frac_v)
            inside = (cu >= 0) & (cu < n_u) & (cv >= 0) & (cv < n_v)
            iu, iv = np.where(inside, cu, 0).astype(np.int64), np.where(inside, cv, 0).astype(np.int64)
            looked_up = grid.in_front[iu, iv, ki] + in_bin * grid.density[iu, iv, ki]
            s_lo = np.clip(np.maximum(columns_u[a][0], columns_v[b][0]), -reach, reach)
            s_hi = np.clip(np.minimum(columns_u[a][1], columns_v[b][1]), s_lo, reach)  # empty: s_hi = s_lo
            own = own_scale * (_overlap(s_lo, s_hi, *before) + in_bin * _overlap(s_lo, s_hi, *within))
            count += np.where(inside, weight * (looked_up - own), 0.0)
    return np.maximum(count, 0.0).astype(np.float32)


def _interval_where(x0, rate, lo, hi):
    """The interval of s where lo <= x0 + rate s < hi, as (enter, leave); empty if enter >= leave."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - x0) / rate, (hi - x0) / rate
        moving = rate != 0
        still_inside = (x0 >= lo) & (x0 < hi)
        enter = np.where(moving, np.minimum(a, b), np.where(still_inside, -np.inf, np.inf))
        leave = np.where(moving, np.maximum(a, b), np.where(still_inside, np.inf, -np.inf))
    return enter, leave


def _overlap(lo, hi, enter, leave):
    """Length of the finite interval [lo, hi] inside [enter, leave]."""
    return np.maximum(0.0, np.minimum(hi, leave) - np.maximum(lo, enter))
