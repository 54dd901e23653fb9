"""Which fragments a directional light reaches unblocked: shadow rays cast against the fibres.

A path tracer's direct light is binary per shadow ray: the ray from a point of the fibre toward
the light either leaves the groom or meets another fibre. A hair count averaged over a grid cell
cannot say which: counts blur the fibres around a point (its depth bin, its neighbour columns), so
few visible points read zero where a ray finds a gap. Measured on the 100k-strand wig under the
`front` light beside the camera: the grid gave 7% of the visible hair (by weight) a count below
0.05, where these rays find 62% of it lit.

The rays are Embree's (the ``embreex`` binding, triangles only). Seen from a directional light a
round fibre of diameter d is a band of width d across its projected axis, whatever its
orientation, so each segment is laid out as the ribbon of that band: a quad through the fibre's
axis, spanned by the axis and b = normalize(t x w), the direction across both the fibre and the
light. Ribbons of one strand share their edges at the joints (b from the mean tangent there), so a
strand has no gaps. A ray toward the light then meets a ribbon exactly where it would meet the
round fibre, to within the fibre's radius along the ray.

The fragment's own fibre is not in the way of its own light: Mitsuba's round curves report no hit
from inside a fibre, and the light that crosses the own fibre is the fibre scattering function's
business (its attenuations A_p). A ray starts on the own fibre's axis, so hits on the own strand
are stepped over. That leaves out a strand's shadow on a far part of itself too, which a strand
curling back would cast; on the 100k wig it changes under 1e-4 of the visible weight (measured
against stepping over own hits only within 4 radii / sin(angle to the light)), and it keeps
light along a fibre, where its ribbon stands edge-on in the ray's path, from darkening it.
"""

from __future__ import annotations

import numpy as np

from ..groom.strands import Groom
from .shadows import beyond_lookups, deepest_lookup_bins, grid_layout, segment_starts

STEP_OVER = 1e-6  # world units past a stepped-over hit
CULL_RESOLUTION = 256  # light-space cells across the groom for leaving out segments behind every fragment
MAX_STEPS = 16  # own-strand hits stepped over per ray (rays still on the own strand then count as lit)


def fibre_ribbons(groom: Groom, direction: np.ndarray, kept: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The groom as ribbons facing the light travelling along ``direction``.

    Returns vertices (2P, 3) float32 (point k at p_k + r_k b_k, then p_k - r_k b_k), triangles
    (2G, 3) int32 (two per segment, or per segment whose ``kept`` is true) and the strand of each
    triangle (2G,) int32.
    """
    w = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    points = groom.points.astype(np.float64)
    n = groom.n_points
    is_start = np.ones(n, bool)
    is_start[groom.offsets[1:] - 1] = False  # a strand's last point starts no segment
    first = np.flatnonzero(is_start)
    segment = points[first + 1] - points[first]
    tangent = np.zeros_like(points)  # at each point, the sum of its segments: the mean direction
    tangent[first] += segment  # each index once per statement: no np.add.at needed
    tangent[first + 1] += segment
    across = np.cross(tangent, w)
    length = np.linalg.norm(across, axis=1, keepdims=True)
    # a fibre along the light: any direction across the light will do, its band is a point anyway
    fallback = np.cross(w, [1.0, 0.0, 0.0] if abs(w[0]) < 0.9 else [0.0, 1.0, 0.0])
    across = np.where(length > 1e-12, across / np.maximum(length, 1e-30), fallback / np.linalg.norm(fallback))
    half_width = 0.5 * groom.diameters.astype(np.float64)[:, None] * across
    first = first if kept is None else first[kept]
    vertices = np.concatenate([points + half_width, points - half_width]).astype(np.float32)
    triangles = np.concatenate([np.stack([first, first + 1, n + first], 1),
                                np.stack([first + 1, n + first + 1, n + first], 1)]).astype(np.int32)
    strand_of_point = np.repeat(np.arange(groom.n_strands, dtype=np.int32), np.diff(groom.offsets))
    return vertices, triangles, np.tile(strand_of_point[first], 2)


def lit_directly(groom: Groom, direction: np.ndarray, position: np.ndarray, strand_id: np.ndarray) -> np.ndarray:
    """Whether the ray from each fragment's point ``position`` (on its fibre's axis) toward the
    light travelling along ``direction`` leaves the groom without meeting another fibre; (F,) bool.

    Segments lying, whole, deeper (farther from the light) than every fragment around them cannot
    be in the way of any ray, and are left out of the ray-tracing structure, whose build is most of
    the cost (shadows.beyond_lookups; about half the wig under a light from the camera's side).
    """
    import embreex.rtcore_scene as rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    layout = grid_layout(groom, direction, CULL_RESOLUTION)
    points = layout.grid_coordinates(groom.points)
    first = segment_starts(groom)
    deepest = deepest_lookup_bins(layout.grid_coordinates(position).T, layout.shape)
    kept = ~beyond_lookups(points[:, first], points[:, first + 1], deepest)
    vertices, triangles, triangle_strand = fibre_ribbons(groom, direction, kept)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, vertices, triangles)
    w = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    origin = position.astype(np.float64)
    lit = np.zeros(len(origin), bool)
    open_rays = np.arange(len(origin))
    to_light = np.broadcast_to(-w, origin.shape).astype(np.float32)
    for _ in range(MAX_STEPS):
        hit = scene.run(origin[open_rays].astype(np.float32), np.ascontiguousarray(to_light[open_rays]),
                        query="INTERSECT", output=1)
        blocked = hit["geomID"] >= 0
        lit[open_rays[~blocked]] = True
        distance = hit["tfar"].astype(np.float64)
        own = blocked & (triangle_strand[np.maximum(hit["primID"], 0)] == strand_id[open_rays])
        open_rays, distance = open_rays[own], distance[own]
        if open_rays.size == 0:
            break
        origin[open_rays] -= (distance + STEP_OVER)[:, None] * w
    lit[open_rays] = True  # still meeting the own strand after MAX_STEPS: nothing else was met
    return lit


def hairs_in_the_way(lit: np.ndarray, grid_count: np.ndarray) -> np.ndarray:
    """The hair count n of each fragment, as Dual Scattering reads it: 0 where its shadow ray
    leaves the groom (directFraction = clip(1 - n) = 1), and where the ray is blocked at least
    one fibre, the light-space grid's count otherwise (directFraction 0). The ray decides
    *whether* a fibre is in the way; the grid, whose counts agree with ray-cast ones on average,
    says how many (counting every crossing by ray would cost a cast per fibre crossed)."""
    return np.where(lit, 0.0, np.maximum(grid_count, 1.0)).astype(np.float32)
